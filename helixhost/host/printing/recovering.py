"""Recovery after a restart: a job the daemon left printing/paused is checked against the driver and the drive
(the decision: :func:`.recovery.decide`) and resumed, or interrupted with the reason. A mixin of
:class:`.controller.PrintController`.
"""
from __future__ import annotations

import asyncio
import logging

from . import recovery
from .base import PrintError, wire_job_id

log = logging.getLogger("helixhost.printer")


class Recovering:
    """The recovery of :class:`.controller.PrintController`."""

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
