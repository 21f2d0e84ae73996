"""HTTP + WebSocket API of the daemon (aiohttp), OctoPrint/Moonraker conventions.

``make_app(settings, store, api_key, machine=None, engine=..., ring=None) -> aiohttp.web.Application``

* JSON everywhere; errors ``{"error": {"code", "message"}}`` (401 missing, wrong or revoked key, with
  ``WWW-Authenticate``; 403 a role too low, naming the role; 404, 409 conflict, 413 too large, 422
  unprintable model, 503 print engine unavailable).
* ``X-Api-Key`` required for ``/api/*`` except ``GET /api/version``; ``/websocket`` also takes
  ``?token=`` (one-shot, ``POST /api/access/oneshot``); the dashboard (``/``, ``/{file}``, ``/static/...``
  from ``helixhost/web/``) is open.  Roles, tokens, backoff and the audit trail: :mod:`helixhost.host.access`.
* Routes: see :mod:`helixhost.host.openapi` (kept in step by a test).

The API is composed of route components (:data:`COMPONENTS`, one module per feature, each with
``add_routes(router, ctx)``) over the HTTP core (:mod:`helixhost.host.http`: the app factory, errors, auth
middleware, JSON helpers, the event hub). :class:`Api` is the ``ctx`` they get: what they share (the
settings, the store, the print engine, the hub, access) and nothing of any one feature. A new feature adds
its module's name to :data:`COMPONENTS`; it never imports this module.

The API serves what it is given: the settings, the store and the print engine (``engine``, built by the
composition root, :class:`helixhost.host.daemon.Engine`, which wraps the ``PrintController``, created
lazily): if the engine cannot be imported or started, the API still serves files, jobs, history and logs,
and ``/api/printer`` says why the engine is unavailable.
"""
from __future__ import annotations

import asyncio
import json
import logging
from pathlib import Path

from aiohttp import web

from .access import Access
from .http.app import API_VERSION, build_app, load_components
from .http.errors import HTTP_CODES as _HTTP_CODES, ApiError, EngineUnavailable, error_response  # noqa: F401
from .http.hub import Hub
from .http.jsonutil import jsonable as _jsonable
from .http.looplag import LoopMonitor
from .routes.common import engine_error
from .routes.dashboard import PLACEHOLDER, STATIC_RE  # noqa: F401  (names this module exported)
from .store import ACTIVE_STATES, JobStore, StoreError  # noqa: F401  (ACTIVE_STATES: exported before)
from .store_calls import api_call, api_error as _store_error  # noqa: F401

log = logging.getLogger("helixhost.api")

WEB_DIR = Path(__file__).resolve().parent.parent / "web"

#: The route components, in the order their routes are registered (names relative to helixhost.host).
#: A feature adds one line here. The dashboard comes last: its ``/{filename}`` would catch other routes.
COMPONENTS = [
    ".routes.server",             # /api/version, /api/openapi.json, /api/logs
    ".routes.printer",            # /api/printer, emergency stop, reset, live pictures
    ".routes.files",              # /api/files
    ".routes.jobs",               # /api/jobs, /api/jobs/{id}, preview, /api/history
    ".pack_tasks",                # POST /api/jobs/pack and its background tasks (issue 13)
    ".planning_api",              # /api/jobs/{id}/estimate
    ".routes.control",            # start, pause, resume, abort
    ".routes.consumables",        # materials, counters, head health, maintenance; a start check (issue 23)
    ".routes.record",             # the build record, serials, marks (issue 22)
    ".buildbox_api",              # /api/printer/build_box: the interlock between jobs (issue 24)
    ".notify.routes",             # /api/notify: event delivery targets, the OPC UA server (issue 24)
    ".exclusion_api",             # exclude a part mid-print (issue 13)
    ".calibration_api",           # /api/calibration (issue 14)
    ".partmap_api",               # /api/jobs/{id}/partmap.png: click a part on the disk (issue 13)
    ".routes.websocket",          # /websocket
    ".access",                    # /api/access/*, /api/audit (issue 15)
    ".metrics",                   # /metrics
    ".routes.dashboard",          # /, /static/..., /{filename}
]


