"""Stopping a print: abort, emergency stop, reset, the machine's hard stop, and how a stopped job lands in the
store. Every step has a deadline (:mod:`.bounded`): a print task that does not wind down is cancelled and the
job aborted with the await it hung on named. A mixin of :class:`.controller.PrintController`.
"""
from __future__ import annotations

import asyncio
import logging

from . import bounded
from .base import PrintError, StopPrint as _Stop

log = logging.getLogger("helixhost.printer")


class Stopping:
    """Abort, emergency stop, reset and the hard stop of :class:`.controller.PrintController`."""

    async def _wait_print_task(self, timeout_s: float = bounded.WIND_DOWN_S) -> None:
        """Let the print task wind down after a stop (its own errors are reported by the task). A deadline: a task
        still running after ``timeout_s`` is cancelled and the job lands ``aborted``, the step it hung on named."""
        task = self._task
        if task is None:
            return
        try:
            await asyncio.wait_for(asyncio.shield(task), timeout_s)
            return
        except asyncio.TimeoutError:
            pass
        except Exception:
            return   # the task reports its own failure (state, event, log)
        hung = bounded.where(task)
        why = str(self._stop_reason or "stopped")
        msg = f"{why}; the print task hung in {hung} for {timeout_s:g} s after the stop and was cancelled"
        log.error("job %s: %s", self.job_id, msg)
        task.cancel()
        await asyncio.wait({task}, timeout=5.0)
        self._job_state("aborted", msg, report=self._report())
        await self.storeguard.settle(self.storeguard.REPORT_WAIT_S)
        self._set_state("idle", f"job {self.job_id} aborted: {msg}")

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
