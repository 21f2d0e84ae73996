"""``POST /api/jobs/pack``, and packing as a background task with progress and cancel (issue 13): a route
component (:func:`add_routes`) over the planning helpers of :mod:`helixhost.host.planning_api`.

``POST /api/jobs/pack`` with ``"background": true`` (operator) answers 202 at once with the task; the packer
(:func:`helixhost.planning.pack.pack`) runs in a worker thread and reports after each copy placed.

* ``GET /api/jobs/pack/{task}`` (viewer) -> ``{"task": {id, state, done, total, label, progress, started,
  finished, seconds, message, result?, error?}}``; state ``running | done | failed | cancelled``; ``result``
  (when done) is what the synchronous call answers (file, picture_png_base64, summary, placements, message);
  ``error`` (failed) is ``{code, message[, unplaced]}`` as the API's errors.
* ``DELETE /api/jobs/pack/{task}`` (operator) cancels a running packing (202, the task says ``cancelling``
  until the packer stops, then ``cancelled``; nothing is stored); 409 for a finished one.
* WebSocket: ``{"type": "pack", "task": {...}}`` (without the picture) on progress (at most 5 a second) and
  when it ends.

One packing runs at a time (a second is refused, 409 naming the running task: the controller PC has two
cores and the print's workers come first); the last 16 tasks are kept in memory.
"""
from __future__ import annotations

import asyncio
import secrets
import threading
import time

from aiohttp import web

from .http.errors import ApiError
from .planning_api import pack_answer, pack_request, run_pack

KEEP = 16
PUBLISH_MIN_S = 0.2


class PackTask:
    def __init__(self, req: dict):
        self.id = secrets.token_hex(6)
        self.req = req
        self.state = "running"
        self.done, self.total, self.label = 0, sum(int(s.copies) for s in req["specs"]), ""
        self.started, self.finished = time.time(), None
        self.cancel = threading.Event()
        self.result: dict | None = None
        self.error: dict | None = None
        self.message = f"packing {self.total} parts"
        self._published = 0.0

    def to_dict(self, result: bool = True) -> dict:
        d = {"id": self.id, "state": "cancelling" if self.state == "running" and self.cancel.is_set() else self.state,
             "done": self.done, "total": self.total, "label": self.label,
             "progress": round(self.done / self.total, 4) if self.total else 0.0,
             "started": self.started, "finished": self.finished,
             "seconds": round((self.finished or time.time()) - self.started, 2), "message": self.message}
        if self.error is not None:
            d["error"] = self.error
        if self.result is not None:
            d["result"] = self.result if result else {k: v for k, v in self.result.items() if k != "picture_png_base64"}
        return d


