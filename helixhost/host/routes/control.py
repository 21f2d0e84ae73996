"""Route component: a job's control: ``POST /api/jobs/{id}/start``, ``/pause``, ``/resume``, ``/abort``.

A start claims the job in the store (exactly one racing client gets past), hands it to the print engine and
answers 200 once the print runs, or 202 when it is still starting after ``server.control_timeout_s`` (the
WebSocket follows it). Pause and resume are serialised; an interrupted print resumes from its journal."""
from __future__ import annotations

import asyncio
import logging
import secrets

from aiohttp import web

from ..http.errors import ApiError, EngineUnavailable
from ..store import ACTIVE_STATES, StoreError
from .common import engine_error

log = logging.getLogger("helixhost.api")


def _where(task: asyncio.Task) -> str:
    """Where a task waits (its coroutine chain): the diagnosis of a control that timed out (chaos finding 7)."""
    where, c = [], task.get_coro()
    while c is not None and len(where) < 30:
        f = getattr(c, "cr_frame", None) or getattr(c, "gi_frame", None)
        if f is not None:
            where.append(f"  {f.f_code.co_filename}:{f.f_lineno} in {f.f_code.co_name}")
        c = getattr(c, "cr_await", None) or getattr(c, "gi_yieldfrom", None)
    return "\n".join(where)


