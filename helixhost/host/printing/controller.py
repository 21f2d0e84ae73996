"""One print, start to finish: synchronised streaming, pause/resume/abort, journal, recovery.

:class:`PrintController` ties the inkjet driver link (:mod:`helixhost.wire.link`), the lead-screw
drive (:mod:`helixhost.motion`), the revolution pipeline (:mod:`helixhost.host.pipeline`, worker
processes that slice, fire and encode revolutions ahead) and the job store together.

A segment of printing (a new job, or a resume from the line after the last one fired):

1. the drive is fault-reset and enabled; the arm is put a ramp distance before the first line
   (backing up over lines already fired never fires them again: the driver fires a buffered
   line only when the encoder crosses it moving forward, and only lines >= the configured start);
2. codec 2 (``print.codec`` auto on a protocol 1.1 driver, or 2): the machine's drop tile is uploaded
   unless the driver reports holding it (``tile`` events with progress; counted in ``status()["tile"]``);
   the driver is configured for ``start_line .. last_line`` (this flushes its buffer; codec 2 with the
   tile id) and its buffer pre-filled with ``prefill_lines`` (codec-2 blocks carry coverage runs only);
3. the arm ramps to print speed ``line_rate / L`` turns/s times a speed factor <= 1;
4. a sender task streams encoded blocks (``send_block`` waits for credit, so the driver is never
   overrun) while a monitor task, ten times a second: checks sync (the driver's last fired line
   against ``floor(turns * L)`` of the drive, corrected for the age of both readings; beyond
   ``sync_tolerance_lines`` the print stops and says so), adapts the speed factor from the
   lookahead (buffered + encoded-and-waiting lines, in seconds of printing at the current speed:
   below the low mark the arm slows BEFORE the buffer runs dry, above the high mark it speeds up
   again), writes the journal (the driver's confirmed last fired line) and publishes progress;
5. at the last line the arm stops and the job completes with a report.

Pause: ``stop_at`` a line far enough ahead for the deceleration, decelerate, stand still, record
the last fired line.  Resume: a new segment from ``last_fired + 1``.  Abort: driver abort + quick
stop.  Emergency stop: both at once; the controller then refuses to print until :meth:`reset`.

Recovery (:meth:`start`): a job left ``printing``/``paused`` in the store (the daemon died) is
checked against the driver (job id, last fired line) and the drive (position, fault) and resumed
from the driver's last fired line + 1, or stopped with the reason in the job's state
(``interrupted``) where resuming would not be safe.
"""
from __future__ import annotations

import asyncio
import logging
import math
import os
import time

import numpy as np

from ...geometry.machine import Machine
from ..pipeline import PipelineBroken, PipelineError, RevolutionPipeline
from . import recovery
from .. import exclusion
from .keeper import ConnectionKeeper
from ...motion.errors import DriveError
from ...wire.link import DriverLostError, LinkClosedError, LinkError, LinkTimeout
from . import bounded, drivestop
from .base import (ACTIVE_JOB_STATES, LoopLag, PrintConfig, PrintError, StopPrint as _Stop, as_dict as _as_dict,
                   block_range, read_settings, wire_job_id)
from .heal import AutoResumer
from .governor import RateMeter, SpeedGovernor, production_rate
from .pictures import LivePictures
from .segment import Segment
from .sync import SyncChecker
from .storeguard import StoreGuard  # noqa: F401  (the synchronous guard; the print path uses StoreWriter)
from .storewriter import StoreWriter
from .status import report_of, status_of
from .tiles import TileManager, choose_codec

__all__ = ["PrintController", "PrintError", "PrintConfig", "read_settings", "wire_job_id", "block_range",
           "LoopLag", "ACTIVE_JOB_STATES"]

log = logging.getLogger("helixhost.printer")

