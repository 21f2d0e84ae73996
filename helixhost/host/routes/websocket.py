"""Route component: ``GET /websocket``: status at ``server.status_hz``, log lines, job / file / pack events and
the print engine's events, fanned out through ``ctx.hub`` (a slow client drops messages, never the loop)."""
from __future__ import annotations

import asyncio
import json
import logging
import time

from aiohttp import WSMsgType, web

from ... import __version__
from ..http.events import engine_events
from ..http.jsonutil import jsonable
from ..http.app import API_VERSION

log = logging.getLogger("helixhost.api")
BAD_JSON = {"type": "error", "error": {"code": "bad_request", "message": "send JSON, e.g. {\"op\": \"ping\"}"}}


def _dumps(obj) -> str:
    return json.dumps(obj, default=str)


class Sockets:
    def __init__(self, ctx):
        self.ctx = ctx
        self.open: set[web.WebSocketResponse] = set()

    async def websocket(self, request):
        ctx = self.ctx
        ws = web.WebSocketResponse(heartbeat=20.0, max_msg_size=64 * 1024)
        await ws.prepare(request)
        q = ctx.hub.add()
        self.open.add(ws)
        ctx.access.watch(request, ws)               # closed at once if its key is revoked
        sender = None
        try:
            await ws.send_json({"type": "hello", "server": "helixhost", "version": __version__,
                                "api": API_VERSION, "status_hz": ctx.settings.server.status_hz,
                                "upload_limit_mb": ctx.settings.server.upload_limit_mb})
            await ws.send_json({"type": "status", **await ctx.status()})

            async def pump():
                while True:
                    await ws.send_json(await q.get(), dumps=_dumps)
            sender = asyncio.ensure_future(pump())
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    try:
                        data = json.loads(msg.data)
                    except ValueError:
                        await ws.send_json(BAD_JSON)
                        continue
                    op = data.get("op") if isinstance(data, dict) else None
                    if op == "ping":
                        await ws.send_json({"type": "pong", "time": time.time()})
                    elif op == "status":
                        await ws.send_json({"type": "status", **await ctx.status()})
                elif msg.type in (WSMsgType.ERROR, WSMsgType.CLOSE):
                    break
        except (ConnectionResetError, asyncio.CancelledError):
            pass
        finally:
            if sender is not None:
                sender.cancel()
            ctx.hub.remove(q)
            self.open.discard(ws)
        return ws

    async def status_loop(self):
        period = 1.0 / self.ctx.settings.server.status_hz
        while True:
            await asyncio.sleep(period)
            if self.ctx.hub.clients:
                try:
                    self.ctx.hub.publish({"type": "status", **await self.ctx.status()})
                except Exception:
                    log.exception("status broadcast failed")

    async def log_loop(self):
        ring = self.ctx.ring
        if ring is None:
            return
        q = ring.subscribe()
        try:
            while True:
                e = await q.get()
                if self.ctx.hub.clients:
                    self.ctx.hub.publish({"type": "log", **e})
        finally:
            ring.unsubscribe(q)

    async def engine_loop(self):
        async for ev in engine_events(self.ctx.engine):
            self.ctx.hub.publish(jsonable(ev if "type" in ev else {"type": "event", **ev}))

    async def on_startup(self, app):
        for coro in (self.status_loop(), self.log_loop(), self.engine_loop()):
            self.ctx.spawn(coro)

    async def on_shutdown(self, app):
        for ws in list(self.open):
            try:
                await ws.close(code=1001, message=b"server shutdown")
            except Exception:
                pass


def add_routes(router, ctx) -> None:
    s = Sockets(ctx)
    ctx.app.on_startup.append(s.on_startup)
    ctx.app.on_shutdown.append(s.on_shutdown)
    router.add_get("/websocket", s.websocket)
