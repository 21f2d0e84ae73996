"""``helixhost serve``: the asyncio daemon that wires settings, logging, store, engine and API.

This is the composition root: :class:`Engine` (the print engine, which owns the ``PrintController``)
is built here and handed to the API, which serves it and builds nothing itself.

``run(settings, verbose=0) -> int`` (async) runs until SIGTERM/SIGINT; ``serve(settings) -> int``
is the blocking entry point.  Order: logging (stdout + rotating file + ring), API key (generated
into ``data_dir/api_key``, mode 0600, on first start), machine profile, job store
(``data_dir/helixhost.db``), HTTP server on ``server.host:server.port`` (one line
``helixhost: listening on http://HOST:PORT`` on stdout when ready, and ``READY=1`` to systemd),
then the print engine starts in the background (it recovers an interrupted print).  On a signal:
the engine closes first (it stops the machine safely), then the server, then the store.
"""
from __future__ import annotations

import asyncio
import logging
import os
import signal
import socket
import sys

from aiohttp import web

from .. import __version__
from .access import plaintext_warning, server_ssl_context
from .api import EngineUnavailable, make_app
from ..config import ConfigError
from .logs import setup_logging
from .scheduling import describe as describe_scheduling, elevate, worker_executor
from .settings import API_KEY_FILE, Settings
from .store import JobStore, StoreError

log = logging.getLogger("helixhost.daemon")


# ------------------------------------------------------------------------------------------------
# the print engine, created lazily (the composition root: the API gets it, built)
# ------------------------------------------------------------------------------------------------
class Engine:
    """Owns the ``PrintController``: ``await start()`` imports, builds and starts it (never raises);
    ``await get(timeout)`` returns it or raises EngineUnavailable with the reason."""

    def __init__(self, settings, store: JobStore, machine=None, factory=None):
        self.settings, self.store, self.machine = settings, store, machine
        self._factory = factory
        self.state = "idle"             # idle, starting, ready, unavailable, closed
        self.error: str | None = None   # why unavailable (or why connecting failed)
        self.controller = None
        self._ready: asyncio.Event | None = None

    def _event(self) -> asyncio.Event:
        if self._ready is None:
            self._ready = asyncio.Event()
        return self._ready

    @property
    def available(self) -> bool:
        return self.controller is not None and self.state == "ready"

    def info(self) -> dict:
        err, ctl = self.error, self.controller
        if err is None and ctl is not None and getattr(ctl, "state", None) == "disconnected":
            err = getattr(ctl, "message", "") or "not connected to the machine yet; retrying"   # the keeper's word
        return {"available": self.available, "state": self.state, "error": err}

    async def start(self) -> None:
        ev = self._event()
        if self.state != "idle":
            return
        self.state = "starting"
        try:
            factory = self._factory
            if factory is None:
                try:                         # imported on a thread where preload() did not (run in a test)
                    factory = await asyncio.to_thread(_print_controller)
                except Exception as e:       # ImportError, or a bug in the module
                    self.error = (f"the print engine (helixhost.printer) cannot be loaded: {type(e).__name__}: {e}; "
                                  f"files, jobs and history still work, printing does not")
                    self.state = "unavailable"
                    log.error("%s", self.error)
                    return
            if self.machine is None:         # a profile file read and checked: off the loop
                from ..geometry.machine import Machine
                self.machine = await asyncio.to_thread(Machine.load, self.settings.machine.profile)
            try:
                ctl = factory(self.settings, self.store, self.machine)
            except Exception as e:
                self.error = f"the print engine could not be created: {type(e).__name__}: {e}"
                self.state = "unavailable"
                log.exception("%s", self.error)
                return
            self.controller = ctl
            try:
                await ctl.start()
                self.error = None
            except Exception as e:
                self.error = (f"the print engine could not connect to the machine: {type(e).__name__}: {e}; "
                              f"check inkjet.url ({self.settings.inkjet.url}) and drive.url "
                              f"({self.settings.drive.url}) and that the machine is powered")
                log.error("%s", self.error)
            self.state = "ready"
        except asyncio.CancelledError:
            self.state = "unavailable"
            self.error = "the daemon is shutting down"
            raise
        except Exception as e:               # never let engine start kill the daemon
            self.state = "unavailable"
            self.error = f"the print engine failed to start: {type(e).__name__}: {e}"
            log.exception("%s", self.error)
        finally:
            ev.set()

    async def get(self, timeout: float = 30.0):
        ev = self._event()
        if not ev.is_set():
            try:
                await asyncio.wait_for(ev.wait(), timeout)
            except asyncio.TimeoutError:
                raise EngineUnavailable(f"the print engine is still starting after {timeout:g} s; try again "
                                        f"shortly (GET /api/printer shows its state)") from None
        if self.controller is None or self.state != "ready":
            raise EngineUnavailable(self.error or f"the print engine is {self.state}")
        return self.controller

    def status(self) -> dict | None:
        if self.controller is None:
            return None
        return self.controller.status()

    async def close(self, timeout: float = 60.0) -> None:
        ctl, self.controller = self.controller, None
        self.state = "closed"
        if ctl is not None:
            try:
                await asyncio.wait_for(ctl.close(), timeout)
            except asyncio.TimeoutError:
                log.error("the print engine did not close within %g s", timeout)
            except Exception:
                log.exception("closing the print engine failed")



