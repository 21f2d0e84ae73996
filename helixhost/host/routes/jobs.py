"""Route component: the job queue and its records: ``GET/POST /api/jobs``, ``GET/DELETE /api/jobs/{id}``,
``GET /api/jobs/{id}/preview.png`` (rendered in a worker thread, cached per job and file content) and
``GET /api/history``. Starting, pausing and aborting a job: :mod:`.control`."""
from __future__ import annotations

import asyncio
import io
import logging

from aiohttp import web

from ..http.errors import ApiError
from ..http.jsonutil import query_int
from .. import serials
from ..buildbox import parse_start_at
from .common import validate_model

log = logging.getLogger("helixhost.api")
PREVIEW_CACHE = 64


def render_preview(ctx, job: dict, src: str) -> bytes:
    """The job's preview PNG (in a worker thread: loading, slicing one picture and encoding it)."""
    try:
        from ...geometry.images import preview_image
        from ...geometry.model import prepare
        from ...geometry.slicer import HelixSlicer
    except Exception as e:
        raise ApiError(503, "preview_unavailable", f"previews are not available: {type(e).__name__}: {e}")
    machine = ctx.machine_profile()
    units = (job.get("options") or {}).get("units", "mm")
    try:
        img = preview_image(HelixSlicer(prepare(src, machine, units=units), machine))
    except Exception as e:
        raise ApiError(422, "invalid_model", f"job {job['id']}: cannot render a preview: "
                                             f"{str(e).replace(src, job['file'])}") from None
    if isinstance(img, (bytes, bytearray)):
        return bytes(img)
    from PIL import Image
    if not hasattr(img, "save"):
        import numpy as np
        img = Image.fromarray(np.asarray(img))
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


class Jobs:
    def __init__(self, ctx):
        self.ctx = ctx
        self.previews: dict[tuple, bytes] = {}
        self.preview_locks: dict[int, asyncio.Lock] = {}

    async def list_jobs(self, request):
        st = request.query.get("state")
        states = [s.strip() for s in st.split(",") if s.strip()] if st else None
        return web.json_response({"jobs": await self.ctx.call(self.ctx.store.list_jobs, states)})

    async def create_job(self, request):
        ctx = self.ctx
        body = await ctx.json_body(request)
        file = body.get("file")
        if not isinstance(file, str) or not file:
            raise ApiError(400, "bad_request", 'give the file to print: {"file": "<name from GET /api/files>"}')
        name = body.get("name")
        if name is not None and not isinstance(name, str):
            raise ApiError(400, "bad_request", '"name" must be text')
        units = body.get("units", "mm")
        if not isinstance(units, str):
            raise ApiError(400, "bad_request", '"units" must be text such as "mm", "cm", "m" or "inch"')
        options = body.get("options") or {}
        if not isinstance(options, dict):
            raise ApiError(400, "bad_request", '"options" must be a JSON object')
        options = dict(options, units=units)
        if body.get("start_at", options.get("start_at")) is not None:      # issue 24: held until its time
            try:
                options["start_at"] = parse_start_at(body.get("start_at", options.get("start_at")))
            except ValueError as e:
                raise ApiError(400, "bad_request", str(e)) from None
        path = file if file.startswith("builtin:") else await ctx.call(ctx.store.file_path, file)
        await asyncio.to_thread(validate_model, ctx, path, file, units)
        job = await ctx.call(ctx.store.create_job, file, name, options,
                             machine=getattr(ctx.machine, "name", None) or ctx.settings.machine.profile)
        await serials.queued(ctx, job)      # issue 22: part serials given, marks checked (422 and no job)
        log.info("job %s queued: %s (%s)", job["id"], job["name"], file)
        ctx.publish_job("created", job)
        return web.json_response({"job": job, "message": f"job {job['id']} queued"}, status=201)

    async def get_job(self, request):
        return web.json_response({"job": await self.ctx.call(self.ctx.store.get_job, self.ctx.job_id(request))})

    async def delete_job(self, request):
        jid = self.ctx.job_id(request)
        await self.ctx.call(self.ctx.store.delete_job, jid)
        for k in [k for k in self.previews if k[0] == jid]:
            self.previews.pop(k, None)
        log.info("job %s deleted", jid)
        self.ctx.publish_job("deleted", None, job_id=jid)
        return web.json_response({"deleted": jid})

    async def history(self, request):
        limit = query_int(request, "limit", 50)
        return web.json_response({"jobs": await self.ctx.call(self.ctx.store.history, limit),
                                  "events": await self.ctx.call(self.ctx.store.events, None, limit)})

    async def preview(self, request):
        ctx = self.ctx
        jid = ctx.job_id(request)
        job = await ctx.call(ctx.store.get_job, jid)
        builtin = job["file"].startswith("builtin:")
        st = job["file"] if builtin else (await ctx.call(ctx.store.get_file, job["file"]))["sha256"]
        key = (jid, st, (job.get("options") or {}).get("units", "mm"))
        data = self.previews.get(key)
        if data is None:
            async with self.preview_locks.setdefault(jid, asyncio.Lock()):
                data = self.previews.get(key)
                if data is None:
                    src = job["file"] if builtin else str(await ctx.call(ctx.store.file_path, job["file"]))
                    data = await asyncio.to_thread(self._cached_render, job, src, st)
                    if len(self.previews) > PREVIEW_CACHE:
                        self.previews.clear()
                    self.previews[key] = data
        return web.Response(body=data, content_type="image/png", headers={"Cache-Control": "max-age=60"})

    def _cached_render(self, job: dict, src: str, sha: str) -> bytes:
        """In a worker thread: the preview from the disk cache, or rendered and put there."""
        cache = self.ctx.settings.data_dir / "cache" / f"preview-{job['id']}-{str(sha)[:16].replace(':', '_')}.png"
        if cache.is_file():
            return cache.read_bytes()
        data = render_preview(self.ctx, job, src)
        try:
            cache.parent.mkdir(parents=True, exist_ok=True)
            cache.write_bytes(data)
        except OSError as e:
            log.warning("cannot cache preview %s: %s", cache, e)
        return data


def add_routes(router, ctx) -> None:
    jobs = Jobs(ctx)
    router.add_get("/api/jobs", jobs.list_jobs)
    router.add_post("/api/jobs", jobs.create_job)
    router.add_get("/api/jobs/{id}", jobs.get_job)
    router.add_delete("/api/jobs/{id}", jobs.delete_job)
    router.add_get("/api/jobs/{id}/preview.png", jobs.preview)
    router.add_get("/api/history", jobs.history)
