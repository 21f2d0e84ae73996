"""The arm must not turn while no job is in hand (issue 12 deliverable 4: the slow idle drive poll keeps this).

While idle the drive is polled slowly (``PrintController.IDLE_POLL_HZ``, 2 Hz: still two feeds a second of the
drive's 1 s Modbus watchdog, which is live while it stays enabled between jobs). The keeper sees a lost drive
link (``link_lost`` after ``max_failed_polls`` failed polls or ``link_timeout_s``) and the poll sees a fault at
the next sample; this guard sees an arm that turns with no print streaming (a command from elsewhere on the
bus, a drive that kept a velocity) and quick-stops it through :func:`.drivestop.stop_if_moving`, saying so in
the printer's message. Bound: the turning shows in the next idle sample (<= 1 / IDLE_POLL_HZ = 0.5 s), the
guard looks every ``PERIOD_S`` (0.5 s), so the quick stop is sent within ~1 s (+ the drive's ramp down).
One asyncio sleep per ``PERIOD_S``: two wake-ups a second, nothing on the wire of its own.
"""
from __future__ import annotations

import asyncio
import logging
import time

from ...aiotasks import stop_task

log = logging.getLogger("helixhost.printer")


class IdleGuard:
    PERIOD_S = 0.5            # how often the last drive sample is looked at while idle
    FRESH_S = 2.0             # a sample older than this is no evidence (a lost link is the keeper's case)

    def __init__(self, ctl):
        self.ctl = ctl
        self.stops = 0                    # arms stopped because they turned while idle
        self.last: dict | None = None     # the last one: when, how fast
        self._task: asyncio.Task | None = None

    def start(self) -> None:
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._run(), name="idle-guard")

    async def stop(self) -> None:
        t, self._task = self._task, None
        await stop_task(t)

    def turning(self):
        """The drive's last sample when it shows the arm turning with no job in hand, else None."""
        ctl = self.ctl
        drive = ctl.drive
        if ctl.state != "idle" or (ctl._task is not None and not ctl._task.done()):
            return None
        if drive is None or not drive.connected:
            return None
        st = drive.state
        if st is None or not st.connected or time.monotonic() - st.t_host > self.FRESH_S:
            return None
        return st if abs(st.velocity_rps) > drive.map.standstill_rps else None

    async def check(self) -> bool:
        """One look; True when it stopped a turning arm."""
        st = self.turning()
        if st is None:
            return False
        from .drivestop import stop_if_moving
        why = f"the arm turned while idle ({st.velocity_rps:+.3f} turns/s, no job in hand)"
        log.warning("%s: quick stop", why)
        self.stops += 1
        self.last = {"t": time.time(), "velocity_rps": round(st.velocity_rps, 4)}
        self.ctl._set_state("idle", f"{why}: quick stop; nothing may move the arm while no job runs")
        await stop_if_moving(self.ctl, why)       # returns once a fresh sample shows standstill (or the guard has it)
        return True

    async def _run(self) -> None:
        while True:
            await asyncio.sleep(self.PERIOD_S)
            try:
                await self.check()
            except asyncio.CancelledError:
                raise
            except Exception:                 # never let the guard die silently
                log.exception("idle guard")
