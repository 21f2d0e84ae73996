"""One print, start to finish: synchronised streaming, pause/resume/abort, journal, recovery.

:class:`PrintController` ties the inkjet driver link (:mod:`helixhost.wire.link`), the lead-screw
drive (:mod:`helixhost.motion`), the revolution pipeline (:mod:`helixhost.host.pipeline`, worker
processes that slice, fire and encode revolutions ahead) and the job store together.

A segment of printing (a new job, or a resume from the line after the last one fired; :mod:`.runner`):

1. the drive is fault-reset and enabled; the arm is put a short lead before the first line
   (backing up over lines already fired never fires them again: the driver fires a buffered
   line only when the encoder crosses it moving forward, and only lines >= the configured start);
2. codec 2 (``print.codec`` auto on a protocol 1.1 driver, or 2): the machine's drop tile is uploaded
   unless the driver reports holding it (``tile`` events with progress; counted in ``status()["tile"]``);
   the driver is configured for ``start_line .. last_line`` (this flushes its buffer; codec 2 with the
   tile id) and its buffer pre-filled with ``prefill_lines`` (codec-2 blocks carry coverage runs only);
3. the arm ramps to print speed ``line_rate / L`` turns/s times a speed factor <= 1 (lines fired while
   it still speeds up land where they belong: the driver fires by the encoder);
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
import os
import time

from ...geometry.machine import Machine
from ..pipeline import PipelineError, RevolutionPipeline, WorkerPool  # noqa: F401 (RevolutionPipeline: tests)
from .. import exclusion, ledger
from .keeper import ConnectionKeeper
from . import drivestop
from .base import (ACTIVE_JOB_STATES, LoopLag, PrintConfig, PrintError, StopPrint as _Stop,  # noqa: F401 (re-exported)
                   block_range, read_settings, wire_job_id)
from .events import ControllerEvents
from .heal import AutoResumer
from .governor import RateMeter, SpeedGovernor
from .pictures import LivePictures
from .preparing import Preparing
from .recovering import Recovering
from .runner import SegmentRunner
from .segment import Segment
from .stopping import Stopping
from .sync import SyncChecker
from .storeguard import StoreGuard  # noqa: F401  (the synchronous guard; the print path uses StoreWriter)
from .storewriter import StoreWriter
from .status import report_of, status_of
from .tiles import TileManager

__all__ = ["PrintController", "PrintError", "PrintConfig", "read_settings", "wire_job_id", "block_range",
           "LoopLag", "ACTIVE_JOB_STATES"]

log = logging.getLogger("helixhost.printer")

# ------------------------------------------------------------------------------------------ controller
class PrintController(ControllerEvents, Preparing, SegmentRunner, Stopping, Recovering):
    """The print engine of the daemon.  See the module docstring; API per docs/CONTRACTS.md.

    ``settings``: daemon settings (read once by :func:`read_settings`); ``store``: a
    :class:`helixhost.store.JobStore`; ``machine``: a :class:`Machine` or profile name.
    Keyword-only extras (tests, benchmarks, the demo): ``record_dir`` (overrides
    ``print.record_dir``), ``worker_delay_s`` (test-only: slow the workers), ``mp_context``.

    It keeps the sequence of a job (segments, pause, resume, exclude); the parts, each in its own module:
    one segment (:mod:`.runner`), events and the driver's word (:mod:`.events`), stopping (:mod:`.stopping`),
    recovery (:mod:`.recovering`, :mod:`.recovery`), the segment's state (:mod:`.segment`), the speed
    governor (:mod:`.governor`), the sync checker (:mod:`.sync`), the drop tile (:mod:`.tiles`), the pictures.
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
        self.workers: WorkerPool | None = None       # kept from start() to close(): warm for every job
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

    # ------------------------------------------------------------------ connection
    async def start(self) -> None:
        """Connect to the driver and the drive; recover a print the daemon left behind."""
        self._lag.start()
        if self.workers is None:         # warm slicing workers from now on: a job does not wait for them to spawn
            self.workers = WorkerPool(self.machine, self.cfg.workers, self.mp_context)
            self.workers.start()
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
        # store calls on a thread: the loop never waits on SQLite (its first call here would open its connection)
        active = await asyncio.to_thread(self.store.list_jobs, states=list(ACTIVE_JOB_STATES))
        if active:
            job = active[0]
            for other in active[1:]:
                await asyncio.to_thread(self.store.set_state, other["id"], "interrupted",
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
                                     device_id=self.cfg.device_id, poll_hz=self.cfg.poll_hz,
                                     **(self.cfg.drive_options or {}))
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
        if self.workers is not None:
            w, self.workers = self.workers, None
            await w.aclose()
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
            job = await asyncio.to_thread(self.store.get_job, job_id)     # the loop never waits on SQLite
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
                j = await asyncio.to_thread(self.store.journal_read, job["id"])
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
        self._resume_fut = None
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

    # ------------------------------------------------------------------ the job task
    def _model_of(self, job: dict):
        """The model of a job: a stored file's path, or a built-in model's name (``builtin:propeller``; the
        workers build it, off the event loop)."""
        f = job.get("file") or ""
        if f.startswith("builtin:"):
            from ...geometry import builtin
            fn = getattr(builtin, f.split(":", 1)[1], None)
            if fn is None or not callable(fn):
                raise PrintError(f"job {job.get('id')}: no built-in model {f!r} (there is builtin:propeller)")
            return f
        try:
            return os.fspath(self.store.file_path(f))
        except Exception as e:
            raise PrintError(f"job {job.get('id')}: {e}") from e

    async def _run_job(self, job: dict, resume_from: int | None, ready: asyncio.Future | None) -> None:
        loop = asyncio.get_running_loop()
        self._totals = self._new_totals()
        self._lag.reset_job()
        self.pictures.clear()
        t_job = time.monotonic()
        try:
            try:
                await self._prepare(job)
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
                    self._arm_resume()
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
                self._arm_resume()        # paused: wait for resume() or a stop (one taken early waits in it)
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
            self._job_state("completed", f"{report['lines_fired']} lines fired, {report['underruns']} underruns",
                            report=report,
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
            ledger.feed_for(self.store).done(self.job_id)    # an aborted print's last nozzle counts (issue 23)
            await self._close_pipe()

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
