"""What every part of the print controller shares: its errors, its view of the settings, the job id and
block helpers, and the event loop's lag meter."""
from __future__ import annotations

import asyncio
import collections
import os
import zlib
from dataclasses import dataclass

import numpy as np

#: job states that mean "the machine was printing this job" (recovery looks for them)
ACTIVE_JOB_STATES = ("printing", "paused")


def as_dict(st) -> dict:
    """A link report (dict, dataclass or plain object; None = nothing yet) as a plain dict."""
    if st is None:
        return {}
    if isinstance(st, dict):
        return st
    if hasattr(st, "as_dict"):
        return st.as_dict()
    if hasattr(st, "__dataclass_fields__"):
        import dataclasses
        return dataclasses.asdict(st)
    return dict(vars(st))


class PrintError(RuntimeError):
    """A print command cannot be done now, or a print stopped; the message says why and what to do."""


@dataclass
class PrintConfig:
    """Everything the controller reads from the daemon settings (one place: :func:`read_settings`).
    The defaults live in :mod:`helixhost.settings`, which validates them; none are repeated here."""
    inkjet_url: str
    baudrate: int
    drive_url: str
    drive_map: str
    device_id: int
    poll_hz: float
    lookahead_revs: int
    workers: int
    sync_tolerance_lines: int
    prefill_lines: int
    accel_rps2: float
    speed_margin: float
    record_dir: str | None
    auto_resume: bool
    codec: str | int                 # auto: 2 when the driver reports it, else 1
    auto_resume_after_s: float = 5.0     # self-healing (:mod:`.heal`): link healthy this long, then resume
    auto_resume_max: int = 3             # at most this many automatic resumes per job
    serial_pattern: str | None = None    # print.serial_pattern: the parts' serials (issue 22, host.serials)
    drive_options: dict | None = None    # DriveClient's timeout_s, max_failed_polls, rtu_retries (settings drive.*)
    build_box_interlock: bool = True     # a new job waits for the build box to be confirmed empty (host.buildbox)


def read_settings(settings) -> PrintConfig:
    """The controller's view of validated daemon settings (:class:`helixhost.settings.Settings`)."""
    ink, drv, pr = settings.inkjet, settings.drive, settings.print
    return PrintConfig(inkjet_url=ink.url, baudrate=ink.baudrate, drive_url=drv.url, drive_map=drv.map,
                       device_id=drv.device_id, poll_hz=drv.poll_hz, lookahead_revs=pr.lookahead_revs,
                       workers=pr.workers, sync_tolerance_lines=pr.sync_tolerance_lines,
                       prefill_lines=pr.prefill_lines, accel_rps2=pr.accel_rps2, speed_margin=pr.speed_margin,
                       record_dir=os.fspath(pr.record_dir) if pr.record_dir else None,
                       auto_resume=pr.auto_resume, codec=pr.codec,
                       auto_resume_after_s=pr.auto_resume_after_s, auto_resume_max=pr.auto_resume_max,
                       drive_options={"timeout_s": drv.timeout_s, "max_failed_polls": drv.max_failed_polls,
                                      "rtu_retries": drv.rtu_retries},
                       serial_pattern=getattr(pr, "serial_pattern", None),
                       build_box_interlock=getattr(pr, "build_box_interlock", True))


# ------------------------------------------------------------------------------------------ helpers
def wire_job_id(job_id) -> int:
    """The job id as the driver stores it (32-bit): integers as they are, other ids by CRC32."""
    try:
        v = int(job_id)
        if 0 <= v < 2 ** 32:
            return v
    except (TypeError, ValueError):
        pass
    return zlib.crc32(str(job_id).encode()) & 0xFFFFFFFF


def block_range(block) -> tuple[int, int]:
    """(first absolute line, line count) of an encoded :class:`helixhost.protocol.LineBlock`."""
    return int(block.first_line), int(block.count)


class LoopLag:
    """The event loop's own lag: a task that sleeps ``period_s`` and records how much it overslept.

    ``snapshot()`` -> {p50, p99, max, samples} in milliseconds over the last ``window`` samples;
    ``job_snapshot()`` over everything since ``reset_job()``."""

    #: the probe's period while no job is in hand (``active`` False): an idle daemon costs next to nothing
    IDLE_PERIOD_S = 0.5

    def __init__(self, period_s: float = 0.005, window: int = 4000):
        self.period_s = period_s
        self.active = True               # the controller sets it False while idle (slow probe)
        self.recent: collections.deque = collections.deque(maxlen=window)
        self.job: list[float] = []
        self._task: asyncio.Task | None = None

    def start(self) -> None:
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._run(), name="loop-lag")

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            t0 = loop.time()
            period = self.period_s if self.active else self.IDLE_PERIOD_S
            await asyncio.sleep(period)
            lag = max(0.0, loop.time() - t0 - period) * 1000.0
            self.recent.append(lag)
            if len(self.job) < 2_000_000:
                self.job.append(lag)

    @staticmethod
    def _stats(vals) -> dict:
        if not len(vals):
            return {"p50": 0.0, "p99": 0.0, "max": 0.0, "samples": 0}
        a = np.fromiter(vals, dtype=float)
        return {"p50": round(float(np.percentile(a, 50)), 3), "p99": round(float(np.percentile(a, 99)), 3),
                "max": round(float(a.max()), 3), "samples": int(a.size)}

    def snapshot(self) -> dict:
        return self._stats(self.recent)

    def job_snapshot(self) -> dict:
        return self._stats(self.job)

    def reset_job(self) -> None:
        self.job = []

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):
                pass
            self._task = None


class StopPrint(Exception):
    """Internal to the print controller: the current segment must stop (reason in args[0], job state in
    .state: "paused" for a recoverable interruption, "aborted", or "failed")."""

    def __init__(self, reason: str, state: str = "failed", cause: str | None = None):
        super().__init__(reason)
        self.state = state
        self.cause = cause               # what interrupted a pause (heal.RESUMABLE_CAUSES may resume by itself)