class Control:
    def __init__(self, ctx):
        self.ctx = ctx
        self.lock = asyncio.Lock()                  # serialises pause/resume checks + calls
        self.aborting: set[int] = set()
        self.starting: set[asyncio.Task] = set()

    async def job(self, jid):
        return await self.ctx.call(self.ctx.store.get_job, jid)

    async def job_or_none(self, jid):
        try:
            return await self.job(jid)
        except ApiError:
            return None

    def _release_if_not_started(self, jid, owner):     # in a worker thread
        store = self.ctx.store
        try:
            if store.get_job(jid)["state"] not in ACTIVE_STATES:
                store.release(jid, owner)
        except StoreError:
            pass

    async def release_if_not_started(self, jid, owner):
        await asyncio.to_thread(self._release_if_not_started, jid, owner)

    async def start(self, jid: int) -> web.Response:
        ctx = self.ctx
        owner = f"api-{secrets.token_hex(4)}"
        job = await ctx.call(ctx.store.claim, jid, owner)
        try:
            ctl = await ctx.engine.get(ctx.timeout)
        except ApiError:
            await ctx.call(ctx.store.release, jid, owner)
            raise
        log.info("starting job %s (%s)", jid, job["name"])
        task = asyncio.ensure_future(ctl.start_job(jid))
        done, _ = await asyncio.wait({task}, timeout=ctx.timeout)
        if task in done:
            exc = task.exception()
            if exc is not None:
                await self.release_if_not_started(jid, owner)
                err = engine_error(ctx, "start", jid, exc)
                log.error("job %s did not start: %s", jid, err.message)
                try:
                    await ctx.call(ctx.store.add_event, jid, "error", err.message)
                except ApiError:
                    pass
                ctx.publish_job("state", await self.job_or_none(jid))
                raise err
            job = await self.job(jid)
            ctx.publish_job("state", job)
            return web.json_response({"job": job, "message": f"job {jid} started"})
        self.starting.add(task)
        task.add_done_callback(lambda t: self._start_done(t, jid, owner))
        return web.json_response({"job": await self.job(jid),
                                  "message": f"job {jid} is starting; follow GET /api/jobs/{jid} or the WebSocket"},
                                 status=202)

    def _start_done(self, t: asyncio.Task, jid, owner) -> None:
        if t.cancelled():                           # the daemon stops: release the claim now (no loop after)
            self.starting.discard(t)
            self._release_if_not_started(jid, owner)
            return
        self.ctx.spawn(self._started(t, jid, owner), name=f"started-{jid}")

    async def _started(self, t: asyncio.Task, jid, owner) -> None:
        """After a start that answered 202: release the claim if it failed, tell the clients."""
        self.starting.discard(t)
        if t.exception() is not None:
            await self.release_if_not_started(jid, owner)
            log.error("job %s did not start: %s", jid, engine_error(self.ctx, "start", jid, t.exception()).message)
        self.ctx.publish_job("state", await self.job_or_none(jid))

    async def job_start(self, request):
        jid = self.ctx.job_id(request)
        for check in getattr(self.ctx, "start_checks", ()):     # registered by components (materials, ...)
            await check(self.ctx, request, jid)
        return await self.start(jid)

    async def _pause_resume(self, request, op: str, need: str) -> web.Response:
        ctx = self.ctx
        jid = ctx.job_id(request)
        async with self.lock:
            job = await self.job(jid)
            if not (op == "resume" and job["state"] == "interrupted"):
                if job["state"] != need:
                    hint = ("it is already paused" if job["state"] == "paused" and op == "pause" else
                            "it is printing, not paused" if job["state"] == "printing" and op == "resume" else
                            f"it is {job['state']}; only a {need} job can be "
                            f"{'paused' if op == 'pause' else 'resumed'}")
                    raise ApiError(409, "illegal_transition", f"cannot {op} job {jid}: {hint}")
                ctl = await ctx.engine.get(ctx.timeout)
                try:
                    await asyncio.wait_for(getattr(ctl, op)(), ctx.timeout)
                except Exception as e:
                    t = getattr(ctl, "_task", None)
                    if isinstance(e, asyncio.TimeoutError) and t is not None and not t.done():
                        log.error("%s of job %s timed out after %g s; the print task waits at:\n%s", op, jid,
                                  ctx.timeout, _where(t))
                    raise engine_error(ctx, op, jid, e) from None
                job = await self.job(jid)
                ctx.publish_job("state", job)
                return web.json_response({"job": job, "message": f"job {jid} {op}d"})
        return await self.start(jid)                  # resume an interrupted print = start it from its journal

    async def job_pause(self, request):
        return await self._pause_resume(request, "pause", "printing")

    async def job_resume(self, request):
        return await self._pause_resume(request, "resume", "paused")

    async def job_abort(self, request):
        ctx = self.ctx
        jid = ctx.job_id(request)
        job = await self.job(jid)
        try:
            s = ctx.engine.status()
            engine_job = s.get("job_id") if s else None
        except Exception:
            engine_job = None
        engine_has_it = engine_job is not None and str(engine_job) == str(jid)
        if job["state"] in ACTIVE_STATES or (engine_has_it and job["state"] == "interrupted"):
            if jid in self.aborting:
                raise ApiError(409, "conflict", f"job {jid} is already being aborted by another request")
            self.aborting.add(jid)
            try:
                try:
                    ctl = await ctx.engine.get(ctx.timeout)
                except EngineUnavailable as e:
                    job = await ctx.call(ctx.store.set_state, jid, "aborted",
                                         f"aborted while the print engine was unavailable ({e.message})")
                    ctx.publish_job("state", job)
                    return web.json_response({"job": job, "message": f"job {jid} aborted (no engine was driving it)"})
                try:
                    await asyncio.wait_for(ctl.abort(), ctx.timeout)
                except Exception as e:
                    raise engine_error(ctx, "abort", jid, e) from None
            finally:
                self.aborting.discard(jid)
            job = await self.job(jid)
            if job["state"] not in ("aborted", "failed", "completed"):
                try:                                        # the engine stopped; make the record say so
                    job = await ctx.call(ctx.store.set_state, jid, "aborted", "aborted by the operator")
                except ApiError:
                    job = await self.job(jid)
        else:
            if job.get("owner"):
                raise ApiError(409, "conflict", f"job {jid} is being started right now; abort it again once it "
                                                f"is printing (or wait for the start to fail)")
            job = await ctx.call(ctx.store.set_state, jid, "aborted", "cancelled by the operator")
        log.info("job %s aborted", jid)
        ctx.publish_job("state", job)
        return web.json_response({"job": job, "message": f"job {jid} aborted"})

    async def cancel_starts(self, app) -> None:
        for t in list(self.starting):
            t.cancel()


def add_routes(router, ctx) -> None:
    c = Control(ctx)
    ctx.app.on_cleanup.append(c.cancel_starts)
    router.add_post("/api/jobs/{id}/start", c.job_start)
    router.add_post("/api/jobs/{id}/pause", c.job_pause)
    router.add_post("/api/jobs/{id}/resume", c.job_resume)
    router.add_post("/api/jobs/{id}/abort", c.job_abort)
