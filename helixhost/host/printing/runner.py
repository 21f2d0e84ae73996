"""One segment of printing, the controller's per-segment runner (configure, tile, pre-fill, ramp, stream, drain).

A segment is a new job, or a resume from the line after the last one fired (the sequence around it, pauses,
resumes, aborts, exclusions and recovery, is :class:`.controller.PrintController`'s):

1. codec 2: the driver must hold the machine's drop tile (:class:`.tiles.TileManager`; skipped when it does);
2. the drive is fault-reset and enabled; the arm is put :attr:`SegmentRunner.START_LEAD_S` of its
   acceleration before the first line (backing up over lines already fired never fires them again);
3. the driver is configured for ``start_line .. last_line`` (flushing it), while the workers slice: the
   pipeline is seeked first;
4. pre-fill: the driver's ``prefill_lines`` sent and the pipeline's lookahead ready;
5. ramp: the arm to print speed; a sender task streams the blocks as credit allows, the monitor checks sync,
   adapts the speed, journals and publishes progress, and takes a pause (STOP_AT and the arm's stop, each
   with a deadline, :mod:`.bounded`) or an interruption (the driver's last fired line, paused);
6. at the last line the arm stops ("done").

:class:`SegmentRunner` is a mixin of the controller (``self`` is the :class:`PrintController`): its state is
the controller's (``_pipe``, ``link``, ``drive``, ``_seg``, ``_totals``).
"""
from __future__ import annotations

import asyncio
import logging
import math
import time

import numpy as np

from ...motion.errors import DriveError
from ...wire.link import DriverLostError, LinkClosedError, LinkError, LinkTimeout
from ..pipeline import PipelineBroken
from .. import ledger
from . import bounded, drivestop
from .base import StopPrint as _Stop, block_range, wire_job_id
from .governor import production_rate
from .segment import Segment
from .tiles import choose_codec

log = logging.getLogger("helixhost.printer")


class SegmentRunner:
    """The per-segment part of :class:`.controller.PrintController` (see the module docstring)."""

    #: the arm starts this many seconds of its acceleration before the first line: the driver fires by the
    #: encoder, so lines fired while the arm still speeds up land where they belong (a full ramp before the
    #: first line, 2-3 s at 0.5 turns/s^2, plus moving the arm back over it, was most of a job's start)
    START_LEAD_S = 0.3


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

    def _print_rps(self) -> float:
        return self.machine.line_rate_hz / self.machine.lines_per_rev

    def _lead_turns(self) -> float:
        """How far before the first line the arm starts (:attr:`START_LEAD_S` of its acceleration)."""
        a = self.cfg.accel_rps2
        return 0.5 * a * self.START_LEAD_S ** 2 + 1.0 / self.machine.lines_per_rev

    async def _segment(self, start_line: int, new_job: bool, ready: asyncio.Future | None):
        """Print from ``start_line`` until the job's end ("done", report) or a pause ("paused", last fired)."""
        info, L, drive, link = self.info, self.machine.lines_per_rev, self.drive, self.link
        self._totals["segments"] += 1
        rps = self._print_rps()
        self.speed_factor = 1.0
        self._pipe.seek(start_line)      # the workers slice while the drive and the driver get ready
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
            target = start_line / L - self._lead_turns()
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
        ls = self._link_status()
        if self._totals["underruns_at_start"] is None:
            self._totals["underruns_at_start"] = int(ls.get("underruns", 0) or 0)
            self._totals["retransmits_at_start"] = int(self._link_stats().get("retransmits", 0) or 0)
        seg = self._seg = Segment(start_line=start_line, rev_n=start_line // L)
        self._stop_reason = None
        sender = asyncio.get_running_loop().create_task(self._sender(seg), name="print-sender")
        try:
            # pre-fill: until prefill_lines are sent (or the driver refuses more, or everything is sent) and the
            # pipeline's lookahead is full: the workers slice it while the drive and the driver get ready, and
            # the arm starts with the most cushion (at a time scale the host does not know yet: a starved host
            # must have time to slow the arm; test_printer_hil's starved test underran at 2 of 3 revolutions)
            prefill = min(self.cfg.prefill_lines, info.last_line + 1 - start_line)
            t_end = time.monotonic() + 60
            while True:
                if sender.done():
                    sender.result()
                    break
                blocked = seg.sender_blocked_since and time.monotonic() - seg.sender_blocked_since > 0.2
                if (seg.sent_to - start_line >= prefill or blocked) and self._pipe.full_and_ready():
                    break     # the driver holds its pre-fill (or its buffer is full) and the lookahead is ready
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
        dist = st.turns - target_turns           # brake within half of it (a short back-up is short)
        speed = max(0.01, min(self._print_rps(), drive.map.max_speed_rps * 0.5,
                              math.sqrt(self.cfg.accel_rps2 * dist)))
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
            ledger.feed_for(self.store).add(self.job_id, rev)        # its drops, for the journal's ledger (issue 23)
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
                try:
                    await bounded.step(drive.stop(self.cfg.accel_rps2),
                                       bounded.standstill_s(abs(st.velocity_rps) if st else 0.0, self.cfg.accel_rps2),
                                       "the drive's standstill after the last line")
                except (bounded.StepTimeout, DriveError) as e:      # the print is done; the arm must still stop
                    log.warning("job %s: %s: quick stop", self.job_id, e)
                    self.stopguard.start(f"after the last line: {e}")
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
                if seg.t_pause is not None and now - seg.t_pause > bounded.PAUSE_S:
                    raise _Stop(f"pausing: the arm's standstill ({drive.map.standstill_rps} turns/s) did not show "
                                f"within {bounded.PAUSE_S:g} s", state="paused", cause="pause_step")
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
        seg.t_pause = time.monotonic()
        self._set_state("pausing", f"pausing at line {stop}")
        # both at once, each with a deadline (.bounded): a STOP_AT never acknowledged must not keep the arm
        # printing, and a passed deadline pauses at the driver's last fired line, naming the step that hung
        res = await asyncio.gather(
            bounded.step(self.link.stop_at(stop), bounded.STOP_AT_S,
                         f"the inkjet driver's acknowledgement of STOP_AT line {stop}"),
            bounded.step(self.drive.stop(self.cfg.accel_rps2), bounded.standstill_s(v, self.cfg.accel_rps2),
                         "the drive's standstill after the pause's stop"), return_exceptions=True)
        for e in res:
            if isinstance(e, bounded.StepTimeout):
                raise _Stop(f"pausing: {e}", state="paused", cause="pause_step")
        for e in res:
            if isinstance(e, BaseException):
                raise e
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

    def _arm_resume(self) -> None:
        """Ready to take a resume(): called just before the job task says "paused". Until then resume()
        answered "nothing to resume: the printer is paused" to a caller that resumed as soon as pause() came
        back (the segment was still cancelling its sender: tests/test_printer_hil.py's pause-resume and
        the prefill race saw it). A resume already taken (done, not yet consumed) is kept."""
        if self._resume_fut is None:
            self._resume_fut = asyncio.get_running_loop().create_future()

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
        self._arm_resume()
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
