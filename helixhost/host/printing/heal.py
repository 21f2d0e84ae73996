"""Self-healing where it is safe: a job paused by a transient link loss resumes by itself.

A print interrupted because the inkjet link went quiet (the driver's reports stopped, the driver said it
lost the host, the link lost the driver) or because the driver's buffer ran dry (an underrun: the host fell
behind) is paused exactly as an operator's pause leaves it: the arm quick-stopped, the driver's last fired
line journalled. Resuming it is what the operator would do once the cable is back, so
:class:`AutoResumer` does it for them, within bounds (``print.auto_resume_after_s``,
``print.auto_resume_max``):

- only for those causes (:data:`RESUMABLE_CAUSES`); an operator's pause, a drive fault, a desync or
  anything else waits for the operator;
- only once the link has been healthy for ``auto_resume_after_s`` without a break: connected, the driver
  reporting (its ``uptime_ms`` advancing), still holding this job (a driver that forgot the job rebooted:
  not this module's case), and the drive connected and not in fault;
- at most ``auto_resume_max`` times per job, counted from the job's history in the store (``auto_resume``
  events), so a daemon restart does not reset the count; the next loss after that waits for the operator
  with a message saying so.

Every automatic resume is an ``auto_resume`` event in the job's history, a controller event of that type,
and is shown in ``status()["auto_resume"]`` (the dashboard's status card). The resume itself is
:meth:`PrintController.resume`: the same path as the operator's, from the driver's last fired line + 1.
Nothing here runs while printing: a task exists only while a job waits to be resumed.
"""
from __future__ import annotations

import asyncio
import logging
import time

from .base import PrintError, as_dict, wire_job_id

log = logging.getLogger("helixhost.printer")

#: StopPrint causes after which a job may resume by itself (link events by their type, "quiet": the
#: controller heard no driver report, "underrun": the driver's buffer ran dry)
RESUMABLE_CAUSES = ("host_lost", "driver_lost", "quiet", "underrun")
#: the store's event kind of an automatic resume (the per-job count is read back from these)
EVENT_KIND = "auto_resume"