class Api:
    """The context every route component gets: ``ctx.store``, ``ctx.settings``, ``ctx.engine``, ``ctx.hub``,
    ``ctx.access``, ``ctx.machine_profile()``, ``await ctx.call(fn, *a)``, ``await ctx.json_body(request)``,
    ``ctx.job_id(request)``, ``ctx.publish_job(event, job, **extra)``, ``await ctx.status()``,
    ``ctx.engine_error(op, jid, e)``, ``ctx.spawn(coro)`` (a task cancelled when the app stops), ``ctx.app``,
    ``ctx.timeout``, ``ctx.ring``, ``ctx.web_dir``, ``ctx.loop_monitor``, ``ctx.scheduling``,
    ``ctx.start_checks`` (``async check(ctx, request, job_id)`` run before a start; raise ApiError to refuse)."""

    def __init__(self, settings, store: JobStore, api_key: str, machine=None, engine=None,
                 ring=None, web_dir: Path | None = None, scheduling: dict | None = None):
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
        self.scheduling = dict(scheduling or {"policy": "not set by the daemon (an embedded API)"})
        self.loop_monitor = LoopMonitor(warn_ms=getattr(settings.server, "loop_warn_ms", 100.0))
        self.app: web.Application | None = None
        self._tasks: list[asyncio.Task] = []
        # checks a component registers, run before a job starts: ``async check(ctx, request, job_id)``, raising
        # ApiError to refuse it (the materials and maintenance of issue 23); in registration order
        self.start_checks: list = []
        self.metrics_sources: list = []     # ``async source(ctx, exposition)``: more /metrics families (issue 23)
        self.access = Access(self, api_key)         # roles, one-shot tokens, backoff, audit (issue 15)

    # -- the surface of route components ---------------------------------------------------------
    def machine_profile(self):
        """The daemon's machine profile (loaded on first use)."""
        if self.machine is None:
            from ..geometry.machine import Machine
            self.machine = Machine.load(self.settings.machine.profile)
        return self.machine

    async def call(self, fn, *a, **kw):
        """Run a store call on a worker thread, a lock waited for at most store_calls.API_BUSY_MS (then 503
        naming the database); its errors mapped to API errors."""
        return await api_call(self.store, fn, *a, **kw)

    def job_id(self, request) -> int:
        """The ``{id}`` of the route as a job number, 404 if it is not one."""
        raw = request.match_info["id"]
        try:
            jid = int(raw)
            if jid < 1:
                raise ValueError
            return jid
        except ValueError:
            raise ApiError(404, "not_found", f"{raw!r} is not a job number; GET /api/jobs lists the jobs") from None

    async def json_body(self, request) -> dict:
        """The request's JSON body (``{}`` if none), 400 if it is not a JSON object."""
        if not request.can_read_body:
            return {}
        try:
            body = await request.json()
        except (json.JSONDecodeError, UnicodeDecodeError, ValueError) as e:
            raise ApiError(400, "bad_request", f"the request body is not valid JSON: {e}") from None
        if not isinstance(body, dict):
            raise ApiError(400, "bad_request", "the request body must be a JSON object")
        return body

    def publish_job(self, event: str, job: dict | None, **extra) -> None:
        msg = {"type": "job", "event": event, "job": job}
        msg.update(extra)
        self.hub.publish(_jsonable(msg))

    def engine_error(self, op: str, jid: int, e: BaseException) -> ApiError:
        """The API's answer when the print engine failed to ``op`` job ``jid`` (503 / 409, store errors)."""
        return engine_error(self, op, jid, e)

    def spawn(self, coro, name: str | None = None) -> asyncio.Task:
        """A background task of the API, cancelled (and awaited) when the app stops."""
        t = asyncio.get_running_loop().create_task(coro, name=name)
        self._tasks.append(t)
        t.add_done_callback(lambda t: self._tasks.remove(t) if t in self._tasks else None)
        return t

    def _status(self, job: dict | None, looked_up: bool) -> dict:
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
        if not looked_up:
            try:
                job = self._status_job(st.get("job_id"))
            except StoreError:
                job = None
        st["job"] = job
        if st.get("job_id") is None and job is not None:
            st["job_id"] = job["id"]
        st["machine"] = self.machine.name if self.machine is not None else self.settings.machine.profile
        st["scheduling"] = self.scheduling
        return _jsonable(st)

    def _status_job(self, jid):
        return self.store.get_job(jid) if jid is not None else self.store.active_job()

    async def status(self) -> dict:
        """The printer's status (``GET /api/printer``): the engine's, with its job read on a worker thread."""
        try:
            s = self.engine.status()
            jid = s.get("job_id") if s else None
        except Exception:
            jid = None
        try:
            job = await api_call(self.store, self._status_job, jid)
        except ApiError:
            job = None
        return self._status(job, True)

    def printer_status(self) -> dict:
        """:meth:`status` read on the calling thread (it reads the store: never call it on the event loop)."""
        return self._status(None, False)

    # -- names of earlier versions, for route modules written against them --------------------------
    _machine = machine_profile
    _call = call
    _job_id = job_id
    _json_body = json_body
    _engine_error = engine_error

    # -- the application -----------------------------------------------------------------------------
    async def on_startup(self, app):
        self.loop_monitor.start()
        await self.access.start()            # the key of earlier versions, before the first request

    async def on_cleanup(self, app):
        await self.loop_monitor.stop()
        tasks, self._tasks = list(self._tasks), []
        for t in tasks:
            t.cancel()
        for t in tasks:
            try:
                await t
            except (asyncio.CancelledError, Exception):
                pass

    def build(self, components=None) -> web.Application:
        # the body limit is enforced by the upload itself (413 with the limit); this only bounds JSON bodies
        mods = load_components(COMPONENTS if components is None else components, __package__)
        limit = max(self.settings.server.upload_limit_bytes, 1024 * 1024) + 1024 * 1024
        app = build_app(self, mods, outer=[self.access.mw_audit], client_max_size=limit)
        app.on_startup.insert(0, self.on_startup)
        app.on_cleanup.append(self.on_cleanup)
        app[API_KEY_APP] = self
        return app


API_KEY_APP = web.AppKey("api", Api)


def make_app(settings, store: JobStore, api_key: str, machine=None, engine=None,
             ring=None, web_dir=None, scheduling=None) -> web.Application:
    """The aiohttp application; ``app[API_KEY_APP]`` is the :class:`Api` (``.engine``, ``.hub``)."""
    return Api(settings, store, api_key, machine=machine, engine=engine, ring=ring, web_dir=web_dir,
               scheduling=scheduling).build()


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
