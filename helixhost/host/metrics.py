"""``GET /metrics``: the daemon in Prometheus text exposition format (version 0.0.4).

Written by hand (a few dozen lines of text; no runtime dependency); ``tests/test_metrics_hil.py``
parses it with ``prometheus_client``'s own parser against a daemon printing on the simulator.

What it carries (all ``helixhost_*``): the printer state and job state (one series per known state,
1 for the current one), job progress and lines fired, the inkjet driver's underruns and active faults,
link retransmits / CRC errors / bytes, buffer fill, the event loop's lag, the drive's CiA 402 state,
speed, fault flag and following error (read from the drive when its map has the register), faults by
kind (counted from the print engine's events since the daemon started), and jobs per state in the store.
Access: the viewer role (X-Api-Key) or ``Authorization: Bearer <server.metrics_token>``.
"""
from __future__ import annotations

import asyncio
import logging
import math

from aiohttp import web

from .. import __version__
from .http.events import engine_events
from .store import STATES

log = logging.getLogger("helixhost.host.metrics")

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
PRINTER_STATES = ("disconnected", "idle", "starting", "printing", "pausing", "paused", "aborting", "estop",
                  "error", "unavailable")
#: link / drive event kinds that are faults (helixhost.printer's LINK_PAUSE/FAIL_EVENTS and drive trips)
LINK_FAULTS = ("underrun", "host_lost", "driver_lost", "desync", "fault", "driver_error", "port_error")
DRIVE_FAULTS = ("link_lost", "drive_fault", "quick_stop", "position_jump")


def _esc(v) -> str:
    return str(v).replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _num(v) -> str | None:
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, (int, float)) and not (isinstance(v, float) and math.isnan(v)):
        return repr(float(v)) if isinstance(v, float) else str(int(v))
    try:
        if hasattr(v, "item"):
            return _num(v.item())
    except Exception:
        pass
    return None


class Exposition:
    """Collects families; ``text()`` renders them (HELP, TYPE, samples)."""

    def __init__(self):
        self.out: list[str] = []

    def family(self, name: str, kind: str, help_: str, samples) -> None:
        lines = []
        for labels, value in samples:
            v = _num(value)
            if v is None:
                continue
            lab = ",".join(f'{k}="{_esc(x)}"' for k, x in labels.items()) if labels else ""
            lines.append(f"{name}{'{' + lab + '}' if lab else ''} {v}")
        if lines:
            self.out += [f"# HELP {name} {help_}", f"# TYPE {name} {kind}", *lines]

    def gauge(self, name, help_, value, **labels):
        self.family(name, "gauge", help_, [(labels, value)])

    def counter(self, name, help_, value, **labels):
        self.family(name, "counter", help_, [(labels, value)])

    def histogram(self, name, help_, buckets, total, count) -> None:
        """``buckets``: cumulative [(le, count)] ending with "+Inf"."""
        self.out += [f"# HELP {name} {help_}", f"# TYPE {name} histogram",
                     *(f'{name}_bucket{{le="{le}"}} {n}' for le, n in buckets),
                     f"{name}_sum {_num(float(total))}", f"{name}_count {int(count)}"]

    def text(self) -> str:
        return "\n".join(self.out) + "\n"


class FaultCounter:
    """Counts the print engine's link / drive fault events by kind (runs from app startup)."""

    def __init__(self, api):
        self.api = api
        self.counts: dict[tuple[str, str], int] = {}
        self._task: asyncio.Task | None = None

    async def start(self, app) -> None:
        self._task = asyncio.ensure_future(self._run())

    async def stop(self, app) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):
                pass

    async def _run(self) -> None:
        async for ev in engine_events(self.api.engine):
            kind = str(ev.get("event", ""))
            if ev.get("type") == "link" and kind in LINK_FAULTS:
                key = ("inkjet", kind)
            elif ev.get("type") == "drive" and kind in DRIVE_FAULTS and \
                    "commanded by the host" not in str(ev.get("message", "")):
                key = ("drive", kind)
            else:
                continue
            self.counts[key] = self.counts.get(key, 0) + 1


async def _following_error(ctl, timeout: float = 0.5) -> float | None:
    drive = getattr(ctl, "drive", None)
    regs = getattr(getattr(drive, "map", None), "registers", None) or {}
    if drive is None or "following_error" not in regs or not getattr(drive, "connected", False):
        return None
    try:
        return float(await asyncio.wait_for(drive.read("following_error"), timeout))
    except Exception as e:              # a scrape must never disturb the print: just leave it out
        log.debug("following error not read: %s", e)
        return None