class AutoResumer:
    """The automatic resume of ``ctl`` (a :class:`~.controller.PrintController`)."""

    POLL_S = 0.1                     # while waiting: how often the link's health is looked at
    REPORT_FRESH_S = 0.5             # a driver report older than this: the link is not healthy

    def __init__(self, ctl):
        self.ctl = ctl
        self.after_s = float(ctl.cfg.auto_resume_after_s)
        self.max = int(ctl.cfg.auto_resume_max)
        self._task: asyncio.Task | None = None
        self.waiting_since: float | None = None     # a resume is pending since (monotonic)
        self.healthy_since: float | None = None     # the link healthy without a break since
        self.last: str = ""                          # what it did last (the dashboard's line)
        self.resumes = 0                             # automatic resumes done by this daemon (all jobs)
        self._uptime = None
        self._t_uptime: float | None = None

    @property
    def enabled(self) -> bool:
        return self.after_s > 0 and self.max > 0

    # ---------------------------------------------------------------- controller hooks
    def used(self, job_id) -> int:
        """Automatic resumes of ``job_id`` so far (its history in the store)."""
        try:
            return sum(1 for e in self.ctl.store.events(job_id, limit=10_000) if e.get("kind") == EVENT_KIND)
        except Exception as e:               # the store is the witness; unreadable: do not resume
            log.warning("auto-resume: cannot read the history of job %s: %s", job_id, e)
            return self.max

    def paused(self, cause: str | None, last: int) -> str:
        """The job in hand was just paused after ``last`` for ``cause`` (None: by the operator). Starts the
        wait when it may resume by itself; returns what to add to the pause message ('' if nothing)."""
        self.cancel()
        ctl = self.ctl
        if cause is None or ctl.job_id is None:
            return ""
        if cause not in RESUMABLE_CAUSES:
            return ""
        if not self.enabled:
            return "; automatic resume is off (print.auto_resume_after_s / auto_resume_max): resume by hand"
        n = self.used(ctl.job_id)
        if n >= self.max:
            note = (f"; not resuming by itself: this job already resumed automatically {n} times "
                    f"(print.auto_resume_max {self.max}), so the operator decides: check the inkjet link, "
                    f"then resume")
            self.last = f"job {ctl.job_id}: automatic resumes used up ({n} of {self.max}); waiting for the operator"
            ctl._publish(EVENT_KIND, state="exhausted", used=n, max=self.max, message=self.last)
            return note
        self.waiting_since = time.monotonic()
        self.healthy_since = None
        self.last = (f"job {ctl.job_id}: resumes by itself after the link has been healthy for {self.after_s:g} s "
                     f"(automatic resume {n + 1} of {self.max})")
        ctl._publish(EVENT_KIND, state="waiting", used=n, max=self.max, after_s=self.after_s, message=self.last)
        self._task = asyncio.get_running_loop().create_task(self._wait_and_resume(ctl.job_id, n, last),
                                                            name="auto-resume")
        return (f"; it resumes by itself once the link has been healthy for {self.after_s:g} s "
                f"(automatic resume {n + 1} of {self.max})")

    def cancel(self) -> None:
        t, self._task = self._task, None
        self.waiting_since = self.healthy_since = None
        if t is not None and not t.done() and t is not asyncio.current_task():
            t.cancel()

    async def stop(self) -> None:
        t = self._task
        self.cancel()
        if t is not None:
            try:
                await t
            except (asyncio.CancelledError, Exception):
                pass

    def status(self) -> dict:
        now = time.monotonic()
        pending = self._task is not None and not self._task.done()
        resume_in = None
        if pending:
            resume_in = self.after_s if self.healthy_since is None else max(0.0, self.after_s - (now - self.healthy_since))
        ctl = self.ctl
        used = None
        if ctl.job_id is not None and ctl.state in ("paused", "printing", "pausing", "starting"):
            used = self._used_cached(ctl.job_id)
        return {"enabled": self.enabled, "after_s": self.after_s, "max": self.max, "used": used,
                "pending": pending, "link_healthy": self.healthy_since is not None if pending else None,
                "resume_in_s": None if resume_in is None else round(resume_in, 2), "resumes": self.resumes,
                "message": self.last}

    _cache: tuple = (None, 0, 0.0)

    def _used_cached(self, job_id) -> int:
        """``used`` for status() (polled at 2 Hz and more): read from the store at most once a second."""
        jid, n, t = self._cache
        now = time.monotonic()
        if jid != job_id or now - t > 1.0:
            n = self.used(job_id)
            self._cache = (job_id, n, now)
        return n

    # ---------------------------------------------------------------- the wait
    def _healthy(self, job_id, now: float) -> str | None:
        """None when the link and the drive are fit to print again, else what is wrong."""
        ctl = self.ctl
        link, drive = ctl.link, ctl.drive
        if link is None or not link.connected:
            return "the inkjet link is down"
        ls = as_dict(link.status)
        up = ls.get("uptime_ms")
        if up is None:
            return "no report from the inkjet driver yet"
        if up != self._uptime:
            self._uptime, self._t_uptime = up, now
        if self._t_uptime is None or now - self._t_uptime > self.REPORT_FRESH_S:
            return "the inkjet driver's reports stopped"
        if ls.get("job_id") != wire_job_id(job_id):
            return (f"the inkjet driver no longer holds this job (it reports job {ls.get('job_id')}): it was "
                    f"restarted or reconfigured")
        if drive is None or not drive.connected:
            return "the drive is not connected"
        st = drive.state
        if st is None or st.fault:
            return "the drive reports a fault" if st is not None else "no reading from the drive yet"
        return None

    async def _wait_and_resume(self, job_id, n: int, last: int) -> None:
        ctl = self.ctl
        self._uptime = self._t_uptime = None
        why_not = None
        try:
            while True:
                await asyncio.sleep(self.POLL_S)
                if ctl.job_id != job_id or ctl.state != "paused":
                    return                  # the operator resumed or aborted it, or it ended
                now = time.monotonic()
                why = self._healthy(job_id, now)
                if why is not None:
                    if why != why_not and why.startswith("the inkjet driver no longer holds"):
                        self.last = f"job {job_id}: not resuming by itself: {why}; the operator decides"
                        ctl._publish(EVENT_KIND, state="refused", used=n, max=self.max, message=self.last)
                        log.warning("%s", self.last)
                        return
                    why_not = why
                    self.healthy_since = None
                    continue
                if self.healthy_since is None:
                    self.healthy_since = now
                if now - self.healthy_since < self.after_s or ctl._resume_fut is None or ctl._resume_fut.done():
                    continue
                break
            msg = (f"resumed automatically after line {last} (automatic resume {n + 1} of {self.max}): the link "
                   f"was healthy for {now - self.healthy_since:.1f} s")
            ctl.store.add_event(job_id, EVENT_KIND, msg)         # recorded before it acts: counted even if it fails
            self._cache = (None, 0, 0.0)
            self.resumes += 1
            self.last = f"job {job_id}: {msg}"
            log.warning("job %s: %s", job_id, msg)
            ctl._publish(EVENT_KIND, state="resumed", used=n + 1, max=self.max, last_fired=last, message=msg)
            self._task = None            # this task is done waiting; a pause during the resume starts a new one
            self.waiting_since = self.healthy_since = None
            try:
                await ctl.resume()
            except PrintError as e:
                self.last = f"job {job_id}: the automatic resume failed: {e}"
                log.warning("%s", self.last)
                ctl._publish(EVENT_KIND, state="failed", used=n + 1, max=self.max, message=self.last)
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("auto-resume of job %s", job_id)