def _print_controller():
    from .printing import PrintController
    return PrintController


def sd_notify(state: str) -> bool:
    """Tell systemd (Type=notify) our state; a no-op without $NOTIFY_SOCKET."""
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return False
    if addr.startswith("@"):
        addr = "\0" + addr[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.connect(addr)
            s.sendall(state.encode())
        return True
    except OSError as e:
        log.warning("cannot notify systemd (%s): %s", addr, e)
        return False


def preload() -> None:
    """The daemon's heavy imports (issue 20: nothing heavy on the loop): the machine profiles (numpy, trimesh),
    the print engine (wire, motion, pipeline), the plant's network and every route component of the API.
    :func:`serve` runs it before the loop starts; :func:`run` again on a thread (a no-op then). An import that
    fails is left to the part that needs it: it says what failed there (the engine, for one, is then
    unavailable and the API still serves)."""
    import importlib
    from .api import COMPONENTS
    for name in ("..geometry.machine", ".printing", ".printing.controller", ".printing.idleguard", "..wire.link",
                 "..motion", "..geometry.builtin", ".buildbox", ".notify", *COMPONENTS):
        try:
            importlib.import_module(name, __package__)
        except Exception:
            log.debug("preloading %s failed (it fails again where it is used)", name, exc_info=True)


async def run(settings: Settings, verbose: int = 0, engine_factory=None) -> int:
    """Run the daemon until SIGTERM/SIGINT. Returns the exit code (0 clean, 1 cannot serve, 2 config)."""
    ring = setup_logging(settings, verbose)
    log.info("helixhost %s starting; settings %s; data in %s", __version__, settings.source, settings.data_dir)
    before = describe_scheduling()
    try:
        return await _run(settings, ring, engine_factory)
    finally:
        _restore_scheduling(before)      # run() inside another program (tests): leave its thread as it was


def _restore_scheduling(before: dict) -> None:
    import os
    try:
        if before.get("policy") == "SCHED_OTHER" and os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        if before.get("nice") is not None and os.getpriority(os.PRIO_PROCESS, 0) != before["nice"]:
            os.setpriority(os.PRIO_PROCESS, 0, before["nice"])
    except (AttributeError, OSError):
        pass


def _start_scheduling(settings) -> dict:
    """The loop thread's elevated scheduling (helixhost.host.scheduling), its workers at normal priority;
    logged once: what the daemon asked for and what it got."""
    asyncio.get_running_loop().set_default_executor(worker_executor())
    srv = settings.server
    got = elevate(getattr(srv, "scheduling", "auto"), getattr(srv, "rt_priority", 10), getattr(srv, "nice", -5))
    prio = f" priority {got['priority']}" if got.get("policy") in ("SCHED_RR", "SCHED_FIFO") else ""
    log.info("scheduling of the event loop thread: %s%s, nice %s (asked: %s)%s", got.get("policy"), prio,
             got.get("nice"), got.get("asked"), f"; {got['note']}" if got.get("note") else "")
    return got


async def _run(settings: Settings, ring, engine_factory) -> int:
    sched = _start_scheduling(settings)              # first: the loop's executor runs the start-up's threads
    try:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        key, generated = settings.ensure_api_key()
    except ConfigError as e:
        print(f"helixhost: configuration error: {e}", file=sys.stderr, flush=True)
        return 2
    except OSError as e:
        print(f"helixhost: cannot use data_dir {settings.data_dir}: {e.strerror or e}; set server.data_dir "
              f"or --data-dir to a writable folder", file=sys.stderr, flush=True)
        return 2
    if generated:
        log.warning("generated a new API key: %s  (stored in %s, mode 0600; clients send it as X-Api-Key)",
                    key, settings.data_dir / API_KEY_FILE)
    await asyncio.to_thread(preload)                 # done before the loop by serve(): then a no-op
    try:
        from ..geometry.machine import Machine
        machine = await asyncio.to_thread(Machine.load, settings.machine.profile)
    except ConfigError as e:
        print(f"helixhost: configuration error: machine.profile: {e}", file=sys.stderr, flush=True)
        return 2
    log.info("machine %s", machine.summary())
    try:                                             # open and migrate: SQLite, on a thread
        store = await asyncio.to_thread(JobStore, settings.data_dir / "helixhost.db")
    except StoreError as e:
        print(f"helixhost: {e}", file=sys.stderr, flush=True)
        return 2
    n = await asyncio.to_thread(store.release_stale_claims)
    if n:
        log.info("released %d stale start claim(s) of a previous run", n)
    engine = Engine(settings, store, machine, factory=engine_factory)
    app = make_app(settings, store, key, machine=machine, engine=engine, ring=ring, scheduling=sched)
    from .notify import PlantServices                 # issue 24: events outbox (webhooks, MQTT), OPC UA, build box
    plant = app["plant"] = PlantServices(settings, store, engine, machine)
    runner = web.AppRunner(app, access_log=logging.getLogger("aiohttp.access"), handle_signals=False,
                           shutdown_timeout=5.0)
    await runner.setup()
    try:
        ssl_ctx = server_ssl_context(settings)          # server.tls_cert/tls_key: HTTPS and WSS
    except ConfigError as e:
        print(f"helixhost: configuration error: {e}", file=sys.stderr, flush=True)
        await runner.cleanup()
        store.close()
        return 2
    scheme = "https" if ssl_ctx is not None else "http"
    site = web.TCPSite(runner, settings.server.host, settings.server.port, reuse_address=True, ssl_context=ssl_ctx)
    try:
        await site.start()
    except OSError as e:
        print(f"helixhost: cannot listen on {settings.server.host}:{settings.server.port}: {e.strerror or e}; "
              f"is another helixhost running? change server.port or use --port", file=sys.stderr, flush=True)
        await runner.cleanup()
        store.close()
        return 1
    port = settings.server.port
    try:
        port = site._server.sockets[0].getsockname()[1]      # the real port when port 0 was asked for
    except (AttributeError, IndexError, TypeError):
        pass
    host = settings.server.host
    shown = f"[{host}]" if ":" in host else host
    print(f"helixhost: listening on {scheme}://{shown}:{port}", flush=True)
    log.info("listening on %s://%s:%d (dashboard at /, API at /api, WebSocket at /websocket)", scheme, shown, port)
    if host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("listening on %s: other computers can reach the API (the API key is still required)", host)
        if plaintext_warning(host, ssl_ctx is not None):
            log.warning("%s", plaintext_warning(host, ssl_ctx is not None))

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):
            pass
    engine_task = asyncio.ensure_future(engine.start())
    await plant.start()
    sd_notify("READY=1\nSTATUS=listening on port %d" % port)
    try:
        await stop.wait()
    finally:
        log.info("shutting down: stopping the print engine first")
        sd_notify("STOPPING=1")
        if not engine_task.done():
            engine_task.cancel()
            try:
                await engine_task
            except (asyncio.CancelledError, Exception):
                pass
        await engine.close(timeout=max(60.0, settings.server.control_timeout_s))
        await plant.close()
        await runner.cleanup()
        await asyncio.to_thread(store.close)        # the last connection's close checkpoints the WAL
        log.info("stopped")
    return 0


def serve(settings: Settings, verbose: int = 0) -> int:
    """Blocking entry point of ``helixhost serve``."""
    preload()                        # imports before the loop runs: none of them holds it (issue 20)
    try:
        return asyncio.run(run(settings, verbose))
    except KeyboardInterrupt:
        return 0
