"""Build planning over HTTP: ``GET /api/jobs/{id}/estimate`` (a route component: :func:`add_routes`), and
the checked packing request, the packer and its answer that ``POST /api/jobs/pack``
(:mod:`helixhost.host.pack_tasks`) uses.  They run the planners in a worker thread (never on the event loop)
and answer in the API's error format (``ApiError``: code, message saying what to do)."""
from __future__ import annotations

import asyncio
import base64
import math
import os
import secrets

from aiohttp import web

MAX_COPIES = 1000


async def pack_request(api, body: dict) -> dict:
    """The checked packing request: specs, gap, rotate, name, partial, machine; ApiError naming the field."""
    from .http.errors import ApiError
    from ..planning.pack import ROTATE_MODES, PartSpec
    raw = body.get("parts")
    if not isinstance(raw, list) or not raw:
        raise ApiError(400, "bad_request", 'give the parts to pack: {"parts": [{"file": "<name from GET '
                                           '/api/files>", "copies": 2}]}')
    specs = []
    for i, p in enumerate(raw):
        if not isinstance(p, dict) or not isinstance(p.get("file"), str) or not p["file"]:
            raise ApiError(400, "bad_request", f'parts[{i}] must be an object with "file" (a name from GET /api/files)')
        copies = p.get("copies", 1)
        if not isinstance(copies, int) or isinstance(copies, bool) or not 1 <= copies <= MAX_COPIES:
            raise ApiError(400, "bad_request", f"parts[{i}].copies must be a whole number 1..{MAX_COPIES}")
        units = p.get("units", "mm")
        if not isinstance(units, str):
            raise ApiError(400, "bad_request", f'parts[{i}].units must be text such as "mm" or "inch"')
        f = p["file"]
        path = f if f.startswith("builtin:") else str(await api.call(api.store.file_path, f))
        specs.append(PartSpec(path, units, copies))
    gap = body.get("gap_mm", 3.0)
    if not isinstance(gap, (int, float)) or isinstance(gap, bool) or not math.isfinite(gap) or not 0 <= gap <= 100:
        raise ApiError(400, "bad_request", '"gap_mm" must be a number of millimetres 0..100')
    rotate = body.get("rotate", "z")
    if rotate not in ROTATE_MODES:
        raise ApiError(400, "bad_request", f'"rotate" must be one of {", ".join(ROTATE_MODES)}')
    name = body.get("name") or "packed"
    if not isinstance(name, str):
        raise ApiError(400, "bad_request", '"name" must be text')
    return {"specs": specs, "gap": float(gap), "rotate": rotate, "name": name,
            "partial": bool(body.get("partial", False)), "machine": api.machine_profile()}


async def run_pack(api, req: dict, progress=None, cancel=None):
    """Pack in a worker thread; the packer's errors as ApiErrors (PackCancelled passes through)."""
    from .http.errors import ApiError
    from ..planning.pack import PackError, pack
    try:
        return await asyncio.to_thread(pack, req["specs"], req["machine"], req["gap"], req["rotate"], None,
                                       progress, cancel, req["name"])
    except PackError as e:
        raise ApiError(400, "bad_request", str(e)) from None
    except (ValueError, OSError) as e:              # MeshError and friends: the model cannot be used
        raise ApiError(422, "invalid_model", str(e).replace(str(api.store.files_dir) + os.sep, "")) from None


async def pack_answer(api, req: dict, res) -> dict:
    """Store the packed job file (and answer with it, its picture, summary and placements); 422
    ``does_not_fit`` with ``unplaced`` when not all fit (unless partial)."""
    from .http.errors import ApiError
    from ..planning.pack import pack_picture, write_job
    machine, gap, name = req["machine"], req["gap"], req["name"]
    if res.unplaced and not req["partial"]:
        raise ApiError(422, "does_not_fit", f"{len(res.unplaced)} parts do not fit {machine.name} with a {gap:g} mm "
                                            f"gap: {', '.join(res.unplaced)}; pack fewer copies, a smaller gap, "
                                            f'rotate "free", or send "partial": true to keep what fits',
                       extra={"unplaced": res.unplaced})
    files_dir = api.store.files_dir
    tmp = files_dir / f".pack-{secrets.token_hex(6)}.yaml"     # beside the parts: relative file names

    def write():
        write_job(res, tmp)
        pack_picture(res, tmp.with_suffix(".png"))
        try:
            job_name = api.store.add_file(f"{name}.yaml", tmp.read_bytes())
            pic = base64.b64encode(tmp.with_suffix(".png").read_bytes()).decode("ascii")
        finally:
            for q in (tmp, tmp.with_suffix(".png")):
                try:
                    q.unlink()
                except OSError:
                    pass
        return job_name, pic
    job_file, pic = await asyncio.to_thread(write)
    placements = [{"index": p.index, "label": p.label, "translate_mm": [round(x, 4) for x in p.translate_mm],
                   "rotate_deg": [round(x, 4) for x in p.rotate_deg], "z_top_mm": round(p.z_top_mm, 3)}
                  for p in res.placements]
    return {"file": job_file, "picture_png_base64": pic, "summary": res.summary(), "placements": placements,
            "message": f"packed {len(res.placements)} parts into {job_file}; queue it with "
                       f'POST /api/jobs {{"file": "{job_file}"}}'}


def add_routes(router, ctx) -> None:
    cache: dict = {}

    async def job_estimate(request):
        return await estimate_job(ctx, request, cache)
    router.add_get("/api/jobs/{id}/estimate", job_estimate)


async def estimate_job(api, request, cache: dict):
    """``GET /api/jobs/{id}/estimate[?preflight=0]`` -> the estimate of the job's file (one worker: the
    daemon does not fork its worker pool for this), cached per job and file content."""
    from .http.errors import ApiError
    from ..planning.estimate import PreflightError, estimate
    jid = api.job_id(request)
    job = await api.call(api.store.get_job, jid)
    pre = request.query.get("preflight", "1")
    if pre not in ("0", "1"):
        raise ApiError(400, "bad_request", f"preflight={pre!r}: give 0 (time and sand only) or 1 (default)")
    src = job["file"] if job["file"].startswith("builtin:") else str(await api.call(api.store.file_path, job["file"]))
    units = (job.get("options") or {}).get("units", "mm")
    sha = job["file"] if job["file"].startswith("builtin:") else (await api.call(api.store.get_file, job["file"]))["sha256"]
    key = (jid, sha, units, pre)
    if key in cache:
        return web.json_response({"estimate": cache[key]})

    def run():
        from ..geometry.model import Job, Part, normalize_units
        from pathlib import Path
        model = src
        if units != "mm" and not src.startswith("builtin:") and Path(src).suffix.lower() not in (".yaml", ".yml"):
            model = Job(name=Path(src).stem, parts=[Part(Path(src), normalize_units(units, src))], source=src)
        return estimate(model, api.machine_profile(), preflight=pre == "1", workers=1,
                        accel_rps2=api.settings.print.accel_rps2).to_dict()
    try:
        d = await asyncio.to_thread(run)
    except PreflightError as e:
        raise ApiError(422, "preflight_failed", str(e).replace(str(api.store.files_dir) + os.sep, ""),
                       extra={"revolution": e.revolution, "parts": e.parts}) from None
    except (ValueError, OSError) as e:
        raise ApiError(422, "invalid_model", f"job {jid}: " + str(e).replace(str(api.store.files_dir) + os.sep, "")) from None
    d["job_id"] = jid
    if len(cache) > 64:
        cache.clear()
    cache[key] = d
    return web.json_response({"estimate": d})