# ------------------------------------------------------------------------------------------ controller
class PrintController:
    """The print engine of the daemon.  See the module docstring; API per docs/CONTRACTS.md.

    ``settings``: daemon settings (read once by :func:`read_settings`); ``store``: a
    :class:`helixhost.store.JobStore`; ``machine``: a :class:`Machine` or profile name.
    Keyword-only extras (tests, benchmarks, the demo): ``record_dir`` (overrides
    ``print.record_dir``), ``worker_delay_s`` (test-only: slow the workers), ``mp_context``.

    It keeps the sequence of a print; the parts, each in its own module and testable alone: the
    segment's state (:class:`.segment.Segment`), the speed governor (:mod:`.governor`), the sync
    checker (:mod:`.sync`), the recovery decision (:mod:`.recovery`), the drop tile (:mod:`.tiles`)
    and the live pictures (:mod:`.pictures`).
    """

    MONITOR_PERIOD_S = 0.05
    JOURNAL_PERIOD_S = 0.1
    DRIVER_QUIET_S = 0.5
    IDLE_POLL_HZ = 2.0                   # drive polls per second while no job is in hand (1 s watchdog: 2 feeds)
    IDLE_DISABLED_POLL_HZ = 1.0          # ... and while the drive is not enabled (no watchdog, cannot turn)

    def __init__(self, settings, store, machine, *, record_dir=None, worker_delay_s: float = 0.0,
                 mp_context: str = "spawn"):
        self.cfg = read_settings(settings)
        if record_dir is not None:
            self.cfg.record_dir = os.fspath(record_dir)
        self.store = store
        self.machine: Machine = machine if isinstance(machine, Machine) else Machine.load(machine)
        self.worker_delay_s = float(worker_delay_s)
        self.mp_context = mp_context
        self.link = None
        self.drive = None
        self.state = "disconnected"      # disconnected idle starting printing pausing paused aborting estop error
        self.job_id = None
        self.message = ""
        self.info = None                 # pipeline.JobInfo of the job in hand
        self._pipe: RevolutionPipeline | None = None
        self._task: asyncio.Task | None = None
        self._subs: list[asyncio.Queue] = []
        self._lag = LoopLag()
        self._lock = asyncio.Lock()
        self._seg: Segment | None = None     # the running segment
        self.pictures = LivePictures(self.machine)
        self._pause_req: asyncio.Future | None = None
        self._resume_fut: asyncio.Future | None = None
        self._start_paused = False
        self._stop_reason: _Stop | None = None
        self._wake: asyncio.Event | None = None
        self.speed_factor = 1.0
        self.last_report: dict | None = None
        self._totals = self._new_totals()
        self.rate = RateMeter(self.machine.lines_per_rev)      # observed lines per wall second
        self.governor = SpeedGovernor(self.machine.lines_per_rev, self._print_rps(), self.cfg.baudrate,
                                      self.cfg.lookahead_revs, self.cfg.speed_margin)
        self.sync = SyncChecker(self.machine.lines_per_rev, self.cfg.sync_tolerance_lines, self.cfg.poll_hz)
        self._last_journal = None
        self.storeguard = StoreWriter(store, self.machine.lines_per_rev)  # writes off the loop, kept if the store fails
        self.codec: int | None = None    # codec of the job in hand (1 drop levels, 2 coverage runs on the tile)
        self.tiles = TileManager(self.machine, self.cfg.baudrate, self._publish, self._set_state,
                                 lambda: self.state, lambda: self._stop_reason)
        self.healer = AutoResumer(self)  # a job paused by a link loss resumes by itself (.heal)
        self.stopguard = drivestop.StopGuard(self)   # a stop not delivered is sent again until confirmed

    @property
    def tile_status(self) -> dict:
        """The drop tile's state (codec 2): state, tile_id, bytes, sent_bytes, uploads, skipped, upload_s."""
        return self.tiles.status

    # ------------------------------------------------------------------ events
    def subscribe(self) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue(maxsize=1000)
        self._subs.append(q)
        return q

    def unsubscribe(self, q: asyncio.Queue) -> None:
        if q in self._subs:
            self._subs.remove(q)

    def _publish(self, type_: str, **kw) -> None:
        ev = {"type": type_, "time": time.time(), "job_id": self.job_id, **kw}
        for q in list(self._subs):
            try:
                q.put_nowait(ev)
            except asyncio.QueueFull:       # a slow subscriber loses its oldest events, never blocks us
                try:
                    q.get_nowait()
                    q.put_nowait(ev)
                except (asyncio.QueueEmpty, asyncio.QueueFull):
                    pass

    def _set_state(self, state: str, message: str = "") -> None:
        self.state = state
        self._lag.active = state not in ("disconnected", "idle", "error", "estop")    # fast probe only with a job
        if self.drive is not None:       # idle: a slow drive poll, well inside its 1 s comm watchdog
            self.drive.poll_hz = self.cfg.poll_hz if self._lag.active else min(self.cfg.poll_hz, self.IDLE_POLL_HZ)
            self.drive.disabled_poll_hz = None if self._lag.active else self.IDLE_DISABLED_POLL_HZ
            if self._lag.active and hasattr(self.drive, "wake_poll"):
                self.drive.wake_poll()
        self.message = message
        (log.warning if state in ("error", "estop") else log.info)("printer %s%s", state,
                                                                   f": {message}" if message else "")
        self._publish("state", state=state, message=message)

    def _job_state(self, state: str, message: str | None = None, report: dict | None = None, **fields) -> None:
        """Move the job to ``state`` in the store (fields: progress, last_line, ... see store.JOB_FIELDS);
        a report is kept as a ``report`` event (JSON)."""
        if self.job_id is None:
            return
        try:     # a store that cannot take it (full, locked): kept in memory, written later (.storeguard)
            if not self.storeguard.job_state(self.job_id, state, message, fields):
                log.error("job %s: cannot record state %s now (kept, written when the store works): %s",
                          self.job_id, state, self.storeguard.problem)
        except Exception as e:
            log.error("job %s: cannot record state %s: %s", self.job_id, state, e)
        if report is not None:
            try:
                import json
                self.storeguard.event(self.job_id, "report", json.dumps(report, sort_keys=True))
            except Exception:
                log.exception("store.add_event failed")
        self._publish("job", state=state, message=message or "", **({"report": report} if report else {}))

    def _fault(self, source: str, message: str) -> None:
        log.warning("fault (%s): %s", source, message)
        self._publish("fault", source=source, message=message)
        if self.job_id is not None:
            try:
                self.storeguard.event(self.job_id, "fault", f"{source}: {message}")
            except Exception:
                pass

    # ------------------------------------------------------------------ connection
    async def start(self) -> None:
        """Connect to the driver and the drive; recover a print the daemon left behind."""
        self._lag.start()
        from .idleguard import IdleGuard          # the arm must not turn while idle (slow idle poll, issue 12)
        self.idleguard = IdleGuard(self)
        self.idleguard.start()
        self._wake = asyncio.Event()
        # not there yet (the PC booted first) or lost while idle: the keeper retries with backoff by itself
        self.keeper = ConnectionKeeper(self, self._after_connect)
        if await self.keeper.connect_once():
            self.keeper.connects += 1
            self._set_state("idle")
            await self._after_connect()
        self.keeper.start()

    async def _after_connect(self) -> None:
        """Once connected: recover a print the daemon left behind."""
        active = self.store.list_jobs(states=list(ACTIVE_JOB_STATES))
        if active:
            job = active[0]
            for other in active[1:]:
                self.store.set_state(other["id"], "interrupted",
                                     "another print was active at the same time; restart it by hand")
            await self._recover(job)
        if self._task is None or self._task.done():     # idle: the drop tile now, so the first job need not wait
            self.tiles.preload(self.link, self.cfg.codec, self.cfg.inkjet_url)

    async def _connect(self) -> None:
        from ...wire.link import InkjetLink
        from ...motion import DriveClient
        if self.link is None:
            self.link = InkjetLink(self.cfg.inkjet_url, baudrate=self.cfg.baudrate)
            self.info_driver = await self.link.open()
            self.link.add_listener(self._on_link_event)
        if self.drive is None:
            self.drive = DriveClient(self.cfg.drive_url, drive_map=self.cfg.drive_map,
                                     device_id=self.cfg.device_id, poll_hz=self.cfg.poll_hz)
            await self.drive.connect()
            self.drive.add_listener(self._on_drive_event)

    async def close(self) -> None:
        """Stop what runs (a print in progress is paused where possible) and disconnect."""
        self.tiles.cancel_preload()
        if getattr(self, "idleguard", None) is not None:
            await self.idleguard.stop()
        if getattr(self, "keeper", None) is not None:
            await self.keeper.stop()
        await self.healer.stop()
        if self._task is not None and not self._task.done():
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):
                pass
        await self._close_pipe()
        for dev in (self.link, self.drive):
            if dev is not None:
                try:
                    await dev.close()
                except Exception:
                    log.exception("closing %s", dev)
        self.link = self.drive = None
        await self._lag.stop()
        await asyncio.to_thread(self.storeguard.close)      # what is pending reaches the store first
        self.state = "disconnected"

    async def _close_pipe(self) -> None:
        if self._pipe is not None:
            p, self._pipe = self._pipe, None
            try:
                await asyncio.wait_for(p.aclose(), 10)
            except Exception:
                p.close()

    #: inkjet link events that interrupt a print recoverably (the job pauses; resume() continues it)
    LINK_PAUSE_EVENTS = ("underrun", "host_lost", "driver_lost", "desync")
    #: inkjet link events that end a print
    LINK_FAIL_EVENTS = ("fault", "driver_error")

    def _on_link_event(self, ev) -> None:
        ev = ev if isinstance(ev, dict) else {"type": str(getattr(ev, "type", ev)), "message": str(ev)}
        kind = str(ev.get("type", ""))
        msg = str(ev.get("message", kind))
        self._publish("link", event=kind, message=msg)
        self.healer.on_link_event(kind)      # keeps the driver's last report of the job (a reboot loses it)
        if self.state not in ("printing", "pausing", "starting"):
            return
        if kind in self.LINK_PAUSE_EVENTS:
            self._fault("inkjet", msg)
            self._request_stop(_Stop(f"inkjet driver: {msg}", state="paused", cause=kind))
        elif kind in self.LINK_FAIL_EVENTS and kind == "driver_error" and self.healer.reboot_seen:
            self._publish("warning", source="inkjet", message=f"after the driver's reboot: {msg}")   # a consequence
        elif kind in self.LINK_FAIL_EVENTS:
            self._fault("inkjet", msg)
            self._request_stop(_Stop(f"inkjet driver: {msg}"))

    def _on_drive_event(self, ev: dict) -> None:
        kind = ev.get("type", "")
        msg = ev.get("message", kind)
        self._publish("drive", event=kind, message=msg)
        if kind == "position_jump":
            # a warning only: the sync check (driver's fired line vs drive position) decides
            self._publish("warning", source="drive", message=msg)
            return
        if kind == "quick_stop" and "commanded by the host" in str(msg):
            return                       # our own quick stop
        if kind in ("link_lost", "drive_fault", "quick_stop") and \
                self.state in ("printing", "pausing", "starting"):
            self._fault("drive", msg)
            # paused, not failed: the part survives; a resume after the fault reset checks the position
            self._request_stop(_Stop(f"drive: {msg}", state="paused", cause=drivestop.CAUSES[kind]))

    def _request_stop(self, stop: _Stop) -> None:
        if self._stop_reason is None:
            self._stop_reason = stop
        if self._wake is not None:
            self._wake.set()

    # ------------------------------------------------------------------ commands
    async def start_job(self, job_id) -> None:
        """Start printing a queued job (returns once it is streaming, or raises PrintError)."""
        async with self._lock:
            if self.state == "estop":
                raise PrintError("emergency stop is active: check the machine, then reset() it before printing")
            if self.link is None or self.drive is None:
                raise PrintError("not connected to the machine: the daemon could not reach the driver or the "
                                 "drive; check the inkjet/drive settings (it keeps retrying by itself)"
                                 + (f"; {self.message}" if self.message else ""))
            if self._task is not None and not self._task.done():
                raise PrintError(f"job {self.job_id} is {self.state}: pause or abort it first")
            job = self.store.get_job(job_id)
            if job is None:
                raise PrintError(f"no job {job_id!r}")
            if job.get("state") not in ("queued", "interrupted"):
                raise PrintError(f"job {job_id} is {job.get('state')}; only a queued or interrupted job can be "
                                 f"started (queue it again to reprint it)")
            from .. import buildbox          # issue 24: the build box interlock, a scheduled start
            why = await asyncio.to_thread(buildbox.start_refusal, self.store, job,
                                          bool(getattr(self.cfg, "build_box_interlock", True)))
            if why is not None:
                raise PrintError(f"job {job_id} not started: {why}")
            resume_from = None
            if job.get("state") == "interrupted":
                # an interrupted print continues from its journal (the operator decided it is safe)
                j = self.store.journal_read(job["id"])
                resume_from = None if j is None else j + 1
            self._resolve_codec()            # print.codec 2 on a driver without it: refused, the job stays queued
            keeper = getattr(self, "keeper", None)
            why = await keeper.drive_settled() if keeper is not None else None     # no job on a turning drive
            if why is not None:
                raise PrintError(f"job {job_id} not started: {why}")
            await self._begin(job, resume_from=resume_from)

    async def _begin(self, job: dict, resume_from: int | None, started: asyncio.Future | None = None) -> None:
        self.job_id = job["id"]
        self._stop_reason = None
        self._pause_req = None
        self._set_state("starting", f"preparing job {self.job_id}")
        ready = asyncio.get_running_loop().create_future() if started is None else started
        self._task = asyncio.get_running_loop().create_task(self._run_job(job, resume_from, ready),
                                                            name=f"print-{self.job_id}")
        await ready                      # raises what preparing raised

    async def exclude(self, job_id, part) -> dict:
        """Stop printing one part of the current job (printing or paused); the others go on.
        Returns the exclusion recorded: {"job", "part", "label", "from_line"} (helixhost.host.exclusion)."""
        if self.job_id is None or str(job_id) != str(self.job_id) or self._pipe is None or self.info is None \
                or self.state not in ("printing", "paused", "starting"):
            raise PrintError(f"job {job_id} is not the print in progress (the printer is {self.state}"
                             f"{', job ' + str(self.job_id) if self.job_id is not None else ''}): only a printing or "
                             f"paused job can exclude a part")
        try:
            idx, label = exclusion.resolve_part(self.info.parts, part)
        except exclusion.ExclusionError as e:
            raise PrintError(f"job {job_id}: {e}") from None
        done = dict(exclusion.exclusions_of(self.store.get_job(self.job_id)))
        if idx in done:
            raise PrintError(f"job {job_id}: part {idx} ({label}) is already excluded from line {done[idx]}")
        if self.state == "paused":
            last = self._read_last_fired()
            if last is None:
                last = self.store.journal_read(self.job_id)
            at = self.info.first_line if last is None else last + 1
        else:
            at = self._pipe.exclusion_line()
        at = max(self.info.first_line, min(int(at), self.info.last_line + 1))
        # recorded before it is applied (no await between): a crash after this resumes with the part out
        job = self.store.get_job(self.job_id)
        self.store.update_job(self.job_id, options=exclusion.with_exclusion(job.get("options"), idx, label, at))
        msg = f"part {idx} ({label}) excluded from line {at} (revolution {at // self.machine.lines_per_rev})"
        self.store.add_event(self.job_id, "exclude", msg)
        self._pipe.exclude(idx, at)
        self._publish("exclude", job=self.job_id, part=idx, label=label, from_line=at, message=msg)
        log.info("job %s: %s", self.job_id, msg)
        return {"job": self.job_id, "part": idx, "label": label, "from_line": at, "message": msg}

    async def pause(self) -> int:
        """Decelerate and stop at a recorded line; returns the last fired line."""
        if self.state != "printing" or self._task is None:
            raise PrintError(f"nothing to pause: the printer is {self.state}")
        fut = asyncio.get_running_loop().create_future()
        self._pause_req = fut
        self._wake.set()
        return await fut

    async def resume(self) -> None:
        """Resume a paused job from the line after the last one fired (returns once streaming)."""
        await self.healer.resume_gate()      # a reboot heal under way: wait for it (bounded) or "retry in a moment"
        async with self._lock:
            if self.state == "paused" and self._resume_fut is not None and self._resume_fut.done():
                raise PrintError(f"a resume of job {self.job_id} is already under way (the print task is starting "
                                 f"the segment); wait for it, or abort the job")
            if self.state != "paused" or self._resume_fut is None or self._resume_fut.done():
                raise PrintError(f"nothing to resume: the printer is {self.state}")
            if self.storeguard.pending and not await self.storeguard.settle(self.storeguard.REPORT_WAIT_S):
                raise PrintError(f"cannot resume yet: {self.storeguard.problem}")
            why = drivestop.resume_refusal(self)
            if why is not None:
                raise PrintError(f"not resuming yet: {why}")
            started = asyncio.get_running_loop().create_future()
            self._resume_fut.set_result(started)
            await started

    async def _wait_print_task(self, timeout_s: float = 15.0) -> None:
        """Let the print task wind down after a stop (its own errors are reported by the task)."""
        if self._task is not None:
            try:
                await asyncio.wait_for(asyncio.shield(self._task), timeout_s)
            except asyncio.TimeoutError:
                log.warning("the print task did not wind down within %.0f s after the stop; the machine was "
                            "stopped, check the log above for what it was waiting on", timeout_s)
            except Exception:
                pass   # the task reports its own failure (state, event, log)

    async def abort(self) -> None:
        """Stop now: driver abort + drive quick stop; the job is aborted."""
        if self.job_id is None or self._task is None or self._task.done():
            raise PrintError(f"nothing to abort: the printer is {self.state}")
        self._request_stop(_Stop("aborted by the operator", state="aborted"))
        await self._hard_stop()
        await self._wait_print_task()

    async def emergency_stop(self) -> None:
        """Quick stop and driver abort at once; printing is refused until :meth:`reset`."""
        self._request_stop(_Stop("emergency stop", state="aborted"))
        await self._hard_stop()
        await self._wait_print_task()
        self._set_state("estop", "emergency stop: check the machine, then reset")

    async def reset(self) -> None:
        """Leave emergency stop / error: reset a drive fault; the printer becomes idle."""
        if self._task is not None and not self._task.done():
            if self.state == "paused" and self.drive is not None:   # a drive fault while paused: the job waits
                try:
                    await self.drive.fault_reset()
                except Exception as e:
                    raise PrintError(f"the drive does not leave its fault: {e}") from e
                self._publish("drive", event="fault_reset", message=f"drive fault reset; job {self.job_id} "
                                                                      f"stays paused: resume to continue")
                return
            raise PrintError(f"job {self.job_id} is still {self.state}")
        keeper = getattr(self, "keeper", None)
        if (self.link is None or self.drive is None) and keeper is not None:
            if not await keeper.connect_once():     # under the keeper's lock: never two connections at once
                raise PrintError(f"cannot connect to the machine: {keeper.last_error}; check that it is powered "
                                 f"(the daemon keeps retrying by itself)")
        elif self.link is None or self.drive is None:
            await self._connect()
        try:
            await self.drive.fault_reset()
        except Exception as e:
            raise PrintError(f"the drive does not leave its fault: {e}") from e
        self._set_state("idle")

    async def _hard_stop(self) -> None:
        async def one(coro, what):
            try:
                await asyncio.wait_for(coro, 3)
            except Exception as e:
                log.warning("%s failed: %s", what, e)
                if what == "drive quick stop":
                    self.stopguard.start(f"{what} failed: {e}")
        tasks = []
        if self.link is not None:
            tasks.append(one(self.link.abort(), "driver abort"))
        if self.drive is not None:
            tasks.append(one(self.drive.quick_stop(), "drive quick stop"))
        await asyncio.gather(*tasks)

    # ------------------------------------------------------------------ the job task
    def _model_of(self, job: dict):
        """The model of a job: a stored file's path, or a built-in model (``builtin:propeller``)."""
        f = job.get("file") or ""
        if f.startswith("builtin:"):
            from ...geometry import builtin
            fn = getattr(builtin, f.split(":", 1)[1], None)
            if fn is None or not callable(fn):
                raise PrintError(f"job {job.get('id')}: no built-in model {f!r} (there is builtin:propeller)")
            return fn(self.machine)
        try:
            return os.fspath(self.store.file_path(f))
        except Exception as e:
            raise PrintError(f"job {job.get('id')}: {e}") from e

    def _progress_of(self, last: int | None) -> float:
        info = self.info
        if info is None or last is None:
            return 0.0
        return min(1.0, max(0.0, (last + 1 - info.first_line) / max(1, info.total_lines)))

    def _resolve_codec(self) -> int:
        """The line codec for a job (:func:`.tiles.choose_codec`); PrintError saying what to do if refused."""
        return choose_codec(self.cfg.codec, self.link.info if self.link is not None else None, self.cfg.inkjet_url)

    async def _ensure_tile(self) -> int:
        """Make the driver hold this machine's drop tile (:class:`.tiles.TileManager`); returns its id."""
        if self.link is None:          # dropped while the segment started (a resume: the job waits, .drivestop)
            raise LinkClosedError(f"the inkjet driver at {self.cfg.inkjet_url} is not connected")
        tid, upload_s = await self.tiles.ensure(self.link, self.job_id)
        if upload_s is not None:
            self._totals["tile_upload_s"] = round(self._totals["tile_upload_s"] + upload_s, 3)
            self._totals["tile_uploaded"] = True
        return tid

    def _job_options(self, job: dict) -> dict:
        return dict(job.get("options") or {})

    async def _run_job(self, job: dict, resume_from: int | None, ready: asyncio.Future | None) -> None:
        loop = asyncio.get_running_loop()
        self._totals = self._new_totals()
        self._lag.reset_job()
        self.pictures.clear()
        t_job = time.monotonic()
        try:
            try:
                model = self._model_of(job)
                units = self._job_options(job).get("units")
                self.codec = self._resolve_codec()
                self._pipe = RevolutionPipeline(model, self.machine, workers=self.cfg.workers, units=units,
                                                lookahead_revs=self.cfg.lookahead_revs,
                                                record_dir=self.cfg.record_dir, codec=self.codec,
                                                worker_delay_s=self.worker_delay_s, mp_context=self.mp_context)
                self.info = await self._pipe.start()
                # parts excluded earlier (before a pause, a crash or a restart): they stay out
                self._pipe.exclusions = exclusion.exclusions_of(self.store.get_job(job["id"]))
                if len(self.info.revolutions) == 0:
                    raise PrintError(f"job {self.job_id}: the model holds no material inside the printable "
                                     f"annulus ({self.machine.r_min_mm:.1f}..{self.machine.r_max_mm:.1f} mm)")
            except (PipelineError, PrintError) as e:
                raise _Stop(str(e)) from e
            start_line = self.info.first_line if resume_from is None else int(resume_from)
            new_job = resume_from is None
            paused_first = bool(self._start_paused)
            self._start_paused = False
            # recovered after the driver had fired the last line (the daemon died in the last revolution):
            # nothing is left to print, and a CONFIGURE from past the last line is refused: the job completes
            finished = not new_job and not paused_first and start_line > self.info.last_line
            if finished:
                self._job_state("printing", f"recovered after the last line {start_line - 1}: nothing left to print")
                if ready is not None and not ready.done():
                    ready.set_result(None)
            while not finished:
                if paused_first:
                    # recovered a job the operator had paused: it stays paused until resume()
                    paused_first, new_job = False, False
                    result, value = "paused", start_line - 1
                    self._set_state("paused", f"job {self.job_id} paused after line {value} (recovered after "
                                              f"a restart); resume to continue")
                    if ready is not None and not ready.done():
                        ready.set_result(None)
                else:
                    result, value = await self._segment(start_line, new_job, ready)
                if result == "paused" and ready is not None and not ready.done():
                    ready.set_result(None)     # paused again before streaming: the resume() waiting returns
                if result == "paused" and self._stop_reason is not None and self._stop_reason.state == "paused":
                    self._stop_reason = None   # a second interruption (e.g. driver_lost after a port error) while pausing
                ready, new_job = None, False
                if result == "done":
                    break
                # paused: wait for resume() or a stop request
                self._resume_fut = loop.create_future()
                self._wake.clear()
                if self._stop_reason is not None:     # an abort that came in as the pause completed
                    self._wake.set()
                while True:
                    waiter = loop.create_task(self._wake.wait())
                    await asyncio.wait({self._resume_fut, waiter}, return_when=asyncio.FIRST_COMPLETED)
                    waiter.cancel()
                    if self._stop_reason is None or self._stop_reason.state != "paused" or self._resume_fut.done():
                        break
                    self._stop_reason = None      # interrupted while already paused (a tile re-upload after a
                    self._wake.clear()            # driver reboot shows as "starting"): it just stays paused
                if self._stop_reason is not None:
                    if self._resume_fut.done():
                        self._resume_fut.result().set_exception(PrintError(str(self._stop_reason)))
                    raise self._stop_reason
                ready = self._resume_fut.result()
                self._resume_fut = None
                # the driver's word on what it fired (it may have gone on while we could not hear it)
                ls = self._link_status()
                fresh = self._read_last_fired()
                if fresh is not None and ls.get("job_id") == wire_job_id(self.job_id) and fresh > value:
                    value = fresh
                value = await self.healer.before_resume(value)     # a rebooted driver: hello, position check
                value = await drivestop.before_resume(self, value)  # paused by the drive: position check
                start_line = value + 1
                if start_line > self.info.last_line:
                    # paused after the last line (a drive event as it finished): nothing left; paused cannot
                    # go to completed in the store, printing can
                    self._job_state("printing", f"resumed after the last line {value}: nothing left to print")
                    break
            self._totals["duration_s"] = time.monotonic() - t_job
            report = self._report()
            self.last_report = report
            self._job_state("completed", f"completed: {report['lines_fired']} lines fired, "
                                         f"{report['underruns']} underruns", report=report,
                            last_line=report["last_fired"], progress=1.0)
            await self.storeguard.settle(self.storeguard.REPORT_WAIT_S)
            self._publish("report", report=report)
            self._set_state("idle", f"job {self.job_id} completed")
        except _Stop as s:
            self._totals["duration_s"] = time.monotonic() - t_job
            await self._stop_machine(s)
            if ready is not None and not ready.done():
                ready.set_exception(PrintError(str(s)))
        except asyncio.CancelledError:
            # the daemon is shutting down: leave the job printing/paused in the store so start()
            # recovers it; stop the arm where the link still works
            await self._hard_stop()
            if ready is not None and not ready.done():
                ready.set_exception(PrintError("the daemon is shutting down"))
            raise
        except Exception as e:
            log.exception("print of job %s failed", self.job_id)
            s = _Stop(f"internal error: {type(e).__name__}: {e}")
            await self._stop_machine(s)
            if ready is not None and not ready.done():
                ready.set_exception(PrintError(str(s)))
        finally:
            self._seg = None
            await self._close_pipe()

    async def _stop_machine(self, s: _Stop) -> None:
        await self._hard_stop()
        last = self._read_last_fired()
        if last is not None and self.job_id is not None:
            self._journal(last, force=True)
        report = self._report()
        self.last_report = report
        state = s.state
        if state == "paused":
            # a drive/link pause that struck before the segment streamed (the tile upload, the drive start): no
            # segment holds it; a resumed job is interrupted (start continues from the journal), a new one stays
            # queued (nothing fired): either way it can be started again
            cur = (self.store.get_job(self.job_id) or {}).get("state") if self.job_id is not None else None
            state = "interrupted" if cur in ("printing", "paused") else None
            if state is None:
                s = _Stop(f"{s}; nothing fired: the job stays queued, start it again", cause=s.cause)
                self._fault("printer", str(s))
        if state is not None:
            self._job_state(state, str(s), report=report, last_line=last, progress=self._progress_of(last))
            await self.storeguard.settle(self.storeguard.REPORT_WAIT_S)
        self._publish("report", report=report)
        if state == "aborted" and str(s) != "emergency stop":
            self._set_state("idle", f"job {self.job_id} aborted")
        elif state == "aborted":
            self._set_state("estop", "emergency stop: check the machine, then reset")
        else:
            self._set_state("error", f"job {self.job_id} stopped: {s}")

    def _read_last_fired(self) -> int | None:
        st = self._link_status()
        v = st.get("last_fired")
        return int(v) if isinstance(v, (int, np.integer)) and v >= 0 else None

    def _link_status(self) -> dict:
        return _as_dict(self.link.status) if self.link is not None else {}

    def _link_stats(self) -> dict:
        return _as_dict(getattr(self.link, "stats", None)) if self.link is not None else {}

    def _journal(self, line: int, force: bool = False) -> None:
        now = time.monotonic()
        if self._last_journal is not None and not force:
            t, l0 = self._last_journal
            if l0 == line or now - t < self.JOURNAL_PERIOD_S:
                return
        self.storeguard.journal(self.job_id, int(line), force)    # never raises: kept if the store fails
        self._last_journal = (now, int(line))

    @staticmethod
    def _new_totals() -> dict:
        return {"lines_sent": 0, "blocks_sent": 0, "bytes_sent": 0, "segments": 0, "speed_changes": 0, "streaming_s": 0.0,
                "min_speed_factor": 1.0, "duration_s": 0.0, "underruns_at_start": None,
                "retransmits_at_start": None, "first_fired": None, "tile_upload_s": 0.0, "tile_uploaded": False}

    # ------------------------------------------------------------------ one segment of printing
    def _print_rps(self) -> float:
        return self.machine.line_rate_hz / self.machine.lines_per_rev

    def _ramp_turns(self, rps: float) -> float:
        a = self.cfg.accel_rps2
        return 1.25 * rps * rps / (2 * a) + 0.01

    async def _segment(self, start_line: int, new_job: bool, ready: asyncio.Future | None):
        """Print from ``start_line`` until the job's end ("done", report) or a pause ("paused", last fired)."""
        info, L, drive, link = self.info, self.machine.lines_per_rev, self.drive, self.link
        self._totals["segments"] += 1
        rps = self._print_rps()
        self.speed_factor = 1.0
        # 0. codec 2: the driver must hold the machine's drop tile (skipped when it does)
        tile_id = None
        if self.codec == 2:
            try:
                tile_id = await self._ensure_tile()
            except _Stop:
                raise
            except Exception as e:
                if not new_job:              # resuming: the job stays paused with the reason (.bounded)
                    return await drivestop.not_started(self, start_line, e, ready)
                raise _Stop(f"cannot start printing at line {start_line}: the drop tile for codec 2 did not "
                            f"reach the driver: {type(e).__name__}: {e}; check the link, or set print.codec "
                            f"to 1") from e
        # 1. drive up
        self.stopguard.cancel()          # the arm moves on purpose from here
        try:
            st = drive.state
            if st is None or st.fault:
                await drive.fault_reset()
            await drive.enable()
            if new_job:
                await drive.zero(0.0)
            # 2. arm a ramp distance before the first line
            target = start_line / L - self._ramp_turns(rps)
            await self._move_before(target)
            # 3. configure the driver (flushes it) and pre-fill
            if not new_job and await bounded.drop_stale_frames(link):      # the old segment's queued blocks
                log.info("job %s: dropped the last segment's frames still queued in the link before CONFIGURE",
                         self.job_id)
            await bounded.step(link.configure(wire_job_id(self.job_id), self.machine.num_nozzles,
                                              self.machine.bits_per_pixel, L, start_line, info.last_line,
                                              **({"codec": 2, "tile_id": tile_id} if self.codec == 2 else {})),
                               bounded.CONFIGURE_S, "the inkjet driver's acknowledgement of CONFIGURE")
        except _Stop:
            raise
        except Exception as e:
            if not new_job and isinstance(e, (DriveError, LinkError, bounded.StepTimeout)):   # resuming: the machine went away again
                return await drivestop.not_started(self, start_line, e, ready)                # the job waits
            if isinstance(e, (DriveError, LinkError, bounded.StepTimeout)):   # a new job: nothing fired, it stays queued
                who = "the drive" if isinstance(e, DriveError) else "the inkjet driver"
                raise _Stop(f"cannot start printing at line {start_line}: {who}: {type(e).__name__}: {e}",
                            state="paused", cause="drive_link" if isinstance(e, DriveError) else "quiet") from e
            raise _Stop(f"cannot start printing at line {start_line}: {type(e).__name__}: {e}") from e
        self._pipe.seek(start_line)
        ls = self._link_status()
        if self._totals["underruns_at_start"] is None:
            self._totals["underruns_at_start"] = int(ls.get("underruns", 0) or 0)
            self._totals["retransmits_at_start"] = int(self._link_stats().get("retransmits", 0) or 0)
        seg = self._seg = Segment(start_line=start_line, rev_n=start_line // L)
        self._stop_reason = None
        sender = asyncio.get_running_loop().create_task(self._sender(seg), name="print-sender")
        try:
            # pre-fill: until prefill_lines are sent (or the driver refuses more, or everything is
            # sent) and the pipeline's lookahead is full, so the arm starts with the most cushion
            prefill = min(self.cfg.prefill_lines, info.last_line + 1 - start_line)
            t_end = time.monotonic() + 60
            while seg.sent_to - start_line < prefill or not self._pipe.full_and_ready():
                if sender.done():
                    sender.result()
                    break
                if seg.sender_blocked_since and time.monotonic() - seg.sender_blocked_since > 0.2 \
                        and self._pipe.full_and_ready():
                    break     # the driver's buffer is full
                if time.monotonic() > t_end:
                    raise _Stop(f"the host could not pre-fill {prefill} lines in 60 s",      # a resume: stays paused
                                state="failed" if new_job else "paused", cause="prefill")
                if self._stop_reason:
                    raise self._stop_reason
                await asyncio.sleep(0.005)
            # 4. ramp to print speed
            self._job_state("printing", f"printing from line {start_line}",
                            revolutions=len(info.revolutions))
            if not await self.storeguard.settle(self.storeguard.START_WAIT_S):     # "printing" durable first
                raise _Stop(self.storeguard.problem or "the job store did not record the start in time",
                            state="paused", cause="store")
            self._set_state("printing", f"printing job {self.job_id} from line {start_line}")
            await drive.set_velocity(rps * self.speed_factor, self.cfg.accel_rps2)
            seg.ramped = True
            seg.t_ramp = time.monotonic()
            if ready is not None and not ready.done():
                ready.set_result(None)
            return await self._monitor(seg, sender)
        except _Stop as stop:
            if stop.state != "paused":
                raise
            sender.cancel()                  # nothing more for a driver that is gone or rebooted
            return await self._interrupted(seg, stop)
        except Exception as e:
            if isinstance(e, DriveError):    # a drive command on a link that just dropped: pause, as its event does
                sender.cancel()
                st_ = self._stop_reason
                return await self._interrupted(seg, st_ if st_ is not None and st_.state == "paused" else
                                               _Stop(f"drive: {e}", state="paused", cause="drive_link"))
            if isinstance(e, (DriverLostError, LinkTimeout, LinkClosedError)):
                # the inkjet link went away during the pre-fill or the ramp (the sender saw it before the link's
                # event came): pause at the driver's last fired line, as that event does; the heal resumes it
                sender.cancel()
                st_ = self._stop_reason
                return await self._interrupted(seg, st_ if st_ is not None and st_.state == "paused" else
                                               _Stop(f"inkjet driver: {e}", state="paused", cause="driver_lost"))
            lf = self._read_last_fired()
            where = f"after line {lf}" if lf is not None and lf >= start_line else f"before line {start_line}"
            raise _Stop(f"printing stopped {where}: {type(e).__name__}: {e}") from e
        finally:
            if seg.t_ramp is not None:
                self._totals["streaming_s"] += time.monotonic() - seg.t_ramp
            if sender.done() and not sender.cancelled():
                sender.exception()           # retrieved: reported through the monitor or not needed
            if not sender.done():
                sender.cancel()
                try:
                    await sender
                except (asyncio.CancelledError, Exception):
                    pass

    async def _move_before(self, target_turns: float) -> None:
        """Put the arm at or before ``target_turns`` (never firing: the driver is not configured for
        these lines), then stand still."""
        drive = self.drive
        st = drive.state or await drive.next_sample()
        if st.turns <= target_turns:
            return
        speed = max(0.05, min(self._print_rps(), drive.map.max_speed_rps * 0.5))
        await drive.set_velocity(-speed, self.cfg.accel_rps2)
        t_end = time.monotonic() + 120
        while True:
            st = await drive.next_sample()
            if st.fault:
                raise _Stop("drive fault while positioning the arm")
            # stop early enough that the deceleration ends before the target
            brake = speed * speed / (2 * self.cfg.accel_rps2)
            if st.turns - brake <= target_turns - 0.002:
                break
            if time.monotonic() > t_end:
                raise _Stop(f"the arm did not reach turn {target_turns:.4f} in 120 s (at {st.turns:.4f})")
        st = await drive.stop(self.cfg.accel_rps2)

    async def _sender(self, seg: Segment) -> None:
        """Stream the pipeline's blocks to the driver, in order, as credit allows."""
        pipe, link = self._pipe, self.link
        while True:
            rev = await pipe.next()
            if rev is None:
                return
            self.pictures.keep(rev.n, rev.preview)
            seg.rev = rev
            firsts = np.array([block_range(b)[0] for b in rev.blocks], dtype=np.int64)
            cum = np.cumsum([getattr(b, "nbytes", 0) + 16 for b in rev.blocks], dtype=np.int64)
            seg.firsts, seg.cum = firsts, cum
            for i, block in enumerate(rev.blocks):
                seg.idx = i
                first, count = block_range(block)
                seg.sender_blocked_since = time.monotonic()
                await link.send_block(block)
                seg.sender_blocked_since = None
                seg.sent_to = first + count
                self._totals["lines_sent"] += count
                self._totals["blocks_sent"] += 1
            seg.sent_to = max(seg.sent_to, rev.end_line)
            self._totals["bytes_sent"] += rev.encoded_bytes
            stop = seg.stop_line
            if stop is not None and seg.sent_to > stop:
                return

    def _lookahead(self, seg: Segment, last_fired: int) -> int:
        """Lines ready ahead of the arm (:meth:`.segment.Segment.lookahead`)."""
        return seg.lookahead(last_fired, self._pipe.ready_lines() if self._pipe else 0)

    async def _monitor(self, seg: Segment, sender: asyncio.Task):
        info, drive = self.info, self.drive
        self.sync.restart()
        self.rate.restart()
        t_speed = 0.0
        while True:
            self._wake.clear()
            try:
                await asyncio.wait_for(self._wake.wait(), self.MONITOR_PERIOD_S)
            except asyncio.TimeoutError:
                pass
            if self._stop_reason is not None:
                raise self._stop_reason
            if self.storeguard.must_pause() and seg.stop_line is None:     # the journal cannot be written
                raise _Stop(self.storeguard.problem, state="paused", cause="store")
            if sender.done() and not sender.cancelled() and isinstance(sender.exception(), PipelineBroken):
                raise _Stop(str(sender.exception()), state="paused", cause="workers")
            if sender.done() and not sender.cancelled() and sender.exception() is not None:
                e = sender.exception()
                raise _Stop(f"streaming failed: {type(e).__name__}: {e}")
            now = time.monotonic()
            st = drive.state
            ls = self._link_status()
            # freshness of the driver's report (it counts uptime_ms in every report)
            status_age = seg.status_age(ls.get("uptime_ms"), now)
            if status_age > self.DRIVER_QUIET_S and seg.stop_line is None:
                why = getattr(self.link, "port_problem", None)      # the serial device itself failed: say which
                raise _Stop(why or f"the inkjet driver has sent no report for {status_age:.2f} s (link down?)",
                            state="paused", cause="quiet")
            last = ls.get("last_fired")
            last = int(last) if isinstance(last, (int, np.integer)) and last >= seg.start_line - 1 else \
                seg.start_line - 1
            if self._totals["first_fired"] is None and last >= seg.start_line:
                self._totals["first_fired"] = seg.start_line
            # observed wall line rate (time scale independent)
            self.rate.observe(st)
            # journal: the driver's confirmed line
            if last >= seg.start_line:
                self._journal(last)
            # finished?
            if last >= info.last_line:
                await drive.stop(self.cfg.accel_rps2)
                self._journal(last, force=True)
                fut, self._pause_req = self._pause_req, None
                if fut is not None and not fut.done():       # a pause that reached the end: finished
                    fut.set_result(last)
                return "done", last
            # sync check: the driver's line against the drive's position (extrapolated to now)
            # ... with a fresh drive reading only: a silent drive's last sample is no position (its link_lost
            # event pauses the job; chaos watchdog_trip@ramp failed it "out of sync" on a stale sample)
            drive_fresh = st is not None and st.connected and now - st.t_host < max(0.3, 5.0 / max(drive.poll_hz, 1))
            if st is not None and seg.ramped and status_age < 0.15 and drive_fresh:
                why = self.sync.check(seg, st, last, now, self.rate.value, info.last_line,
                                      status_age if ls.get("uptime_ms") is not None else None)
                if why is not None:          # the arm stops; the job pauses for the operator (finding B)
                    raise _Stop(why, state="paused", cause="sync")
            # pause request
            if self._pause_req is not None and seg.stop_line is None:
                await self._begin_pause(seg, st, last)
            if seg.stop_line is not None:
                if st is not None and abs(st.velocity_rps) <= drive.map.standstill_rps and \
                        seg.stopping_done:
                    return await self._finish_pause(seg)
                continue
            # speed: slow BEFORE the lookahead runs out, raise again when recovered
            if now - t_speed >= 0.1 and seg.ramped:
                t_speed = now
                await self._adapt_speed(seg, last)
            self._progress(seg, last, st)

    def _next_rev(self):
        """The pipeline's next finished revolution, if it is ready (for the link budget), else None."""
        if self._pipe is not None and self._pipe.head_ready():
            return self._pipe._queue[0][2].result()
        return None

    async def _adapt_speed(self, seg: Segment, last: int) -> None:
        """Ask the governor for the speed factor (:class:`.governor.SpeedGovernor`) and apply a change."""
        rate = self.rate.value
        if rate <= 1:
            return
        now = time.monotonic()
        ahead = self._lookahead(seg, last)
        full_rate0 = rate / max(self.speed_factor, 1e-3)
        st = self.drive.state if self.drive is not None else None
        link_cap = self.governor.link_limit(seg, st, rate, full_rate0, now, self._next_rev())
        ls = self._link_status()
        target = self.governor.target(self.speed_factor, rate, self.info.last_line - last, ahead,
                                      int(ls.get("buffered", 0) or 0), int(ls.get("free", 0) or 0),
                                      self._production_rate(), link_cap)
        if self.governor.changes(target, self.speed_factor):
            old = self.speed_factor
            self.speed_factor = target
            self._totals["speed_changes"] += 1
            self._totals["min_speed_factor"] = min(self._totals["min_speed_factor"], target)
            await self.drive.set_velocity(self._print_rps() * target, self.cfg.accel_rps2)
            self._publish("speed", factor=round(target, 3), previous=round(old, 3),
                          lookahead_lines=self._lookahead(seg, last))
            ls = self._link_status()
            log.info("speed factor %.3f -> %.3f (lookahead %d lines: %d buffered in the driver, %d encoded; "
                     "%.0f lines/s)", old, target, self._lookahead(seg, last), int(ls.get("buffered", 0) or 0),
                     self._pipe.ready_lines() if self._pipe else 0, self.rate.value)

    def _production_rate(self) -> float:
        """Lines per wall second the workers produce (from their wall time per revolution)."""
        return production_rate(self._pipe, self.cfg.workers, self.machine.lines_per_rev)

    async def _begin_pause(self, seg: Segment, st, last: int) -> None:
        L = self.machine.lines_per_rev
        v = abs(st.velocity_rps) if st is not None else self._print_rps()
        decel_lines = v * v / (2 * self.cfg.accel_rps2) * L
        react = self.rate.value * 0.25                     # lines during a quarter second of reaction
        here = max(last, math.floor(st.turns * L) if st is not None else last)
        stop = int(min(self.info.last_line, here + decel_lines * 1.05 + react + 16))
        seg.stop_line = stop
        self._set_state("pausing", f"pausing at line {stop}")
        await self.link.stop_at(stop)
        await self.drive.stop(self.cfg.accel_rps2)
        seg.stopping_done = True

    async def _interrupted(self, seg: Segment, stop: _Stop):
        """A recoverable interruption (underrun, the driver quiet or lost): stop the arm at once and
        pause the job at the driver's last fired line; resume() continues from the line after it."""
        self._stop_reason = None
        if not await self.stopguard.until_stopped(f"after {stop}", 10.0):
            log.error("pausing after %s with the arm's standstill not confirmed yet: the stop guard goes on", stop)
        try:
            await asyncio.wait_for(self.link.abort(), 3)
        except Exception as e:
            log.warning("driver abort after %s failed: %s", stop, e)
        self._pause_req = self._pause_req or asyncio.get_running_loop().create_future()
        seg.pause_reason = str(stop)
        if stop.cause == "underrun" and self.drive is not None:
            seg.pause_reason += self.drive.silence_note()      # the host starved the driver of a silent drive
        seg.pause_cause = stop.cause
        return await self._finish_pause(seg)

    async def _finish_pause(self, seg: Segment):
        # the driver's final word on what it fired: wait for two equal reports
        prev = None
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            v = self._read_last_fired()
            if v is not None and v == prev:
                break
            prev = v
            await asyncio.sleep(0.1)
        last = self.healer.last_fired(self._read_last_fired())     # a rebooted driver: its last report before
        if last is None or last < seg.start_line - 1:
            last = seg.start_line - 1
        self._journal(last, force=True)
        why = seg.pause_reason
        msg = f"paused after line {last}" + (f": {why}; resume when the cause is fixed" if why else "")
        msg += self.healer.paused(seg.pause_cause, last)
        self._job_state("paused", msg, last_line=last, progress=self._progress_of(last))
        await self.storeguard.settle(self.storeguard.REPORT_WAIT_S)     # stored before it is reported
        fut, self._pause_req = self._pause_req, None
        self._set_state("paused", msg)
        if fut is not None and not fut.done():
            fut.set_result(last)
        return "paused", last

    def _progress(self, seg: Segment, last: int, st) -> None:
        now = time.monotonic()
        if now - seg.t_progress < 0.25:
            return
        seg.t_progress = now
        s = self.status()
        self._publish("progress", progress=s["progress"], line=s["line"], revolution=s["revolution"],
                      speed_rps=s["speed_rps"], buffer_fill=s["buffer_fill"])

    # ------------------------------------------------------------------ recovery
    async def _recover(self, job: dict) -> None:
        """A job was printing/paused when the daemon died: resume it if that is safe, else say why
        (the decision: :func:`.recovery.decide`)."""
        self.job_id = job["id"]
        journal = self.store.journal_read(self.job_id)
        # what the driver says
        await asyncio.sleep(0.2)                     # a fresh status report after the handshake
        ls = self._link_status()
        st = self.drive.state or await self.drive.next_sample()
        # stop the machine first, whatever happens next
        await self._hard_stop()
        d = recovery.decide(job_id=self.job_id, wire_id=wire_job_id(self.job_id), auto_resume=self.cfg.auto_resume,
                            journal=journal, driver_job=ls.get("job_id"), driver_last=ls.get("last_fired"),
                            turns=st.turns, drive_fault=bool(st.fault), lines_per_rev=self.machine.lines_per_rev,
                            tolerance_lines=self.cfg.sync_tolerance_lines)
        if not d.resume:
            self._publish("recovery", resumed=False, message=d.message)
            self._job_state("interrupted", f"not resumed after the restart: {d.message}")
            await self.storeguard.settle(self.storeguard.REPORT_WAIT_S)
            self._set_state("idle", f"job {self.job_id} interrupted: {d.message}")
            self.job_id = None
            return
        try:
            last = d.last
            log.warning(d.message)
            self._publish("recovery", resumed=True, message=d.message, last_fired=last, journal=journal)
            self.store.add_event(self.job_id, "recovery", d.message)
            if last is not None:
                self._journal(last, force=True)
            self._start_paused = job.get("state") == "paused" and last is not None
            await self._begin(dict(job), resume_from=None if last is None else last + 1)
        except PrintError as e:
            if self.state == "paused" and self._task is not None and not self._task.done():
                # the recovery's first segment paused before streaming (drivestop.not_started: a transient such
                # as a driver reboot during its tile upload): the job waits paused with the reason and a resume
                # continues it; not `interrupted` beside a live print task that no start could replace
                log.warning("job %s: the recovery paused before printing: %s", job["id"], e)
                return
            self.job_id = job["id"]
            self._job_state("interrupted", f"not resumed after the restart: {e}")
            await self.storeguard.settle(self.storeguard.REPORT_WAIT_S)
            self._set_state("idle", str(e))
            self.job_id = None

    # ------------------------------------------------------------------ status & report
    def status(self) -> dict:
        """The printer's status (docs/CONTRACTS.md): :func:`.status.status_of`."""
        g = self.storeguard
        if g.pending and time.monotonic() - g._t_try >= g.RETRY_S:
            g.flush()                    # a job state the store could not take (e.g. completed while full)
        return {**status_of(self), **g.status()}

    def _report(self) -> dict:
        """What the job made so far: :func:`.status.report_of`."""
        return report_of(self)

    # ------------------------------------------------------------------ live pictures
    def live_png(self, kind: str, marker: bool = True) -> bytes:
        """PNG of the revolution being printed (:class:`.pictures.LivePictures`): ``"disk"`` or ``"strip"``;
        ``marker=False`` leaves the arm / line marker out."""
        st = self.drive.state if self.drive is not None else None
        return self.pictures.png(kind, st.turns if st is not None else 0.0, marker)
