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

A driver reboot (PROTOCOL.md 3, Reboot: buffer, tile and job lost) is seen by the sequence reset (link event
``desync``), its ``uptime_ms`` going back, or its reporting no job while lines of the job fired. The driver's
last report of the job is kept at every link event (:meth:`AutoResumer.on_link_event`, never per line), as a
rebooted driver reports nothing of it any more. Before the job resumes (or at once, if the machine comes back
while the job is paused: a power cycle) the host shakes hands again, checks the drive's position against the
last fired line and the journal (a disagreement: the job is ``interrupted`` with the reason), uploads the tile
again and continues from that line + 1; each a ``driver_reboot`` event in the job's history. It resumes by
itself only when what fired is known exactly (the driver's reset notice, or it was not firing); else the
pause names the lines that may have fired unreported and waits for the operator.

Nothing here runs while printing: a task exists only while a job waits to be resumed or healed.
"""
from __future__ import annotations

import asyncio
import logging
import math
import time
from ...aiotasks import stop_tasks

from ... import wire as P
from .base import PrintError, StopPrint, as_dict, wire_job_id

log = logging.getLogger("helixhost.printer")

#: StopPrint causes after which a job may resume by itself (link events by their type, "quiet": the
#: controller heard no driver report, "underrun": the driver's buffer ran dry)
RESUMABLE_CAUSES = ("host_lost", "driver_lost", "quiet", "underrun", "desync",
                    "drive_link")          # the drive's Modbus link dropped, the drive unfaulted (.drivestop)
#: the store's event kind of an automatic resume (the per-job count is read back from these)
EVENT_KIND = "auto_resume"
#: the store's event kind of a driver reboot seen while a job was in hand
REBOOT_KIND = "driver_reboot"
#: link events at which the driver's latest report is kept as the witness of what it fired (the report
#: before a loss or a reboot: a rebooted driver reports nothing of the job any more)
WITNESS_EVENTS = ("port_error", "driver_lost", "host_lost", "desync", "underrun", "reconnected")
UPTIME_WRAP_MARGIN_MS = 60_000


def position_disagrees(st, last: int, journal: int | None, lines_per_rev: int, tol: int) -> str | None:
    """The drive's reading ``st`` against the last fired line and the journal before a resume: None when they
    agree, else why not (a fault, the arm behind the last fired line beyond ``tol``, the journal ahead)."""
    arm = math.floor(st.turns * lines_per_rev)
    if st.fault:
        return f"the drive reports a fault (state {st.state})"
    if arm < last - tol:
        return (f"the arm is at line {arm} (turn {st.turns:.4f}), behind the last fired line {last} by "
                f"{last - arm} lines (tolerance {tol}): the drive lost its position too (power cycled?)")
    if journal is not None and last < journal:
        return f"the last fired line {last} is before the journal's {journal}"
    return None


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
        # driver reboot (PROTOCOL.md 3, Reboot): the last report of the job in hand before a loss, and whether
        # the driver was seen to reboot since
        # {"job_id", "last_fired", "uptime_ms", "flags", "state", "buffered_end", "t"[, "healed"]}
        self.witness: dict | None = None
        self.reboot_seen: str | None = None          # how the reboot was seen (None: not seen)
        self.reboots_seen = 0
        self._heal_task: asyncio.Task | None = None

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
        self.resume_wanted = False           # a new pause: a resume asked for before it is moot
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
        h, self._heal_task = self._heal_task, None
        await stop_tasks(h, t)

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

    # ---------------------------------------------------------------- driver reboot
    def on_link_event(self, kind: str) -> None:
        """Every inkjet link event (the controller's listener; never per line). Keeps the driver's report of
        the job in hand as the witness, before a rebooted driver's first report replaces it."""
        ctl = self.ctl
        if ctl.job_id is None or ctl.link is None:
            return
        ls = as_dict(ctl.link.status)
        wid = wire_job_id(ctl.job_id)
        if kind == "desync":
            self._saw_reboot("the driver's sequence numbers restarted (desync)")
        if kind in ("desync", "driver_back") and ctl.state == "paused":
            self._maybe_heal_paused()
        if kind in WITNESS_EVENTS and ls.get("job_id") == wid:
            lf = ls.get("last_fired")
            w = self.witness
            if isinstance(lf, int) and lf >= 0 and (w is None or w["job_id"] != wid or lf >= w["last_fired"]):
                self.witness = {"job_id": wid, "last_fired": int(lf), "uptime_ms": ls.get("uptime_ms"),
                                "flags": int(ls.get("flags") or 0), "state": ls.get("state"),
                                "buffered_end": ls.get("buffered_end"), "t": time.monotonic()}

    def _saw_reboot(self, how: str) -> None:
        if self.reboot_seen is None:
            self.reboot_seen = how
            self.reboots_seen += 1
            log.warning("inkjet driver rebooted while job %s was in hand: %s", self.ctl.job_id, how)

    def driver_rebooted(self) -> str | None:
        """How the driver was seen to reboot since the job's last report (None: it did not): the desync event,
        its uptime lower than the witness's, or it reports no job (job 0, nothing fired) while the job's lines
        fired."""
        ctl = self.ctl
        if ctl.job_id is None or ctl.link is None:
            return self.reboot_seen
        ls = as_dict(ctl.link.status)
        w = self.witness
        up = ls.get("uptime_ms")
        if w is not None and isinstance(up, int) and isinstance(w.get("uptime_ms"), int) and \
                up < w["uptime_ms"] < 2 ** 32 - UPTIME_WRAP_MARGIN_MS:
            self._saw_reboot(f"its uptime went back from {w['uptime_ms']} ms to {up} ms")
        elif ls and ls.get("job_id") in (0, None) and not (w is not None and w.get("healed")) and \
                (w is not None or ctl.store.journal_read(ctl.job_id) is not None):
            self._saw_reboot("it reports no job any more (job 0) though lines of this job fired")
        return self.reboot_seen

    def last_fired(self, reported: int | None) -> int | None:
        """What fired of the job in hand: the driver's report while it holds the job, else (it rebooted) the
        last report before the reboot (the witness), never less than the journal."""
        ctl = self.ctl
        if ctl.job_id is None:
            return reported
        wid = wire_job_id(ctl.job_id)
        held = as_dict(ctl.link.status).get("job_id") == wid if ctl.link is not None else False
        if held and reported is not None:
            return reported
        cands = [v for v in (reported if held else None,
                             self.witness["last_fired"] if self.witness and self.witness["job_id"] == wid else None,
                             ctl.store.journal_read(ctl.job_id)) if v is not None]
        return max(cands) if cands else reported

    def reboot_uncertain(self) -> str | None:
        """After a driver reboot: None when its last report says exactly what fired (a reset notice, or it was
        not firing then), else which lines may have fired unreported (a power cut while firing)."""
        if self.driver_rebooted() is None:
            return None
        ctl, w = self.ctl, self.witness
        if w is None or ctl.job_id is None or w["job_id"] != wire_job_id(ctl.job_id):
            j = ctl.store.journal_read(ctl.job_id) if ctl.job_id is not None else None
            return f"rebooted and none of its reports before it was kept: lines after the journal's {j} may have fired"
        if w.get("flags", 0) & P.Status.FLAG_RESET or w.get("state") != "ACTIVE":
            return None
        st = ctl.drive.state if ctl.drive is not None else None
        arm = math.floor(st.turns * ctl.machine.lines_per_rev) if st is not None else None
        be = w.get("buffered_end")
        his = [v for v in (arm, int(be) - 1 if isinstance(be, int) else None) if v is not None]
        lo, hi = w["last_fired"] + 1, (min(his) if his else None)
        if hi is not None and hi < lo:
            return None
        return (f"rebooted while firing, without a last report: lines {lo}..{hi if hi is not None else '?'} may "
                f"have fired after its last report (line {lo - 1})")

    async def before_resume(self, last: int) -> int:
        """Before a segment resumes after ``last`` (the job's last fired line): after a driver reboot not healed
        yet (:meth:`_heal_reboot`), heal it now. Returns the line after which to resume; raises StopPrint
        (state ``interrupted``, with the reason) where resuming is not safe."""
        how = self.driver_rebooted()
        if how is None:
            return last
        return await self._heal_reboot(last, how, resuming=True)

    def _maybe_heal_paused(self) -> None:
        """The machine came back while a job is paused: if the driver rebooted (a power cycle), heal it now, so
        the job waits for its resume with the tile on the driver and the position checked."""
        ctl = self.ctl
        if ctl.state != "paused" or ctl.job_id is None or (self._heal_task and not self._heal_task.done()):
            return
        if self.driver_rebooted() is None:
            return
        self._heal_task = asyncio.get_running_loop().create_task(self._heal_paused(ctl.job_id), name="heal-paused")

    # ---------------------------------------------------------------- a resume during the heal (chaos s12d seed 20)
    #: how long an operator's resume waits for a heal under way before it is answered "retry in a moment"
    #: (well inside the API's server.control_timeout_s, 30 s by default)
    HEAL_WAIT_S = 10.0
    resume_wanted = False            # an operator asked to resume while the heal ran: it resumes once it ends
    _heal_waiters = 0

    def healing(self) -> bool:
        h = self._heal_task
        return h is not None and not h.done() and h is not asyncio.current_task()

    async def resume_gate(self) -> None:
        """Called by ``PrintController.resume`` before anything else: while the reboot heal runs (handshake,
        position check, tile re-upload) the resume waits for it, up to :attr:`HEAL_WAIT_S`; still running then,
        PrintError saying "retry in a moment", and the job resumes by itself once the heal ends (the operator
        asked for it). Never a resume refused because the heal shows a state the resume does not expect."""
        if not self.healing():
            return
        h = self._heal_task
        self._heal_waiters += 1
        try:
            await asyncio.wait({h}, timeout=self.HEAL_WAIT_S)
        finally:
            self._heal_waiters -= 1
        if not h.done():
            self.resume_wanted = True
            ts = self.ctl.tiles.status
            sent = (f" ({ts['sent_bytes'] / max(1, ts['bytes']):.0%} of the drop tile sent)"
                    if ts.get("state") == "uploading" else "")
            raise PrintError(f"the inkjet driver rebooted and is being healed (handshake, position check, drop tile "
                             f"re-upload{sent}): retry in a moment; the job resumes by itself once the heal ends")

    async def _resume_if_asked(self, job_id) -> None:
        """After a heal while paused: the resume an operator asked for during it (:meth:`resume_gate`)."""
        if not self.resume_wanted or self._heal_waiters:     # a resume still waiting goes on by itself
            self.resume_wanted = False
            return
        self.resume_wanted = False
        ctl = self.ctl
        log.info("job %s: healed after the driver's reboot: the resume the operator asked for during the heal", job_id)
        try:
            await ctl.resume()
        except PrintError as e:
            msg = f"paused after line {self.last_fired(None)}: the resume asked for during the heal failed: {e}"
            log.warning("job %s: %s", job_id, msg)
            if ctl.state == "paused" and ctl.job_id == job_id:
                ctl._job_state("paused", msg)
                ctl._set_state("paused", msg)

    async def _heal_paused(self, job_id) -> None:
        ctl = self.ctl
        t_end = time.monotonic() + 60.0
        try:
            while not (ctl.link is not None and ctl.link.connected and ctl.drive is not None and ctl.drive.connected):
                await asyncio.sleep(0.2)
                if ctl.state != "paused" or ctl.job_id != job_id or time.monotonic() > t_end:
                    return                  # resumed, aborted, or still down: the resume checks it then
            how = self.driver_rebooted()
            if how is None:
                return
            last = self.last_fired(None)
            last = (ctl.info.first_line - 1) if last is None and ctl.info is not None else last
            try:
                note = await self._heal_reboot(last, how, resuming=False)
            except StopPrint as stop:
                self.resume_wanted = False
                ctl._request_stop(stop)     # the job task's pause wait ends the job with the reason
                return
            if ctl.state == "paused" and ctl.job_id == job_id:
                msg = f"paused after line {last}: {self.last}; resume to continue"
                ctl._job_state("paused", msg)
                ctl._set_state("paused", msg)
                await self._resume_if_asked(job_id)
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("healing job %s after the driver's reboot", job_id)

    async def _heal_reboot(self, last: int, how: str, resuming: bool) -> int:
        """The driver rebooted (``how``) while the job was in hand, paused after ``last``: shake hands again
        (limits, sequence, TILE_STATUS afresh), then check the drive's position against the last fired line
        and the journal; a disagreement raises StopPrint (state ``interrupted``) with the reason. While paused
        (not ``resuming``) the tile is uploaded again at once, else by the resuming segment."""
        ctl = self.ctl
        jid, L, tol = ctl.job_id, ctl.machine.lines_per_rev, int(ctl.cfg.sync_tolerance_lines)
        w = self.last_fired(None)
        if w is not None and w > last:
            last = w
        msg = f"the inkjet driver rebooted ({how}): it lost its buffer, its drop tile and the job"
        doubt = self.reboot_uncertain()
        if doubt is not None:
            msg += f"; it {doubt}, they may print twice"
        try:
            await ctl.link.hello(5.0)
            t_end = time.monotonic() + 1.0           # its TILE_STATUS follows the HELLO_REPLY
            while ctl.codec == 2 and (ctl.link.tile or {}).get("tile_state") == "READY" and time.monotonic() < t_end:
                await asyncio.sleep(0.05)
        except Exception as e:
            raise StopPrint(f"{msg}; and the handshake after it failed: {type(e).__name__}: {e}; check the driver, "
                            f"then start the job again (it continues from line {last + 1})", state="interrupted") from e
        if (ctl.link.tile or {}).get("tile_state") != "READY":
            ctl.tiles.status.update(state="none", message="the driver lost the drop tile in its reboot")
        drive = ctl.drive
        try:
            st = await asyncio.wait_for(drive.next_sample(), 5.0)      # a reading of now, not of before
        except Exception as e:
            raise StopPrint(f"{msg}; and the drive gives no reading ({type(e).__name__}: {e}): check the drive, then "
                            f"start the job again", state="interrupted") from e
        journal = ctl.store.journal_read(jid)
        arm = math.floor(st.turns * L)
        why = position_disagrees(st, last, journal, L, tol)
        if why is not None:
            ctl.store.add_event(jid, REBOOT_KIND, f"{msg}; not resumed: {why}")
            self.reboot_seen = None
            raise StopPrint(f"{msg}; the drive's position and the journal disagree: {why}; home the machine, "
                            f"then start the job again", state="interrupted")
        tile = "the tile is uploaded again"
        if not resuming and ctl.codec == 2:
            try:      # the job stays "paused" meanwhile (not "starting"): a resume waits for it (.resume_gate)
                if ctl.state == "paused":
                    ctl._set_state("paused", f"paused after line {last}: {msg}; re-uploading the drop tile "
                                             f"(a resume waits for it)")
                _tid, upload_s = await ctl.tiles.ensure(ctl.link, jid, background=True)
                if upload_s is not None:
                    ctl._totals["tile_upload_s"] = round(ctl._totals["tile_upload_s"] + upload_s, 3)
                    ctl._totals["tile_uploaded"] = True
                tile = "the tile was uploaded again"
            except Exception as e:                   # the resuming segment tries again
                tile = f"the tile upload failed ({e}): it is tried again at the resume"
        note = (f"{msg}; shook hands again, the drive (line {arm}) and the journal ({journal}) agree: "
                f"{'resuming' if resuming else 'it resumes'} from line {last + 1}, {tile}")
        ctl.store.add_event(jid, REBOOT_KIND, note)
        ctl._publish(REBOOT_KIND, message=note, last_fired=last, boot=how)
        log.warning("job %s: %s", jid, note)
        self.last = note
        self.reboot_seen = None
        # healed for this boot: what fired is settled (the driver holds no job until the resume configures it)
        self.witness = {"job_id": wire_job_id(jid), "last_fired": int(last), "flags": P.Status.FLAG_RESET,
                        "uptime_ms": as_dict(ctl.link.status).get("uptime_ms"), "state": None, "buffered_end": None,
                        "t": time.monotonic(), "healed": True}
        return last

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
        if ls.get("job_id") != wire_job_id(job_id) and not (ls.get("job_id") in (0, None) and self.driver_rebooted()):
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
                    if why != why_not and (why.startswith("the inkjet driver no longer holds")
                                           or why == "the drive reports a fault"):     # not transient (.drivestop)
                        self.last = f"job {job_id}: not resuming by itself: {why}; the operator decides"
                        ctl._publish(EVENT_KIND, state="refused", used=n, max=self.max, message=self.last)
                        log.warning("%s", self.last)
                        return
                    why_not = why
                    self.healthy_since = None
                    continue
                if self.healthy_since is None:
                    self.healthy_since = now
                if now - self.healthy_since < self.after_s or ctl._resume_fut is None or ctl._resume_fut.done() \
                        or (self._heal_task is not None and not self._heal_task.done()):
                    continue
                break
            doubt = self.reboot_uncertain()
            if doubt is not None:               # the operator decides: reprint (maybe twice) or abort
                self.last = (f"job {job_id}: not resuming by itself: the inkjet driver {doubt}; a resume "
                             f"continues from line {last + 1} and may print those lines twice: resume, or abort")
                log.warning("%s", self.last)
                ctl._publish(EVENT_KIND, state="refused", used=n, max=self.max, message=self.last)
                msg = f"paused after line {last}: {self.last}"
                ctl._job_state("paused", msg)
                ctl._set_state("paused", msg)
                return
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
