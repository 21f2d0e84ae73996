"""Route component: uploaded files: ``GET/POST /api/files``, ``GET/DELETE /api/files/{name}``.

An upload is read in chunks up to ``server.upload_limit_mb`` (413 naming the limit), written and checked
(:func:`.common.validate_model`: the mesh loads and fits; a job file names only uploaded parts) in a worker
thread, then stored."""
from __future__ import annotations

import asyncio
import logging
import secrets

from aiohttp import web

from ..http.errors import ApiError
from ..store import InvalidName, sanitize_filename
from .common import validate_model

log = logging.getLogger("helixhost.api")
CHUNK = 256 * 1024


async def _read_upload(request, limit: int, limit_msg: str) -> tuple[str, bytes, dict]:
    """(file name, data, other fields) of a multipart upload; the rest drained when it is too large."""
    try:
        reader = await request.multipart()
    except Exception as e:
        raise ApiError(400, "bad_request", f"not a readable multipart upload: {e}") from None
    fname, data, fields = None, None, {}
    while True:
        part = await reader.next()
        if part is None:
            break
        if part.name == "file" and data is None:
            fname = part.filename or ""
            buf = bytearray()
            while chunk := await part.read_chunk(CHUNK):
                if len(buf) + len(chunk) > limit:
                    drained = 0              # drain the rest so the client reads our answer, not a reset
                    while drained < 4 * limit + 16 * 1024 * 1024 and (more := await request.content.read(CHUNK)):
                        drained += len(more)
                    raise ApiError(413, "payload_too_large", limit_msg)
                buf += chunk
            data = bytes(buf)
        elif part.name in ("units", "name"):
            fields[part.name] = (await part.read(decode=True))[:200].decode("utf-8", "replace").strip()
    if data is None:
        raise ApiError(400, "bad_request", "the upload has no 'file' field; send the model as multipart "
                                           "field 'file' (curl -F file=@part.stl)")
    return fname or "", data, fields


def add_routes(router, ctx) -> None:
    async def list_files(request):
        return web.json_response({"files": await ctx.call(ctx.store.list_files)})

    async def get_file(request):
        return web.json_response(await ctx.call(ctx.store.get_file, request.match_info["name"]))

    async def delete_file(request):
        name = request.match_info["name"]
        await ctx.call(ctx.store.delete_file, name)
        return web.json_response({"deleted": name})

    async def upload(request):
        limit = ctx.settings.server.upload_limit_bytes
        limit_msg = (f"upload too large: the limit is {ctx.settings.server.upload_limit_mb:g} MB "
                     f"(server.upload_limit_mb in the daemon's settings)")
        if not request.content_type.startswith("multipart/"):
            raise ApiError(400, "bad_request", "upload the file as multipart/form-data with the field 'file'")
        cl = request.content_length
        if cl is not None and cl > limit + 1024 * 1024 and cl > 4 * limit + 16 * 1024 * 1024:
            raise ApiError(413, "payload_too_large", limit_msg)
        fname, data, fields = await _read_upload(request, limit, limit_msg)
        if not fname:
            raise ApiError(400, "bad_request", "the uploaded 'file' has no file name; give one (e.g. part.stl)")
        if not data:
            raise ApiError(422, "invalid_model", f"{fname}: the file is empty")
        try:
            safe = sanitize_filename(fname)
        except InvalidName as e:
            raise ApiError(400, "invalid_name", str(e)) from None
        if safe != fname:
            log.info("upload %r stored under the safe name %r", fname, safe)
        units = fields.get("units") or "mm"
        tmp = ctx.store.files_dir / f".upload-{secrets.token_hex(6)}-{safe}"

        def check():
            try:
                tmp.write_bytes(data)
                return validate_model(ctx, tmp, safe, units)
            finally:
                tmp.unlink(missing_ok=True)
        report = await asyncio.to_thread(check)
        name = await ctx.call(ctx.store.add_file, safe, data)
        rec = await ctx.call(ctx.store.get_file, name)
        log.info("file %s uploaded (%d bytes)", name, len(data))
        ctx.hub.publish({"type": "file", "event": "uploaded", "file": rec})
        return web.json_response({"file": rec, "validated": report is not None, "report": report,
                                  "done": True}, status=201)

    router.add_get("/api/files", list_files)
    router.add_post("/api/files", upload)
    router.add_get("/api/files/{name}", get_file)
    router.add_delete("/api/files/{name}", delete_file)
