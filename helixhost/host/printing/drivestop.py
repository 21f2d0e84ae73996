"""The arm stopped for sure, and a print the drive interrupted paused (chaos findings 1 and 2, issue 12).

A quick stop sent over a Modbus link that is down fails ("the link is down"); a drop shorter than the drive's
communication watchdog leaves the drive turning by itself. So a stop here is not one command but a promise:
:class:`StopGuard` sends the quick stop again, over whichever drive client the controller holds now (the
keeper may replace it), until a *fresh* poll sample shows the arm at standstill. It gives up only when the
drive confirmed standstill; while the link stays down it keeps trying (every ``RETRY_S``) and says so in the
log every ``LOG_EVERY_S``. A drive that tripped its own watchdog (fault reaction, quick stop active) brakes by
itself: the guard waits for its standstill sample without commanding anything.

:func:`stop_if_moving` is what the keeper does on every (re)connect with no print streaming: read the drive's
state and quick-stop it if it turns, logging why.

A drive event while printing (the drive faulted, its Modbus link dropped, its watchdog tripped) pauses the
job (:data:`CAUSES`) instead of failing it: the arm is stopped through the guard, the job is ``paused`` after
the driver's last fired line with the reason. A resume is refused while the drive is in fault or not
connected (:func:`resume_refusal`: reset the fault first, the existing ``POST /api/printer/reset``); before
it continues at last fired + 1, :func:`before_resume` checks the drive's position against the last fired line
and the journal (:func:`.heal.position_disagrees`, the driver-reboot check) and interrupts the job with the
reason where they disagree. Only a Modbus link drop with the drive unfaulted resumes by itself
(``drive_link`` in :data:`.heal.RESUMABLE_CAUSES`); a fault or a tripped watchdog waits for the operator.
"""
from __future__ import annotations

import asyncio
import logging
import time

from ...motion.cia402 import OPERATION_ENABLED
from .base import StopPrint

log = logging.getLogger("helixhost.printer")

#: drive event type -> the StopPrint cause of the pause it makes while printing
CAUSES = {"drive_fault": "drive_fault", "link_lost": "drive_link", "quick_stop": "drive_watchdog"}
#: causes after which the drive's position is checked before a resume
DRIVE_CAUSES = tuple(CAUSES.values())


def _standstill(drive, st) -> bool:
    return abs(st.velocity_rps) <= drive.map.standstill_rps


async def stop_once(ctl, timeout_s: float = 3.0) -> bool:
    """One attempt over ``ctl.drive``: True when a fresh sample shows standstill (after a quick stop if the
    drive was enabled and turning); False when the link is down or the arm still turns."""
    drive = ctl.drive
    if drive is None or not drive.connected:
        return False
    try:
        st = await drive.next_sample(min(timeout_s, 2.0))
        if _standstill(drive, st):
            return True
        if st.state == OPERATION_ENABLED:
            await asyncio.wait_for(drive.quick_stop(wait=True), timeout_s)
        else:                   # fault reaction / quick stop active: it brakes by itself
            await drive.wait_for(lambda s: _standstill(drive, s), timeout_s, "standstill")
        st = await drive.next_sample(2.0)
        return _standstill(drive, st)
    except asyncio.CancelledError:
        raise
    except Exception as e:
        log.debug("stop attempt failed: %s", e)
        return False


class StopGuard:
    """Keeps stopping the arm until the drive confirms standstill (see the module docstring)."""

    RETRY_S = 0.25
    LOG_EVERY_S = 10.0

    def __init__(self, ctl):
        self.ctl = ctl
        self._task: asyncio.Task | None = None
        self.why = ""
        self.since: float | None = None
        self.attempts = 0
        self.confirmed = 0               # stops confirmed after a first attempt had failed

    @property
    def active(self) -> bool:
        return self._task is not None and not self._task.done()

    def start(self, why: str) -> None:
        """Stop the arm in the background until confirmed (idempotent while one runs)."""
        if self.active:
            return
        self.why, self.since, self.attempts = why, time.monotonic(), 0
        log.warning("the arm's standstill is not confirmed (%s): the host keeps sending the quick stop until the "
                    "drive confirms it", why)
        self._task = asyncio.get_running_loop().create_task(self._run(), name="stop-guard")

    def cancel(self) -> None:
        """A new segment moves the arm on purpose: the guard's job is over."""
        t, self._task = self._task, None
        if t is not None and not t.done() and t is not asyncio.current_task():
            t.cancel()

    async def until_stopped(self, why: str, timeout_s: float) -> bool:
        """Stop now and wait up to ``timeout_s`` for the confirmation; if it does not come, the guard goes on
        in the background. True when confirmed."""
        t_end = time.monotonic() + timeout_s
        while True:
            if await stop_once(self.ctl, max(0.5, min(3.0, t_end - time.monotonic()))):
                return True
            if time.monotonic() >= t_end:
                self.start(why)
                return False
            await asyncio.sleep(self.RETRY_S)

    async def _run(self) -> None:
        t_log = time.monotonic()
        try:
            while True:
                self.attempts += 1
                if await stop_once(self.ctl):
                    self.confirmed += 1
                    log.warning("the drive confirms standstill %.1f s after the stop could not be delivered (%s), "
                                "after %d attempts", time.monotonic() - self.since, self.why, self.attempts)
                    self.ctl._publish("drive", event="standstill_confirmed", message=f"the arm stopped ({self.why})")
                    return
                if time.monotonic() - t_log >= self.LOG_EVERY_S:
                    t_log = time.monotonic()
                    log.error("the arm's standstill is still not confirmed %.0f s after the stop (%s): the drive "
                              "link is %s; check the drive", t_log - self.since, self.why,
                              "up" if self.ctl.drive is not None and self.ctl.drive.connected else "down")
                await asyncio.sleep(self.RETRY_S)
        except asyncio.CancelledError:
            pass

    def status(self) -> dict:
        return {"active": self.active, "why": self.why if self.active else None, "attempts": self.attempts,
                "confirmed_late": self.confirmed}


