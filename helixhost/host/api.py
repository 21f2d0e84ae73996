"""HTTP + WebSocket API of the daemon (aiohttp), OctoPrint/Moonraker conventions.

``make_app(settings, store, api_key, machine=None, engine=..., ring=None) -> aiohttp.web.Application``

* JSON everywhere; errors ``{"error": {"code", "message"}}`` (401 missing key, 403 wrong key, 404,
  409 conflict, 413 too large, 422 unprintable model, 503 print engine unavailable).
* ``X-Api-Key`` required for ``/api/*`` except ``GET /api/version``; ``/websocket`` also takes
  ``?token=`` (one-shot, ``POST /api/access/oneshot``); the dashboard (``/``, ``/{file}``, ``/static/...``
  from ``helixhost/web/``) is open.  Roles, tokens, backoff and the audit trail: :mod:`helixhost.host.access`.
* Routes: see :mod:`helixhost.openapi` (kept in step by a test).

The API serves what it is given: the settings, the store and the print engine (``engine``, built by the
composition root, :class:`helixhost.host.daemon.Engine`, which wraps the ``PrintController``, created
lazily): if the engine cannot be imported or started, the API still serves files, jobs, history and logs,
and ``/api/printer`` says why the engine is unavailable.
"""
from __future__ import annotations

import asyncio
import hmac
import inspect
import io
import json
import logging
import mimetypes
import os
import secrets
import time
import traceback
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from .. import __version__
from .access import Access
from ..config import ConfigError
from .openapi import spec as openapi_spec
from .http.errors import HTTP_CODES as _HTTP_CODES, ApiError, EngineUnavailable, error_response
from .http.hub import Hub
from .http.jsonutil import jsonable as _jsonable
from . import store_calls
from .store import (ACTIVE_STATES, Conflict, IllegalTransition, InvalidName, JobStore, NotFound, StoreError,
                    sanitize_filename)

log = logging.getLogger("helixhost.api")

WEB_DIR = Path(__file__).resolve().parent.parent / "web"
API_VERSION = "0.1"
STATIC_RE = r"[A-Za-z0-9_.-]+\.(?:html|js|mjs|css|png|svg|ico|json|map|woff2?|txt|webmanifest|jpg|webp)"
PLACEHOLDER = """<!doctype html><html lang="en"><head><meta charset="utf-8"><title>helixhost</title></head>
<body style="font-family:sans-serif;max-width:40em;margin:3em auto"><h1>helixhost</h1>
<p>The print host daemon is running. The dashboard files (helixhost/web/index.html) are not installed.</p>
<p>The API is described at <a href="/api/openapi.json">/api/openapi.json</a> (send the X-Api-Key header).</p>
</body></html>"""


# ------------------------------------------------------------------------------------------------
# errors
# ------------------------------------------------------------------------------------------------
def _store_error(e: StoreError) -> ApiError:
    if isinstance(e, store_calls.StoreBusy):       # locked / full / read-only: try again later (s12h)
        return ApiError(503, e.code, str(e))
    if isinstance(e, NotFound):
        return ApiError(404, "not_found", str(e))
    if isinstance(e, IllegalTransition):
        return ApiError(409, "illegal_transition", str(e))
    if isinstance(e, Conflict):
        return ApiError(409, "conflict", str(e))
    if isinstance(e, InvalidName):
        return ApiError(400, "invalid_name", str(e))
    return ApiError(400, getattr(e, "code", "bad_request"), str(e))