class PackTasks:
    """The packing tasks of one API (``ctx``): started, followed and cancelled over HTTP."""

    def __init__(self, ctx):
        self.ctx = ctx
        self.tasks: dict[str, PackTask] = {}

    def publish(self, task: PackTask, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - task._published >= PUBLISH_MIN_S:
            task._published = now
            self.ctx.hub.publish({"type": "pack", "task": task.to_dict(result=False)})

    async def pack_job(self, request):
        """Body ``{"parts": [{"file": NAME, "copies": N, "units": "mm"}], "gap_mm": 3, "rotate": "z",
        "name": "...", "partial": false}`` -> 201 ``{"file": job.yaml (a stored file), "picture_png_base64",
        "summary", "placements"}``; 422 ``does_not_fit`` with ``unplaced`` when not all fit (unless partial).
        ``"background": true`` -> 202 ``{"task": ...}`` at once: the packing runs as a task with progress and
        cancel (GET / DELETE /api/jobs/pack/{task})."""
        body = await self.ctx.json_body(request)
        req = await pack_request(self.ctx, body)
        if body.get("background"):
            return await self.start(req)
        res = await run_pack(self.ctx, req)
        return web.json_response(await pack_answer(self.ctx, req, res), status=201)

    async def start(self, req: dict):
        tasks = self.tasks
        running = [t for t in tasks.values() if t.state == "running"]
        if running:
            raise ApiError(409, "busy", f"a packing is running already (task {running[0].id}, {running[0].done} of "
                                        f"{running[0].total} parts): wait for it, or cancel it with DELETE "
                                        f"/api/jobs/pack/{running[0].id}",
                           extra={"task": running[0].to_dict(result=False)})
        task = PackTask(req)
        tasks[task.id] = task
        for old in [t for t in tasks.values() if t.state != "running"][:-KEEP]:
            del tasks[old.id]
        loop = asyncio.get_running_loop()

        def progress(done, total, label):              # in the packer's thread
            def update():
                task.done, task.total, task.label = int(done), int(total), str(label)
                task.message = f"placed {done} of {total} parts ({label})"
                self.publish(task)
            loop.call_soon_threadsafe(update)

        task.runner = self.ctx.spawn(self._run(task, req, progress), name=f"pack-{task.id}")  # cancelled at stop
        self.publish(task, force=True)
        return web.json_response({"task": task.to_dict(), "message": f"packing {task.total} parts as task "
                                                                     f"{task.id}: GET /api/jobs/pack/{task.id} for "
                                                                     f"its progress, DELETE to cancel"}, status=202)

    async def _run(self, task: PackTask, req: dict, progress) -> None:
        from ..planning.pack import PackCancelled
        try:
            res = await run_pack(self.ctx, req, progress, task.cancel)
            if task.cancel.is_set():
                raise PackCancelled("packing cancelled")
            task.result = await pack_answer(self.ctx, req, res)
            task.state, task.done = "done", task.total
            task.message = task.result["message"]
        except asyncio.CancelledError:              # the daemon stops: stop the packer's thread too
            task.cancel.set()
            task.state, task.message = "cancelled", "cancelled: the daemon stopped"
            raise
        except PackCancelled:
            task.state, task.message = "cancelled", f"cancelled after {task.done} of {task.total} parts; nothing stored"
        except ApiError as e:
            task.state, task.message = "failed", e.message
            task.error = {"code": e.code, "message": e.message, **(e.extra or {})}
        except Exception as e:                      # never a silent task: say what broke
            task.state, task.message = "failed", f"packing failed: {type(e).__name__}: {e}"
            task.error = {"code": "internal", "message": task.message}
        finally:
            task.finished = time.time()
            self.publish(task, force=True)

    def find(self, request) -> PackTask:
        tid = request.match_info["task"]
        task = self.tasks.get(tid)
        if task is None:
            raise ApiError(404, "not_found", f"no packing task {tid!r} (tasks are kept in memory until the daemon "
                                             f"restarts, the last {KEEP}); start one with POST /api/jobs/pack "
                                             f'and "background": true')
        return task

    async def get(self, request):
        return web.json_response({"task": self.find(request).to_dict()})

    async def cancel(self, request):
        task = self.find(request)
        if task.state != "running":
            raise ApiError(409, "illegal_transition", f"packing task {task.id} is {task.state}: only a running "
                                                      f"packing can be cancelled",
                           extra={"task": task.to_dict(result=False)})
        task.cancel.set()
        self.publish(task, force=True)
        return web.json_response({"task": task.to_dict(), "message": f"cancelling packing task {task.id}"}, status=202)


def add_routes(router, ctx) -> None:
    packs = PackTasks(ctx)
    router.add_post("/api/jobs/pack", packs.pack_job)
    router.add_get("/api/jobs/pack/{task}", packs.get)
    router.add_delete("/api/jobs/pack/{task}", packs.cancel)


def openapi_paths(_op, _json, _err) -> dict:
    tid = {"name": "task", "in": "path", "required": True, "schema": {"type": "string"}}
    return {"/api/jobs/pack/{task}": {
        "get": _op("A background packing task: state (running, done, failed, cancelled), done/total parts, "
                   "progress; result (as POST /api/jobs/pack answers) when done, error when failed", {
                       "200": _json("task"), "404": _err("no such task")}, tag="jobs", params=[tid]),
        "delete": _op("Cancel a running packing (nothing is stored)", {
            "202": _json("task, cancelling"), "404": _err("no such task"),
            "409": _err("the packing has finished")}, tag="jobs", params=[tid])}}
