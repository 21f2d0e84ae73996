"""Route component: the printer: ``GET /api/printer`` (status), ``POST /api/printer/emergency_stop``,
``POST /api/printer/reset`` and the live pictures ``GET /api/printer/live/{kind}.png`` (rendered in a
worker thread: a PNG is milliseconds of CPU the streaming loop cannot spare)."""
from __future__ import annotations

import asyncio
import inspect
import logging

from aiohttp import web

from ..http.errors import ApiError

log = logging.getLogger("helixhost.api")


def add_routes(router, ctx) -> None:
    async def printer(request):
        return web.json_response(await ctx.status())

    async def emergency_stop(request):
        ctl = await ctx.engine.get(timeout=1.0)
        log.warning("EMERGENCY STOP requested through the API from %s", request.remote)
        try:
            await asyncio.wait_for(ctl.emergency_stop(), ctx.timeout)
        except asyncio.TimeoutError:
            raise ApiError(503, "engine_timeout", f"the emergency stop was sent but not confirmed within "
                                                  f"{ctx.timeout:g} s; use the machine's hardware E-stop") from None
        except Exception as e:
            raise ApiError(503, "engine_error", f"emergency stop failed: {type(e).__name__}: {e}; use the "
                                                f"machine's hardware E-stop") from None
        return web.json_response({"stopped": True, "status": await ctx.status()})

    async def reset(request):
        ctl = await ctx.engine.get(timeout=1.0)
        fn = getattr(ctl, "reset", None)
        if fn is None:
            raise ApiError(503, "engine_unavailable", "this print engine has no reset")
        try:
            await asyncio.wait_for(fn(), ctx.timeout)
        except asyncio.TimeoutError:
            raise ApiError(503, "engine_timeout", f"the reset did not finish within {ctx.timeout:g} s") from None
        except Exception as e:
            raise ApiError(503, "machine_unreachable", f"reset failed: {type(e).__name__}: {e}; check the machine "
                                                       f"and the inkjet/drive settings") from None
        ctx.engine.error = None
        log.info("printer reset through the API")
        return web.json_response({"reset": True, "status": await ctx.status()})

    async def live_png(request):
        kind = request.match_info["kind"]
        if kind not in ("disk", "strip"):
            raise ApiError(404, "not_found", f"no live picture {kind!r}; use disk.png or strip.png")
        marker = request.query.get("marker", "1") not in ("0", "false", "no")
        ctl = await ctx.engine.get(timeout=1.0)
        try:
            data = await asyncio.to_thread(ctl.live_png, kind, marker)
            if inspect.isawaitable(data):
                data = await data
        except Exception as e:
            raise ApiError(503, "engine_error", f"the live picture is not available: {type(e).__name__}: {e}")
        if not data:
            raise ApiError(404, "not_found", "no live picture yet: nothing is printing")
        return web.Response(body=bytes(data), content_type="image/png", headers={"Cache-Control": "no-store"})

    router.add_get("/api/printer", printer)
    router.add_post("/api/printer/emergency_stop", emergency_stop)
    router.add_post("/api/printer/reset", reset)
    router.add_get("/api/printer/live/{kind}.png", live_png)