# ------------------------------------------------------------------------------------------------
# WebSocket fan-out
# ------------------------------------------------------------------------------------------------
# ------------------------------------------------------------------------------------------------
# the application
# ------------------------------------------------------------------------------------------------
class Api:
    def __init__(self, settings, store: JobStore, api_key: str, machine=None, engine=None,
                 ring=None, web_dir: Path | None = None):
        self.settings = settings
        self.store = store
        self.api_key = api_key.encode("utf-8")
        self.machine = machine
        if engine is None:
            raise TypeError("the API needs the print engine it serves: build one with "
                            "helixhost.host.daemon.Engine(settings, store, machine) and pass engine=")
        self.engine = engine
        self.ring = ring
        self.web_dir = Path(web_dir) if web_dir is not None else WEB_DIR
        self.hub = Hub()
        self.timeout = float(settings.server.control_timeout_s)
        self._lock = asyncio.Lock()                 # serialises pause/resume checks + calls
        self._aborting: set[int] = set()
        self._preview_cache: dict[tuple, bytes] = {}
        self._preview_locks: dict[int, asyncio.Lock] = {}
        self._tasks: list[asyncio.Task] = []
        self._sockets: set[web.WebSocketResponse] = set()
        self._start_tasks: set[asyncio.Task] = set()
        self.access = Access(self, api_key)         # roles, one-shot tokens, backoff, audit (issue 15)

    # -- helpers ---------------------------------------------------------------------------------
    def _machine(self):
        if self.machine is None:
            from ..geometry.machine import Machine
            self.machine = Machine.load(self.settings.machine.profile)
        return self.machine

    async def _call(self, fn, *a, **kw):
        """Run a store call on a worker thread, a lock waited for at most store_calls.API_BUSY_MS (then 503
        naming the database); map its errors to API errors."""
        try:
            return await store_calls.call(self.store, fn, *a, **kw)
        except StoreError as e:
            raise _store_error(e) from None

    def _job_id(self, request) -> int:
        raw = request.match_info["id"]
        try:
            jid = int(raw)
            if jid < 1:
                raise ValueError
            return jid
        except ValueError:
            raise ApiError(404, "not_found", f"{raw!r} is not a job number; GET /api/jobs lists the jobs") from None

    def publish_job(self, event: str, job: dict | None, **extra) -> None:
        msg = {"type": "job", "event": event, "job": job}
        msg.update(extra)
        self.hub.publish(_jsonable(msg))

    # -- the surface route components use (helixhost.host.http): public names for the helpers above --
    def machine_profile(self):
        """The daemon's machine profile (loaded on first use)."""
        return self._machine()

    async def call(self, fn, *a, **kw):
        """A store call on a worker thread, errors mapped to ApiError (see ``_call``)."""
        return await self._call(fn, *a, **kw)

    def job_id(self, request) -> int:
        """The ``{id}`` of the route as a job number, 404 if it is not one."""
        return self._job_id(request)

    async def json_body(self, request) -> dict:
        """The request's JSON body (``{}`` if none), 400 if it is not JSON."""
        return await self._json_body(request)

    async def _json_body(self, request) -> dict:
        if not request.can_read_body:
            return {}
        try:
            body = await request.json()
        except (json.JSONDecodeError, UnicodeDecodeError, ValueError) as e:
            raise ApiError(400, "bad_request", f"the request body is not valid JSON: {e}") from None
        if not isinstance(body, dict):
            raise ApiError(400, "bad_request", "the request body must be a JSON object")
        return body

    # -- middlewares -----------------------------------------------------------------------------
    @web.middleware
    async def mw_errors(self, request, handler):
        try:
            return await handler(request)
        except ApiError as e:
            return error_response(e.status, e.code, e.message, e.extra)
        except web.HTTPException as e:
            if e.status < 400:
                raise
            if e.status == 413:
                msg = (f"upload too large: the limit is {self.settings.server.upload_limit_mb:g} MB "
                       f"(server.upload_limit_mb)")
            elif e.status == 404:
                msg = f"no such route or file: {request.method} {request.path} (GET /api/openapi.json lists the API)"
            elif e.status == 405:
                msg = f"{request.method} is not allowed on {request.path}"
            else:
                msg = e.text or e.reason
            return error_response(e.status, _HTTP_CODES.get(e.status, "http_error"), msg)
        except asyncio.CancelledError:
            raise
        except Exception as e:
            log.error("internal error in %s %s: %s\n%s", request.method, request.path, e, traceback.format_exc())
            return error_response(500, "internal", f"internal error: {type(e).__name__}: {e}; the daemon keeps "
                                                   f"running; see the log (GET /api/logs) and report it")

    @web.middleware
    async def mw_cors(self, request, handler):
        origins = self.settings.server.cors_origins
        origin = request.headers.get("Origin")
        allowed = bool(origin) and ("*" in origins or origin.rstrip("/") in origins)
        if request.method == "OPTIONS" and request.headers.get("Access-Control-Request-Method"):
            if not allowed:
                return error_response(403, "forbidden", f"origin {origin!r} is not in server.cors_origins")
            resp = web.Response(status=204)
        else:
            resp = await handler(request)
        if allowed:
            resp.headers["Access-Control-Allow-Origin"] = origin
            resp.headers["Vary"] = "Origin"
            resp.headers["Access-Control-Allow-Headers"] = "X-Api-Key, Content-Type"
            resp.headers["Access-Control-Allow-Methods"] = "GET, POST, DELETE, OPTIONS"
        return resp

    @web.middleware
    async def mw_auth(self, request, handler):
        await self.access.authenticate(request)     # raises 401/403/429; sets request["principal"]
        return await handler(request)

    # -- dashboard ---------------------------------------------------------------------------------
    async def index(self, request):
        f = self.web_dir / "index.html"
        if f.is_file():
            try:
                f = self._web_file("index.html")    # the same containment rule as every other file
            except ApiError:
                log.warning("%s leads out of the dashboard folder %s (symlink?): not served", f, self.web_dir)
            else:
                return web.FileResponse(f, headers={"Cache-Control": "no-cache"})
        return web.Response(text=PLACEHOLDER, content_type="text/html")

    def _web_file(self, rel: str) -> Path:
        base = self.web_dir.resolve()
        try:
            p = (base / rel).resolve()
        except (OSError, RuntimeError, ValueError):
            raise ApiError(404, "not_found", f"no dashboard file {rel!r}") from None
        if base not in p.parents or not p.is_file():
            raise ApiError(404, "not_found", f"no dashboard file {rel!r}")
        return p

    async def web_file(self, request):
        return web.FileResponse(self._web_file(request.match_info["filename"]),
                                headers={"Cache-Control": "no-cache"})

    async def static(self, request):
        return web.FileResponse(self._web_file(request.match_info["path"]), headers={"Cache-Control": "no-cache"})

    # -- server ----------------------------------------------------------------------------------
    async def version(self, request):
        return web.json_response({"server": "helixhost", "api": API_VERSION, "version": __version__,
                                  "text": f"helixhost {__version__}",
                                  "upload_limit_mb": self.settings.server.upload_limit_mb})

    async def openapi(self, request):
        return web.json_response(openapi_spec())

    async def logs(self, request):
        raw = request.query.get("lines", "200")
        try:
            n = int(raw)
            if n < 1:
                raise ValueError
        except ValueError:
            raise ApiError(400, "bad_request", f"lines={raw!r}: give a whole number >= 1, e.g. /api/logs?lines=100")
        lines = self.ring.lines(min(n, 100_000)) if self.ring is not None else []
        return web.json_response({"lines": lines})

    # -- printer ---------------------------------------------------------------------------------
    def printer_status(self) -> dict:
        st: dict = {}
        try:
            s = self.engine.status()
            if s is not None:
                st = dict(s)
        except Exception as e:
            st = {"state": "error", "message": f"the print engine's status failed: {type(e).__name__}: {e}"}
        if not st:
            st = {"state": "unavailable" if self.engine.state in ("unavailable", "closed") else self.engine.state,
                  "message": self.engine.error}
        st["engine"] = self.engine.info()
        try:
            job = self.store.get_job(st["job_id"]) if st.get("job_id") is not None else self.store.active_job()
        except StoreError:
            job = None
        st["job"] = job
        if st.get("job_id") is None and job is not None:
            st["job_id"] = job["id"]
        if self.machine is not None:
            st["machine"] = self.machine.name
        else:
            st["machine"] = self.settings.machine.profile
        return _jsonable(st)

    async def printer(self, request):
        return web.json_response(self.printer_status())

    async def emergency_stop(self, request):
        ctl = await self.engine.get(timeout=1.0)
        log.warning("EMERGENCY STOP requested through the API from %s", request.remote)
        try:
            await asyncio.wait_for(ctl.emergency_stop(), self.timeout)
        except asyncio.TimeoutError:
            raise ApiError(503, "engine_timeout", f"the emergency stop was sent but not confirmed within "
                                                  f"{self.timeout:g} s; use the machine's hardware E-stop") from None
        except Exception as e:
            raise ApiError(503, "engine_error", f"emergency stop failed: {type(e).__name__}: {e}; use the "
                                                f"machine's hardware E-stop") from None
        return web.json_response({"stopped": True, "status": self.printer_status()})

    async def reset(self, request):
        ctl = await self.engine.get(timeout=1.0)
        fn = getattr(ctl, "reset", None)
        if fn is None:
            raise ApiError(503, "engine_unavailable", "this print engine has no reset")
        try:
            await asyncio.wait_for(fn(), self.timeout)
        except asyncio.TimeoutError:
            raise ApiError(503, "engine_timeout", f"the reset did not finish within {self.timeout:g} s") from None
        except Exception as e:
            raise ApiError(503, "machine_unreachable", f"reset failed: {type(e).__name__}: {e}; check the machine "
                                                       f"and the inkjet/drive settings") from None
        self.engine.error = None
        log.info("printer reset through the API")
        return web.json_response({"reset": True, "status": self.printer_status()})

    async def live_png(self, request):
        kind = request.match_info["kind"]
        if kind not in ("disk", "strip"):
            raise ApiError(404, "not_found", f"no live picture {kind!r}; use disk.png or strip.png")
        marker = request.query.get("marker", "1") not in ("0", "false", "no")
        ctl = await self.engine.get(timeout=1.0)
        try:
            # rendering a PNG is milliseconds of CPU: keep it off the loop that streams to the driver
            data = await asyncio.get_running_loop().run_in_executor(None, ctl.live_png, kind, marker)
            if inspect.isawaitable(data):
                data = await data
        except Exception as e:
            raise ApiError(503, "engine_error", f"the live picture is not available: {type(e).__name__}: {e}")
        if not data:
            raise ApiError(404, "not_found", "no live picture yet: nothing is printing")
        return web.Response(body=bytes(data), content_type="image/png", headers={"Cache-Control": "no-store"})

    # -- files -----------------------------------------------------------------------------------
    async def list_files(self, request):
        return web.json_response({"files": await self._call(self.store.list_files)})

    async def get_file(self, request):
        return web.json_response(await self._call(self.store.get_file, request.match_info["name"]))

    async def delete_file(self, request):
        name = request.match_info["name"]
        await self._call(self.store.delete_file, name)
        return web.json_response({"deleted": name})

    def _validate_model(self, path: Path, display: str, units: str = "mm") -> dict | None:
        """Run helixhost.model.prepare on a file (in a worker thread). Returns the report dict or None
        (model module unavailable). Raises ApiError 422 with the model's error text."""
        try:
            from ..geometry import model as model_mod
        except Exception as e:
            log.warning("helixhost.model unavailable (%s); %s stored without validation", e, display)
            return None
        try:
            pm = model_mod.prepare(str(path), self._machine(), units=units)
        except (model_mod.MeshError, model_mod.PlacementError, ConfigError, ValueError) as e:
            raise ApiError(422, "invalid_model", str(e).replace(str(path), display)) from None
        except Exception as e:           # malformed files can make parsers fail in odd ways
            log.warning("model check of %s failed: %s\n%s", display, e, traceback.format_exc())
            raise ApiError(422, "invalid_model", f"{display}: cannot read this model: {type(e).__name__}: "
                                                 f"{str(e).replace(str(path), display)}") from None
        rep = getattr(pm, "report", None)
        out = {}
        try:
            out = rep.to_dict() if rep is not None and hasattr(rep, "to_dict") else {}
        except Exception:
            out = {}
        parts = getattr(pm, "parts", None)
        if parts is not None:
            out["parts"] = len(parts)
        return _jsonable(out)

    async def upload(self, request):
        limit = self.settings.server.upload_limit_bytes
        limit_msg = (f"upload too large: the limit is {self.settings.server.upload_limit_mb:g} MB "
                     f"(server.upload_limit_mb in the daemon's settings)")
        if not request.content_type.startswith("multipart/"):
            raise ApiError(400, "bad_request", "upload the file as multipart/form-data with the field 'file'")
        cl = request.content_length
        if cl is not None and cl > limit + 1024 * 1024 and cl > 4 * limit + 16 * 1024 * 1024:
            raise ApiError(413, "payload_too_large", limit_msg)
        try:
            reader = await request.multipart()
        except Exception as e:
            raise ApiError(400, "bad_request", f"not a readable multipart upload: {e}") from None
        fname, data, fields, too_big = None, None, {}, False
        while True:
            part = await reader.next()
            if part is None:
                break
            if part.name == "file" and data is None and not too_big:
                fname = part.filename or ""
                buf = bytearray()
                while True:
                    chunk = await part.read_chunk(256 * 1024)
                    if not chunk:
                        break
                    if len(buf) + len(chunk) > limit:
                        too_big = True
                        buf = bytearray()
                        break
                    buf += chunk
                if not too_big:
                    data = bytes(buf)
            elif part.name in ("units", "name") and not too_big:
                fields[part.name] = (await part.read(decode=True))[:200].decode("utf-8", "replace").strip()
            if too_big:
                # drain the rest so the client reads our answer instead of a reset connection
                drained = 0
                while drained < 4 * limit + 16 * 1024 * 1024:
                    chunk = await request.content.read(256 * 1024)
                    if not chunk:
                        break
                    drained += len(chunk)
                raise ApiError(413, "payload_too_large", limit_msg)
        if data is None:
            raise ApiError(400, "bad_request", "the upload has no 'file' field; send the model as multipart "
                                               "field 'file' (curl -F file=@part.stl)")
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
        tmp = self.store.files_dir / f".upload-{secrets.token_hex(6)}-{safe}"
        try:
            await asyncio.to_thread(tmp.write_bytes, data)
            report = await asyncio.to_thread(self._validate_model, tmp, safe, units)
        finally:
            try:
                tmp.unlink()
            except FileNotFoundError:
                pass
        name = await self._call(self.store.add_file, safe, data)
        rec = self.store.get_file(name)
        log.info("file %s uploaded (%d bytes)", name, len(data))
        self.hub.publish({"type": "file", "event": "uploaded", "file": rec})
        return web.json_response({"file": rec, "validated": report is not None, "report": report,
                                  "done": True}, status=201)

    # -- jobs ------------------------------------------------------------------------------------
    async def list_jobs(self, request):
        st = request.query.get("state")
        states = [s.strip() for s in st.split(",") if s.strip()] if st else None
        return web.json_response({"jobs": await self._call(self.store.list_jobs, states)})

    async def create_job(self, request):
        body = await self._json_body(request)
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
            from .buildbox import parse_start_at
            try:
                options["start_at"] = parse_start_at(body.get("start_at", options.get("start_at")))
            except ValueError as e:
                raise ApiError(400, "bad_request", str(e)) from None
        if file.startswith("builtin:"):
            path = file
        else:
            path = await self._call(self.store.file_path, file)
        await asyncio.to_thread(self._validate_model, path, file, units)
        job = await self._call(self.store.create_job, file, name, options,
                               machine=getattr(self.machine, "name", None) or self.settings.machine.profile)
        log.info("job %s queued: %s (%s)", job["id"], job["name"], file)
        self.publish_job("created", job)
        return web.json_response({"job": job, "message": f"job {job['id']} queued"}, status=201)

    async def get_job(self, request):
        job = await self._call(self.store.get_job, self._job_id(request))
        return web.json_response({"job": job})

    async def delete_job(self, request):
        jid = self._job_id(request)
        await self._call(self.store.delete_job, jid)
        for k in [k for k in self._preview_cache if k[0] == jid]:
            self._preview_cache.pop(k, None)
        log.info("job %s deleted", jid)
        self.publish_job("deleted", None, job_id=jid)
        return web.json_response({"deleted": jid})

    async def history(self, request):
        raw = request.query.get("limit", "50")
        try:
            limit = int(raw)
            if limit < 1:
                raise ValueError
        except ValueError:
            raise ApiError(400, "bad_request", f"limit={raw!r}: give a whole number >= 1")
        return web.json_response({"jobs": await self._call(self.store.history, limit),
                                  "events": await self._call(self.store.events, None, limit)})

    # -- preview ---------------------------------------------------------------------------------
    def _render_preview(self, job: dict) -> bytes:
        try:
            from ..geometry.images import preview_image
            from ..geometry.model import prepare
            from ..geometry.slicer import HelixSlicer
        except Exception as e:
            raise ApiError(503, "preview_unavailable", f"previews are not available: {type(e).__name__}: {e}")
        machine = self._machine()
        src = job["file"] if job["file"].startswith("builtin:") else str(self.store.file_path(job["file"]))
        units = (job.get("options") or {}).get("units", "mm")
        try:
            pm = prepare(src, machine, units=units)
            img = preview_image(HelixSlicer(pm, machine))
        except ApiError:
            raise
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

    async def preview(self, request):
        jid = self._job_id(request)
        job = await self._call(self.store.get_job, jid)
        try:
            st = (self.store.get_file(job["file"])["sha256"] if not job["file"].startswith("builtin:")
                  else job["file"])
        except StoreError as e:
            raise _store_error(e) from None
        key = (jid, st, (job.get("options") or {}).get("units", "mm"))
        data = self._preview_cache.get(key)
        if data is None:
            lock = self._preview_locks.setdefault(jid, asyncio.Lock())
            async with lock:
                data = self._preview_cache.get(key)
                if data is None:
                    cache = self.settings.data_dir / "cache" / f"preview-{jid}-{str(st)[:16].replace(':', '_')}.png"
                    if cache.is_file():
                        data = await asyncio.to_thread(cache.read_bytes)
                    else:
                        data = await asyncio.to_thread(self._render_preview, job)
                        try:
                            cache.parent.mkdir(parents=True, exist_ok=True)
                            await asyncio.to_thread(cache.write_bytes, data)
                        except OSError as e:
                            log.warning("cannot cache preview %s: %s", cache, e)
                    if len(self._preview_cache) > 64:
                        self._preview_cache.clear()
                    self._preview_cache[key] = data
        return web.Response(body=data, content_type="image/png", headers={"Cache-Control": "max-age=60"})

    # -- control ---------------------------------------------------------------------------------
    def _engine_error(self, op: str, jid: int, e: BaseException) -> ApiError:
        if isinstance(e, ApiError):
            return e
        if isinstance(e, StoreError):
            return _store_error(e)
        if isinstance(e, asyncio.TimeoutError):
            return ApiError(503, "engine_timeout", f"the print engine did not confirm '{op}' of job {jid} within "
                                                   f"{self.timeout:g} s; check the machine (GET /api/printer)")
        if isinstance(e, (ConnectionError, OSError)):
            return ApiError(503, "machine_unreachable", f"cannot {op} job {jid}: the machine is not reachable: "
                                                        f"{type(e).__name__}: {e}; check inkjet.url and drive.url "
                                                        f"in the settings and that the machine is powered")
        msg = str(e) or type(e).__name__
        try:
            st = self.engine.status() or {}
        except Exception:
            st = {}
        if (st.get("link") or {}).get("connected") is False or (st.get("drive") or {}).get("connected") is False:
            return ApiError(503, "machine_unreachable", f"cannot {op} job {jid}: {msg} (inkjet.url "
                                                        f"{self.settings.inkjet.url}, drive.url "
                                                        f"{self.settings.drive.url}; POST /api/printer/reset "
                                                        f"reconnects)")
        return ApiError(409, "refused", f"the print engine refused to {op} job {jid}: {msg}")

    async def _start(self, jid: int) -> web.Response:
        owner = f"api-{secrets.token_hex(4)}"
        job = await self._call(self.store.claim, jid, owner)      # exactly one racing client gets past
        try:
            ctl = await self.engine.get(self.timeout)
        except ApiError:
            self.store.release(jid, owner)
            raise
        log.info("starting job %s (%s)", jid, job["name"])
        task = asyncio.ensure_future(ctl.start_job(jid))
        done, _ = await asyncio.wait({task}, timeout=self.timeout)
        if task in done:
            exc = task.exception()
            if exc is not None:
                self._release_if_not_started(jid, owner)
                err = self._engine_error("start", jid, exc)
                log.error("job %s did not start: %s", jid, err.message)
                try:
                    self.store.add_event(jid, "error", err.message)
                except StoreError:
                    pass
                self.publish_job("state", self._job_or_none(jid))
                raise err
            job = self.store.get_job(jid)
            self.publish_job("state", job)
            return web.json_response({"job": job, "message": f"job {jid} started"})
        self._start_tasks.add(task)

        def _done(t: asyncio.Task):
            self._start_tasks.discard(t)
            if t.cancelled():
                self._release_if_not_started(jid, owner)
                return
            if t.exception() is not None:
                self._release_if_not_started(jid, owner)
                log.error("job %s did not start: %s", jid, self._engine_error("start", jid, t.exception()).message)
            self.publish_job("state", self._job_or_none(jid))
        task.add_done_callback(_done)
        return web.json_response({"job": self.store.get_job(jid),
                                  "message": f"job {jid} is starting; follow GET /api/jobs/{jid} or the WebSocket"},
                                 status=202)

    def _job_or_none(self, jid):
        try:
            return self.store.get_job(jid)
        except StoreError:
            return None

    def _release_if_not_started(self, jid, owner):
        try:
            job = self.store.get_job(jid)
            if job["state"] not in ACTIVE_STATES:
                self.store.release(jid, owner)
        except StoreError:
            pass

    async def job_start(self, request):
        return await self._start(self._job_id(request))

    async def _pause_resume(self, request, op: str, need: str) -> web.Response:
        jid = self._job_id(request)
        async with self._lock:
            job = await self._call(self.store.get_job, jid)
            if op == "resume" and job["state"] == "interrupted":
                pass
            elif job["state"] != need:
                verb = {"pause": "pause", "resume": "resume"}[op]
                hint = ("it is already paused" if job["state"] == "paused" and op == "pause" else
                        "it is printing, not paused" if job["state"] == "printing" and op == "resume" else
                        f"it is {job['state']}; only a {need} job can be {'paused' if op == 'pause' else 'resumed'}")
                raise ApiError(409, "illegal_transition", f"cannot {verb} job {jid}: {hint}")
            if op == "resume" and job["state"] == "interrupted":
                pass
            else:
                ctl = await self.engine.get(self.timeout)
                try:
                    await asyncio.wait_for(getattr(ctl, op)(), self.timeout)
                except Exception as e:
                    t = getattr(ctl, "_task", None)
                    if isinstance(e, asyncio.TimeoutError) and t is not None and not t.done():
                        where, c = [], t.get_coro()   # where the print task waits: the diagnosis (chaos finding 7)
                        while c is not None and len(where) < 30:
                            f = getattr(c, "cr_frame", None) or getattr(c, "gi_frame", None)
                            if f is not None:
                                where.append(f"  {f.f_code.co_filename}:{f.f_lineno} in {f.f_code.co_name}")
                            c = getattr(c, "cr_await", None) or getattr(c, "gi_yieldfrom", None)
                        log.error("%s of job %s timed out after %g s; the print task waits at:\n%s", op, jid,
                                  self.timeout, "\n".join(where))
                    raise self._engine_error(op, jid, e) from None
                job = self.store.get_job(jid)
                self.publish_job("state", job)
                return web.json_response({"job": job, "message": f"job {jid} {op}d"})
        return await self._start(jid)                  # resume an interrupted print = start it from its journal

    async def job_pause(self, request):
        return await self._pause_resume(request, "pause", "printing")

    async def job_resume(self, request):
        return await self._pause_resume(request, "resume", "paused")

    async def job_abort(self, request):
        jid = self._job_id(request)
        job = await self._call(self.store.get_job, jid)
        engine_job = None
        try:
            s = self.engine.status()
            engine_job = s.get("job_id") if s else None
        except Exception:
            engine_job = None
        engine_has_it = engine_job is not None and str(engine_job) == str(jid)
        if job["state"] in ACTIVE_STATES or (engine_has_it and job["state"] == "interrupted"):
            if jid in self._aborting:
                raise ApiError(409, "conflict", f"job {jid} is already being aborted by another request")
            self._aborting.add(jid)
            try:
                try:
                    ctl = await self.engine.get(self.timeout)
                except EngineUnavailable as e:
                    job = await self._call(self.store.set_state, jid, "aborted",
                                           f"aborted while the print engine was unavailable ({e.message})")
                    self.publish_job("state", job)
                    return web.json_response({"job": job, "message": f"job {jid} aborted (no engine was driving it)"})
                try:
                    await asyncio.wait_for(ctl.abort(), self.timeout)
                except Exception as e:
                    raise self._engine_error("abort", jid, e) from None
            finally:
                self._aborting.discard(jid)
            job = self.store.get_job(jid)
            if job["state"] not in ("aborted", "failed", "completed"):
                try:                                        # the engine stopped; make the record say so
                    job = self.store.set_state(jid, "aborted", "aborted by the operator")
                except StoreError:
                    job = self.store.get_job(jid)
        else:
            if job.get("owner"):
                raise ApiError(409, "conflict", f"job {jid} is being started right now; abort it again once it "
                                                f"is printing (or wait for the start to fail)")
            job = await self._call(self.store.set_state, jid, "aborted", "cancelled by the operator")
        log.info("job %s aborted", jid)
        self.publish_job("state", job)
        return web.json_response({"job": job, "message": f"job {jid} aborted"})

    # -- websocket -------------------------------------------------------------------------------
    async def websocket(self, request):
        ws = web.WebSocketResponse(heartbeat=20.0, max_msg_size=64 * 1024)
        await ws.prepare(request)
        q = self.hub.add()
        self._sockets.add(ws)
        self.access.watch(request, ws)              # closed at once if its key is revoked
        sender = None
        try:
            await ws.send_json({"type": "hello", "server": "helixhost", "version": __version__,
                                "api": API_VERSION, "status_hz": self.settings.server.status_hz,
                                "upload_limit_mb": self.settings.server.upload_limit_mb})
            await ws.send_json({"type": "status", **self.printer_status()})

            async def pump():
                while True:
                    msg = await q.get()
                    await ws.send_json(msg, dumps=_dumps)
            sender = asyncio.ensure_future(pump())
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    try:
                        data = json.loads(msg.data)
                    except ValueError:
                        await ws.send_json({"type": "error", "error": {"code": "bad_request",
                                                                       "message": "send JSON, e.g. {\"op\": \"ping\"}"}})
                        continue
                    if isinstance(data, dict) and data.get("op") == "ping":
                        await ws.send_json({"type": "pong", "time": time.time()})
                    elif isinstance(data, dict) and data.get("op") == "status":
                        await ws.send_json({"type": "status", **self.printer_status()})
                elif msg.type in (WSMsgType.ERROR, WSMsgType.CLOSE):
                    break
        except (ConnectionResetError, asyncio.CancelledError):
            pass
        finally:
            if sender is not None:
                sender.cancel()
            self.hub.remove(q)
            self._sockets.discard(ws)
        return ws

    async def _status_loop(self):
        period = 1.0 / self.settings.server.status_hz
        while True:
            await asyncio.sleep(period)
            if self.hub.clients:
                try:
                    self.hub.publish({"type": "status", **self.printer_status()})
                except Exception:
                    log.exception("status broadcast failed")

    async def _log_loop(self):
        if self.ring is None:
            return
        q = self.ring.subscribe()
        try:
            while True:
                e = await q.get()
                if self.hub.clients:
                    self.hub.publish({"type": "log", **e})
        finally:
            self.ring.unsubscribe(q)

    async def _engine_events_loop(self):
        try:
            ctl = await self.engine.get(timeout=3600)
        except ApiError:
            return
        sub = getattr(ctl, "subscribe", None)
        if sub is None:
            return
        q = sub()
        try:
            while True:
                ev = await q.get()
                if isinstance(ev, dict):
                    self.hub.publish(_jsonable(ev if "type" in ev else {"type": "event", **ev}))
        finally:
            try:
                ctl.unsubscribe(q)
            except Exception:
                pass

    async def on_startup(self, app):
        for coro in (self._status_loop(), self._log_loop(), self._engine_events_loop()):
            self._tasks.append(asyncio.ensure_future(coro))

    async def on_shutdown(self, app):
        for ws in list(self._sockets):
            try:
                await ws.close(code=1001, message=b"server shutdown")
            except Exception:
                pass

    async def on_cleanup(self, app):
        for t in self._tasks + list(self._start_tasks):
            t.cancel()
        for t in self._tasks:
            try:
                await t
            except (asyncio.CancelledError, Exception):
                pass
        self._tasks.clear()

    # -- build planning (helixhost.host.planning_api) -------------------------------------------------
    async def jobs_pack(self, request):
        from .planning_api import pack_job
        return await pack_job(self, request)

    async def job_estimate(self, request):
        from .planning_api import estimate_job
        return await estimate_job(self, request)

    async def job_exclude(self, request):
        from .exclusion_api import exclude_part          # issue 13: exclude a part mid-print
        return await exclude_part(self, request)

    # -- routes ----------------------------------------------------------------------------------
    def build(self) -> web.Application:
        # the body limit is enforced by upload() itself (413 with the limit); this only bounds JSON bodies
        app = web.Application(middlewares=[self.access.mw_audit, self.mw_errors, self.mw_cors, self.mw_auth],
                              client_max_size=max(self.settings.server.upload_limit_bytes, 1024 * 1024) + 1024 * 1024)
        r = app.router
        r.add_get("/", self.index)
        r.add_get("/api/version", self.version)
        r.add_get("/api/openapi.json", self.openapi)
        r.add_get("/api/logs", self.logs)
        r.add_get("/api/printer", self.printer)
        r.add_post("/api/printer/emergency_stop", self.emergency_stop)
        r.add_post("/api/printer/reset", self.reset)
        r.add_get("/api/printer/live/{kind}.png", self.live_png)
        r.add_get("/api/files", self.list_files)
        r.add_post("/api/files", self.upload)
        r.add_get("/api/files/{name}", self.get_file)
        r.add_delete("/api/files/{name}", self.delete_file)
        r.add_get("/api/jobs", self.list_jobs)
        r.add_post("/api/jobs", self.create_job)
        r.add_post("/api/jobs/pack", self.jobs_pack)              # helixhost.host.planning_api
        r.add_get("/api/jobs/{id}/estimate", self.job_estimate)
        r.add_get("/api/jobs/{id}", self.get_job)
        r.add_delete("/api/jobs/{id}", self.delete_job)
        r.add_get("/api/jobs/{id}/preview.png", self.preview)
        r.add_post("/api/jobs/{id}/start", self.job_start)
        r.add_post("/api/jobs/{id}/pause", self.job_pause)
        r.add_post("/api/jobs/{id}/resume", self.job_resume)
        r.add_post("/api/jobs/{id}/abort", self.job_abort)
        r.add_post("/api/jobs/{id}/exclude", self.job_exclude)
        r.add_get("/api/history", self.history)
        from .calibration_api import add_routes as _calibration_routes       # issue 14
        _calibration_routes(r, self)
        from .partmap_api import add_routes as _partmap_routes               # issue 13: click a part on the disk
        _partmap_routes(r, self)
        from .pack_tasks import add_routes as _pack_task_routes              # issue 13: packing progress, cancel
        _pack_task_routes(r, self)
        from .notify.routes import add_routes as _notify_routes              # issue 24: delivery targets, OPC UA
        _notify_routes(r, self)
        from .buildbox_api import add_routes as _buildbox_routes             # issue 24: the build box interlock
        _buildbox_routes(r, self)
        r.add_get("/websocket", self.websocket)
        self.access.add_routes(app)
        from .metrics import add_routes as add_metrics_routes
        add_metrics_routes(app, self)
        r.add_get("/static/{path:.+}", self.static)
        r.add_get("/{filename:" + STATIC_RE + "}", self.web_file)
        app.on_startup.append(self.on_startup)
        app.on_shutdown.append(self.on_shutdown)
        app.on_cleanup.append(self.on_cleanup)
        app[API_KEY_APP] = self
        return app


API_KEY_APP = web.AppKey("api", Api)


def _dumps(obj) -> str:
    return json.dumps(obj, default=str)


def make_app(settings, store: JobStore, api_key: str, machine=None, engine=None,
             ring=None, web_dir=None) -> web.Application:
    """The aiohttp application; ``app[API_KEY_APP]`` is the :class:`Api` (``.engine``, ``.hub``)."""
    return Api(settings, store, api_key, machine=machine, engine=engine, ring=ring, web_dir=web_dir).build()


def route_table(app: web.Application) -> set[tuple[str, str]]:
    """``{(openapi_path, METHOD)}`` of the app's routes (HEAD/OPTIONS left out; ``{path:.+}`` -> ``{path}``)."""
    out = set()
    for route in app.router.routes():
        if route.method in ("HEAD", "OPTIONS", "*"):
            continue
        info = route.resource.get_info() if route.resource is not None else {}
        path = info.get("formatter") or info.get("path") or ""
        out.add((path, route.method))
    return out
