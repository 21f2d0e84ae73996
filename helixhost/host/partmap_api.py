"""``GET /api/jobs/{id}/partmap.png?rev=N`` (role viewer): which part is at each pixel of the live disk
(:mod:`helixhost.host.partmap`), so the dashboard can highlight the part under the pointer and exclude the
part clicked.  Mounted by helixhost.api through :func:`add_routes`; the job's parts are placed once per job
and file content (in a worker thread, never on the streaming loop), label images are cached per revolution."""
from __future__ import annotations

import asyncio
import collections
import os

MESH_CACHE = 2           # jobs whose placed part meshes are kept
IMAGE_CACHE = 32         # label images kept (job, revolution)


def add_routes(router, api) -> None:
    from aiohttp import web

    from .http.errors import ApiError
    meshes: "collections.OrderedDict[tuple, list]" = collections.OrderedDict()
    images: "collections.OrderedDict[tuple, bytes]" = collections.OrderedDict()
    locks: dict[int, asyncio.Lock] = {}

    def place(src: str, units: str, machine) -> list:
        from pathlib import Path

        from ..geometry import builtin
        from ..geometry.model import Job, Part, normalize_units, prepare
        if src.startswith("builtin:"):
            fn = getattr(builtin, src.split(":", 1)[1], None)
            if fn is None or not callable(fn):
                raise ValueError(f"no built-in model {src!r} (there is builtin:propeller)")
            return [fn(machine)]
        model = src
        if units != "mm" and Path(src).suffix.lower() not in (".yaml", ".yml"):
            model = Job(name=Path(src).stem, parts=[Part(Path(src), normalize_units(units, src))], source=src)
        pm = prepare(model, machine)
        return list(pm.part_meshes or [pm.mesh])

    async def part_meshes(jid: int, job: dict, machine) -> tuple[tuple, list]:
        f = job["file"]
        units = (job.get("options") or {}).get("units", "mm")
        if f.startswith("builtin:"):
            src, sha = f, f
        else:
            src = str(await api.call(api.store.file_path, f))
            sha = (await api.call(api.store.get_file, f))["sha256"]
        key = (jid, sha, units)
        async with locks.setdefault(jid, asyncio.Lock()):
            if key not in meshes:
                try:
                    meshes[key] = await asyncio.to_thread(place, src, units, machine)
                except (ValueError, OSError) as e:
                    raise ApiError(422, "invalid_model", f"job {jid}: " + str(e).replace(
                        str(api.store.files_dir) + os.sep, "")) from None
                while len(meshes) > MESH_CACHE:
                    meshes.popitem(last=False)
            meshes.move_to_end(key)
            return key, meshes[key]

    async def partmap(request):
        from .partmap import disk_frame, label_image, label_png
        jid = api.job_id(request)
        job = await api.call(api.store.get_job, jid)
        machine = api.machine_profile()
        top = int(machine.build_height_mm / machine.layer_mm) + 1
        raw = request.query.get("rev")
        if raw is None:
            raise ApiError(400, "bad_request", f"give the revolution: ?rev=N (0..{top}; the live status "
                                               f"'revolution' is the one the disk shows)")
        try:
            n = int(raw)
            if not 0 <= n <= top:
                raise ValueError
        except ValueError:
            raise ApiError(400, "bad_request", f"rev={raw!r}: give a whole revolution number 0..{top}") from None
        key, parts = await part_meshes(jid, job, machine)
        ik = key + (n,)
        data = images.get(ik)
        if data is None:
            data = await asyncio.to_thread(lambda: label_png(label_image(parts, machine, n)))
            images[ik] = data
            while len(images) > IMAGE_CACHE:
                images.popitem(last=False)
        fr = disk_frame(machine)
        return web.Response(body=data, content_type="image/png", headers={
            "Cache-Control": "no-store", "X-Revolution": str(n), "X-Parts": str(len(parts)),
            "X-Disk-Span-Mm": str(fr["span_mm"]), "Access-Control-Expose-Headers": "X-Revolution, X-Parts"})

    router.add_get("/api/jobs/{id}/partmap.png", partmap)


def openapi_paths(_op, _err, _png, job_id) -> dict:
    return {"/api/jobs/{id}/partmap.png": {"get": _op(
        "Which part is at each pixel of the live disk for revolution rev (RGB PNG on the disk picture's grid: "
        "part index = R * 256 + G, 0 = none; the dashboard highlights and excludes the part clicked)", {
            "200": _png("part-label image"), "400": _err("no or a bad revolution"), "404": _err("no such job"),
            "422": _err("the job's model cannot be used")}, tag="jobs",
        params=[job_id, {"name": "rev", "in": "query", "required": True, "schema": {"type": "integer", "minimum": 0},
                         "description": "the revolution (the live status 'revolution' is the one the disk shows)"}])}}