async def render(api, faults: FaultCounter | None = None) -> str:
    counts = dict(faults.counts) if faults is not None else {}    # with the engine's status, in one loop step:
    st = await api.status()                                         # (a fault is counted after its state change)
    ctl = api.engine.controller if api.engine.available else None
    x = Exposition()
    x.gauge("helixhost_info", "helixhost version and machine profile", 1, version=__version__,
            machine=st.get("machine", ""))
    x.gauge("helixhost_engine_available", "1 when the print engine runs", bool((st.get("engine") or {}).get("available")))
    state = str(st.get("state") or "unavailable")
    states = PRINTER_STATES if state in PRINTER_STATES else PRINTER_STATES + (state,)
    x.family("helixhost_printer_state", "gauge", "printer state (1 for the current one)",
             [({"state": s}, s == state) for s in states])
    job = st.get("job") or {}
    jstate = job.get("state")
    x.family("helixhost_job_state", "gauge", "state of the current job (1 for its state; none without a job)",
             [({"state": s}, s == jstate) for s in STATES] if job else [])
    if job:
        x.gauge("helixhost_job_id", "number of the current job", job.get("id"))
    x.gauge("helixhost_job_progress_ratio", "progress of the current job (0..1, lines fired / lines)",
            st.get("progress") if st.get("progress") is not None else job.get("progress"))
    last = st.get("last_fired")
    info = getattr(ctl, "info", None)
    if last is not None and info is not None and st.get("job_id") is not None:
        first = getattr(info, "first_line", None)
        if isinstance(first, int):
            x.gauge("helixhost_job_lines_fired", "lines the inkjet driver confirmed fired in the current job",
                    max(0, int(last) + 1 - first))
    x.gauge("helixhost_inkjet_last_fired_line", "absolute line the driver last confirmed fired", last)
    x.gauge("helixhost_job_time_left_seconds", "estimated time left of the current job", st.get("time_left_s"))
    link = st.get("link") or {}
    x.counter("helixhost_inkjet_underruns_total", "line buffer underruns the inkjet driver reported",
              link.get("underruns"))
    x.counter("helixhost_link_retransmits_total", "frames the host retransmitted to the inkjet driver",
              link.get("retransmits"))
    x.counter("helixhost_link_crc_errors_total", "frames from the driver with a bad CRC", link.get("crc_errors"))
    x.counter("helixhost_link_sent_bytes_total", "bytes sent to the inkjet driver", link.get("bytes_tx"))
    x.counter("helixhost_link_received_bytes_total", "bytes received from the inkjet driver", link.get("bytes_rx"))
    x.gauge("helixhost_link_connected", "1 when the inkjet link is up", link.get("connected"))
    x.gauge("helixhost_buffer_fill_ratio", "inkjet driver line buffer fill (0..1)", st.get("buffer_fill"))
    x.gauge("helixhost_buffer_lines", "lines buffered in the inkjet driver", st.get("buffer_lines"))
    lag = st.get("loop_lag_ms") or {}
    if isinstance(lag, dict):
        x.family("helixhost_loop_lag_seconds", "gauge", "event loop lag over the recent window",
                 [({"stat": k}, lag[k] / 1000.0) for k in ("p50", "p99", "max")
                  if isinstance(lag.get(k), (int, float))])
    mon = getattr(api, "loop_monitor", None)
    if mon is not None:
        buckets, total, count = mon.histogram()
        x.histogram("helixhost_event_loop_lag_seconds", "how late the daemon's event loop woke up (sampled "
                    "every 50 ms, with or without a job); a late wake-up is a callback that held the loop",
                    buckets, total, count)
        x.counter("helixhost_event_loop_blocked_total", f"wake-ups at least {mon.warn_ms:g} ms late", mon.blocked)
    drive = st.get("drive") or {}
    dstate = drive.get("state")
    if dstate:
        x.gauge("helixhost_drive_state", "CiA 402 state of the drive (1 for the current one)", 1, state=dstate)
    x.gauge("helixhost_drive_fault", "1 when the drive reports a fault", drive.get("fault"))
    x.gauge("helixhost_drive_connected", "1 when the drive answers", drive.get("connected"))
    x.gauge("helixhost_drive_speed_rps", "arm speed (revolutions per second)", st.get("speed_rps"))
    if ctl is not None:
        x.gauge("helixhost_drive_following_error_turns", "the drive's following error (turns of the lead screw)",
                await _following_error(ctl))
        active = []
        try:
            ls = ctl.link.status if getattr(ctl, "link", None) is not None else None
            active = list((ls or {}).get("faults") or [])
        except Exception:
            active = []
        x.family("helixhost_inkjet_fault_active", "gauge", "faults the inkjet driver reports now",
                 [({"fault": f}, 1) for f in active])
    if faults is not None:
        kinds = [("inkjet", k) for k in LINK_FAULTS] + [("drive", k) for k in DRIVE_FAULTS]
        x.family("helixhost_faults_total", "counter", "faults by source and kind since the daemon started",
                 [({"source": s, "kind": k}, counts.get((s, k), 0)) for s, k in kinds])
    for source in getattr(api, "metrics_sources", ()):   # families other components add (issue 23: materials, ...)
        await source(api, x)
    try:
        jobs = await api.call(api.store.list_jobs)
        x.family("helixhost_jobs", "gauge", "jobs in the store by state",
                 [({"state": s}, sum(1 for j in jobs if j["state"] == s)) for s in STATES])
    except Exception:
        pass
    return x.text()


def add_routes(router, ctx) -> None:
    """The ``/metrics`` route component (``ctx``: the API context; its fault counter starts with the app)."""
    faults = FaultCounter(ctx)
    ctx.app.on_startup.append(faults.start)
    ctx.app.on_cleanup.append(faults.stop)

    async def metrics(request):
        return web.Response(text=await render(ctx, faults), headers={"Content-Type": CONTENT_TYPE})
    router.add_get("/metrics", metrics)