async def stop_if_moving(ctl, why: str) -> None:
    """On a (re)connect with no print streaming: the drive must not turn. Reads its state, quick-stops it if
    it turns (logging why); where that cannot be confirmed, the guard takes over."""
    drive = ctl.drive
    st = drive.state if drive is not None else None
    if st is None or _standstill(drive, st):
        return
    log.warning("%s with no print streaming, the drive turns at %.3f rps (state %s): quick stop", why,
                st.velocity_rps, st.state)
    ctl._publish("drive", event="stopped_on_connect",
                 message=f"{why}: the drive turned at {st.velocity_rps:.3f} rps with no print streaming: stopped")
    if not await ctl.stopguard.until_stopped(f"{why}: the drive turned with no print streaming", 5.0):
        return
    log.info("the drive is at standstill after the quick stop on connect")


def resume_refusal(ctl) -> str | None:
    """Why a resume cannot start on the drive now (None: it can)."""
    drive = ctl.drive
    if drive is None or not drive.connected:
        return "the drive is not connected; wait for the link to come back (the host reconnects by itself)"
    st = drive.state
    if st is not None and st.fault:
        return (f"the drive is in fault ({st.state}); fix the cause, then reset the fault "
                f"(POST /api/printer/reset) and resume")
    if ctl.stopguard.active:
        return f"the arm's standstill is not confirmed yet ({ctl.stopguard.why}); wait for it"
    return None


async def before_resume(ctl, last: int) -> int:
    """Before a job paused by the drive continues after ``last``: a fresh reading of the drive, checked
    against the last fired line and the journal; StopPrint (``interrupted``) where they disagree."""
    from .heal import position_disagrees
    seg = ctl._seg
    cause = getattr(seg, "pause_cause", None)
    if cause not in DRIVE_CAUSES:
        return last
    try:
        st = await asyncio.wait_for(ctl.drive.next_sample(), 5.0)
    except Exception as e:
        raise StopPrint(f"the job was paused by the drive ({cause}) and the drive gives no reading now "
                        f"({type(e).__name__}: {e}): check the drive, then start the job again (it continues from line "
                        f"{last + 1})", state="interrupted") from e
    journal = ctl.store.journal_read(ctl.job_id)
    why = position_disagrees(st, last, journal, ctl.machine.lines_per_rev, int(ctl.cfg.sync_tolerance_lines))
    if why is not None:
        raise StopPrint(f"the job was paused by the drive ({cause}); the drive's position and the journal disagree: "
                        f"{why}; home the machine, then start the job again", state="interrupted")
    log.info("job %s: resuming after a drive pause (%s): the arm (turn %.4f) and the journal (%s) agree with "
             "the last fired line %d", ctl.job_id, cause, st.turns, journal, last)
    return last


async def not_started(ctl, start_line: int, e: Exception, ready) -> tuple:
    """A resume whose drive start failed (the drive dropped again): the job stays paused after
    ``start_line - 1`` with the reason, the arm stopped; the resume that asked answers with the reason."""
    from .base import PrintError
    last = start_line - 1
    from .bounded import StepTimeout, settle_link
    if isinstance(e, StepTimeout):      # a frame nobody acknowledges must not hold up the next resume's frames
        await settle_link(ctl.link)
    await ctl.stopguard.until_stopped(f"the resume at line {start_line} failed", 5.0)
    msg = (f"paused after line {last}: cannot start printing at line {start_line}: {type(e).__name__}: {e}; "
           f"resume when the machine is back")
    log.warning("job %s: %s", ctl.job_id, msg)
    ctl._job_state("paused", msg, last_line=last)
    await ctl.storeguard.settle(ctl.storeguard.REPORT_WAIT_S)      # stored before the resume answers
    ctl._arm_resume()
    ctl._set_state("paused", msg)
    if ready is not None and not ready.done():
        ready.set_exception(PrintError(msg))
    return "paused", last
