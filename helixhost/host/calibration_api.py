"""The daemon's calibration API (issue 14): make a calibration job, enter its readings.

- ``POST /api/calibration/{kind}``: the job for the daemon's machine is added to the files and queued
  (start it like any job); the answer carries the sheet's text, ``GET /api/calibration/{kind}/sheet.png``
  its picture.
- ``POST /api/calibration/apply/{kind}`` ``{"readings": {...}, "write": false}``: the new profile values,
  validated, as a diff; with ``"write": true`` they are stored (old values in the dated history).  The
  running daemon and any job it prints keep the profile they loaded: the change applies after a restart.

Readings: nozzle-check ``{"missing": [17], "restored": []}``; head-align ``{"seams": [[1, -2, 1]]}``
(seam, angle index, radius index); density-ladder ``{"step": 5}`` or ``{"fill": 0.6}``; coupon
``{"plate_x": 60.3, "hole_4": 3.7, ...}`` (mm).
"""
from __future__ import annotations

import asyncio
import tempfile
from pathlib import Path

from ..calibration.jobs import KINDS

__all__ = ["add_routes", "openapi_paths"]


def _kind(request) -> str:
    from .http.errors import ApiError
    k = request.match_info["kind"]
    if k not in KINDS:
        raise ApiError(404, "not_found", f"no calibration {k!r}; there are: {', '.join(KINDS)}")
    return k


def _who(request):
    from .access import PRINCIPAL
    return getattr(request.get(PRINCIPAL), "name", None)


def add_routes(router, api) -> None:
    """Register the calibration routes on the daemon's aiohttp router (``api``: helixhost.api.Api)."""
    from aiohttp import web

    from .http.errors import ApiError
    from ..config import ConfigError

    def make(kind: str, machine):
        from ..calibration.jobs import coupon_mesh, generate
        with tempfile.TemporaryDirectory(prefix="helixhost-cal-") as d:
            job = generate(kind, machine, d)
            if kind == "coupon":
                import io
                buf = io.BytesIO()
                coupon_mesh().export(buf, file_type="stl")
                name, data = "coupon.stl", buf.getvalue()
            else:
                name, data = job.job_file.name, job.job_file.read_bytes()
            return name, data, job.sheet_txt.read_text(), job.sheet_png.read_bytes()

    async def create(request):
        kind = _kind(request)
        machine = api.machine_profile()
        try:
            name, data, sheet, _ = await asyncio.to_thread(make, kind, machine)
        except ValueError as e:
            raise ApiError(422, "invalid_model", f"{kind} for {machine.name}: {e}") from None
        stored = await api.call(api.store.add_file, name, data)
        api.hub.publish({"type": "file", "event": "uploaded", "file": await api.call(api.store.get_file, stored)})
        job = await api.call(api.store.create_job, stored, f"{kind} ({machine.name})", {"units": "mm"},
                              machine=machine.name)
        api.publish_job("created", job)
        return web.json_response({"job": job, "file": stored, "sheet": sheet,
                                  "message": f"job {job['id']} queued: {kind}; start it, then read the print "
                                             f"as the sheet says"}, status=201)

    async def sheet_png(request):
        kind = _kind(request)
        machine = api.machine_profile()
        try:
            png = (await asyncio.to_thread(make, kind, machine))[3]
        except ValueError as e:
            raise ApiError(422, "invalid_model", f"{kind} for {machine.name}: {e}") from None
        return web.Response(body=png, content_type="image/png")

    def plan_of(kind, machine, rd):
        from ..calibration import apply as ap
        notes, fit = [], None
        if kind == "nozzle-check":
            changes = ap.nozzle_check(machine, [int(x) for x in rd.get("missing", [])],
                                      [int(x) for x in rd.get("restored", [])])
        elif kind == "head-align":
            changes = ap.head_align(machine, [tuple(int(v) for v in s) for s in rd.get("seams", [])])
        elif kind == "density-ladder":
            changes, notes = ap.density_ladder(machine, rd.get("step"), rd.get("fill"))
        else:
            changes, notes, fit = ap.coupon(machine, {k: float(v) for k, v in rd.items()})
        return ap.plan(machine, kind, changes, rd, notes, fit)

    async def apply_readings(request):
        from ..calibration import apply as ap
        kind = _kind(request)
        body = await api.json_body(request)
        rd = body.get("readings")
        if not isinstance(rd, dict) or not rd:
            raise ApiError(400, "bad_request", 'give the readings: {"readings": {...}, "write": false} '
                                               '(see GET /api/openapi.json, calibration)')
        machine = api.machine_profile()
        try:
            pl = await asyncio.to_thread(plan_of, kind, machine, rd)
            written = bool(body.get("write")) and bool(pl.changes)
            if written:
                await asyncio.to_thread(ap.write, pl)
            if kind == "nozzle-check" and body.get("write"):      # head health history (issue 23)
                from .headhealth import record_check
                outs = pl.changes[0].new if pl.changes else machine.nozzles_out
                await api.call(record_check, api.store, machine, outs, _who(request))
        except (ConfigError, TypeError, ValueError) as e:
            raise ApiError(422, "invalid_readings", f"{kind}: {e}") from None
        msg = ("nothing to change" if not pl.changes else
               f"written to {pl.profile}; the daemon and any running job keep the profile they loaded: restart "
               f"the daemon to use it" if written else "validated, not written (send \"write\": true to store it)")
        return web.json_response({"profile": str(pl.profile), "changes": [
            {"key": c.key, "old": c.old, "new": c.new} for c in pl.changes], "diff": pl.diff, "notes": pl.notes,
            "fit": pl.fit, "written": written, "message": msg})

    router.add_post("/api/calibration/{kind}", create)
    router.add_get("/api/calibration/{kind}/sheet.png", sheet_png)
    router.add_post("/api/calibration/apply/{kind}", apply_readings)


def openapi_paths(_op, _json, _err, _png) -> dict:
    kind = {"name": "kind", "in": "path", "required": True, "schema": {"type": "string", "enum": list(KINDS)}}
    return {
        "/api/calibration/{kind}": {"post": _op("Queue a calibration job for the daemon's machine", {
            "201": _json("job queued; sheet = what to read off the print and where to enter it"),
            "404": _err("no such calibration")}, tag="calibration", params=[kind])},
        "/api/calibration/{kind}/sheet.png": {"get": _op("The calibration's sheet as a picture", {
            "200": _png("sheet"), "404": _err("no such calibration")}, tag="calibration", params=[kind])},
        "/api/calibration/apply/{kind}": {"post": _op("Readings -> new profile values (diff; write: true stores them)", {
            "200": _json("changes, diff, notes, fit, written"), "400": _err("no readings"),
            "422": _err("readings out of range or a profile the machine would refuse")},
            tag="calibration", params=[kind],
            body={"required": True, "content": {"application/json": {"schema": {
                "type": "object", "required": ["readings"],
                "properties": {"readings": {"type": "object"}, "write": {"type": "boolean"}}}}}})},
    }
