"""The build record over HTTP (issue 22), role viewer:

* ``GET /api/jobs/{id}/record`` -> ``{"record": {...}, "sha256": {"record.json", "record.pdf"}, "reproducible",
  "files": {...}}``: the record (helixhost.host.record), both files written to ``data_dir/records/job_<id>/``
  and their sha256 in the audit trail;
* ``GET /api/jobs/{id}/record.pdf`` -> the PDF itself (the dashboard's button downloads it);
* ``GET /api/jobs/{id}/parts`` -> the job's build UUID and each part's serial and UUID (the part map shows
  them; assigned now if the job has none yet).

The work (placing the parts, the estimate, the PDF) runs on a worker thread, one record of a job at a time.
"""
from __future__ import annotations

import asyncio

from ...extras import MissingExtra
from ..http.errors import ApiError


def add_routes(router, ctx) -> None:
    from aiohttp import web
    locks: dict[int, asyncio.Lock] = {}

    def folder(jid: int):
        return ctx.settings.data_dir / "records" / f"job_{jid}"

    def pattern():
        return getattr(ctx.settings.print, "serial_pattern", None)

    async def make(request):
        from .. import record
        from ..access import PRINCIPAL
        jid = ctx.job_id(request)
        await ctx.call(ctx.store.get_job, jid)                 # 404 for a job that does not exist
        p = request.get(PRINCIPAL)
        async with locks.setdefault(jid, asyncio.Lock()):
            try:
                return await ctx.call(record.write, ctx.store, jid, ctx.machine_profile(), folder(jid), pattern(),
                                      ctx.settings.data_dir / "records" / "cache", getattr(p, "name", None),
                                      getattr(p, "role", None), request.remote)
            except ApiError:
                raise
            except MissingExtra as e:        # a plain install: the PDF needs helixhost[record]
                raise ApiError(501, "extra_missing", f"job {jid}: the build record cannot be made here: {e}") from None
            except (ValueError, OSError) as e:
                raise ApiError(422, "record_failed", f"job {jid}: the build record cannot be made: {e}") from None

    async def get_record(request):
        out = await make(request)
        return web.json_response({"record": out["record"], "sha256": out["sha256"], "reproducible": out["reproducible"],
                                  "files": {"json": str(out["json"]), "pdf": str(out["pdf"])}})

    async def get_pdf(request):
        out = await make(request)
        data = await asyncio.to_thread(out["pdf"].read_bytes)
        jid = out["record"]["build"]["job_id"]
        return web.Response(body=data, content_type="application/pdf", headers={
            "Content-Disposition": f'attachment; filename="record-job{jid}.pdf"',
            "X-Record-Sha256": out["sha256"]["record.pdf"], "Cache-Control": "no-store"})

    async def get_parts(request):
        from .. import serials
        jid = ctx.job_id(request)
        job = await ctx.call(ctx.store.get_job, jid)
        try:
            got = await ctx.call(serials.ensure, ctx.store, job, pattern() or serials.DEFAULT_PATTERN,
                                 ctx.machine_profile(), False)
        except ApiError:
            raise
        except (ValueError, OSError) as e:
            raise ApiError(422, "invalid_model", f"job {jid}: its parts cannot be placed: {e}") from None
        return web.json_response({"job": jid, "build": got["build"], "parts": got["parts"],
                                  "excluded": (job.get("options") or {}).get("excluded") or []})

    router.add_get("/api/jobs/{id}/record", get_record)
    router.add_get("/api/jobs/{id}/record.pdf", get_pdf)
    router.add_get("/api/jobs/{id}/parts", get_parts)


def openapi_paths(_op, _json, _err, job_id) -> dict:
    pdf = {"description": "the record as PDF", "content": {"application/pdf": {"schema": {"type": "string",
                                                                                         "format": "binary"}}}}
    return {
        "/api/jobs/{id}/record": {"get": _op(
            "The job's build record (serials, machine and profile sha256, driver, operator, events with line and "
            "reason, binder per part fired vs estimate, fidelity, checks, material lots); writes record.json and "
            "record.pdf under data_dir/records/job_<id>/ and puts their sha256 into the audit trail", {
                "200": _json("the record"), "404": _err("no such job"), "422": _err("the record cannot be made"),
                "501": _err("this install lacks the PDF's reportlab (pip install 'helixhost[record]')")},
            tag="jobs", params=[job_id])},
        "/api/jobs/{id}/record.pdf": {"get": _op("The job's build record as PDF (written as for GET .../record)", {
            "200": pdf, "404": _err("no such job"), "422": _err("the record cannot be made"),
            "501": _err("this install lacks the PDF's reportlab (pip install 'helixhost[record]')")}, tag="jobs",
            params=[job_id])},
        "/api/jobs/{id}/parts": {"get": _op("The job's build UUID and each part's serial and UUID", {
            "200": _json("serials"), "404": _err("no such job"), "422": _err("the job's model cannot be placed")},
            tag="jobs", params=[job_id])}}
