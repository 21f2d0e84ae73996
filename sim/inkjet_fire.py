"""The simulated inkjet driver's line buffer and firing (PROTOCOL.md 5 and 6): LINES into the buffer within
its credits, and every buffered line fired exactly once when the encoder crosses it moving forward.

* Line buffer: ``buffer_lines`` lines and ``buffer_bytes`` bytes of compressed line data (the credits the
  status reports); a block after a gap, past the job's last line, or beyond the free credits is refused
  (OUT_OF_RANGE, OVERRUN), lines already buffered are dropped from a block (a retransmission).
* Firing: ``A = floor(turns * L)``; every buffered line crossed since the last poll moving forward fires (in
  numpy batches), exactly once, into the board's :class:`~helixsim.inkjet_record.FiringRecord`. A crossing of
  the next job line while it is not buffered is an UNDERRUN (fault latched; nothing fires until CONFIGURE).

:class:`LineBufferMixin` works on the board's job state (``job``, ``state``, ``next_line``, ...), which the
session part of :class:`helixsim.inkjet.InkjetSim` sets on CONFIGURE, STOP_AT and ABORT.
"""
from __future__ import annotations

import logging
import math

from helixhost import wire as P

log = logging.getLogger("helixsim.inkjet")


class LineBufferMixin:
    """The buffer and the firing of :class:`helixsim.inkjet.InkjetSim` (see the module docstring)."""

    def _flush(self):
        self._segs.clear()
        self._buf_lines = self._buf_bytes = 0
        if self.next_line != P.NO_LINE:
            self.buffered_end = self.next_line

    def _lines(self, b: P.LineBlock):
        job = self.job
        if job is None or self.state in (P.State.ABORTED, P.State.IDLE):
            self._error(P.ErrorCode.NO_JOB, b, f"LINES {b.first_line}..{b.last_line} with no job configured")
            return
        try:
            if b.codec == P.CODEC_TILE and job.codec != P.CODEC_TILE:
                raise P.ProtocolError(f"line block at line {b.first_line} is codec 2, the job was configured for "
                                      f"codec {job.codec} (CONFIGURE with codec 2 and the tile id)")
            if b.codec == P.CODEC_TILE and "codec2" in self.breaks:
                raise P.ProtocolError("codec 2 broken by --break codec2")
            lv = P.decode_block(b.payload, job.nozzles, job.bits_per_pixel,
                                self.tiles.tile if job.codec == P.CODEC_TILE else None)
        except P.ProtocolError as e:
            if "bad_block" in self.breaks:
                return
            self.faults |= P.Fault.BAD_DATA
            self._error(P.ErrorCode.BAD_BLOCK, b, str(e))
            return
        if b.first_line > self.buffered_end:
            self.faults |= P.Fault.BAD_DATA
            self._error(P.ErrorCode.OUT_OF_RANGE, b, f"block starts at line {b.first_line}, after a gap: "
                                                     f"lines from {self.buffered_end} are not buffered")
            return
        if b.last_line > job.last_line:
            self.faults |= P.Fault.BAD_DATA
            self._error(P.ErrorCode.OUT_OF_RANGE, b, f"block ends at line {b.last_line}, after the job's "
                                                     f"last line {job.last_line}")
            return
        skip = self.buffered_end - b.first_line
        if skip >= b.count:
            return                                  # all lines already buffered or fired: a duplicate
        lv = lv[skip:]
        if lv.shape[0] > self.buffer_lines - self._buf_lines or b.nbytes > self.buffer_bytes - self._buf_bytes:
            self.faults |= P.Fault.OVERRUN
            self._error(P.ErrorCode.OVERRUN, b, f"block of {lv.shape[0]} lines / {b.nbytes} bytes does not fit "
                                                f"the free {self.buffer_lines - self._buf_lines} lines / "
                                                f"{self.buffer_bytes - self._buf_bytes} bytes")
            return
        charge = b.nbytes
        if skip > 0 and "credits" in self.breaks:
            charge = b.nbytes * lv.shape[0] // b.count
        self._segs.append([self.buffered_end, lv, charge])
        self._buf_lines += lv.shape[0]
        self._buf_bytes += charge
        self.buffered_end += lv.shape[0]

    def _fire(self, now_s: float):
        job = self.job
        if job is None:
            return
        A = math.floor(self.encoder.turns_at(now_s) * job.lines_per_rev)
        prev = self.enc_line
        self.enc_line = A
        if A <= prev or self.state != P.State.ACTIVE:
            return
        lo, hi = prev + 1, A
        nl = self.next_line
        if not (lo <= nl <= hi):
            return                                  # the head line was not crossed (behind us, or ahead)
        limit = min(hi, self.stop_line, job.last_line - ("firing" in self.breaks))
        upto = min(limit, self.buffered_end - 1)
        if upto >= nl:
            self._emit(nl, upto)
            # credits grew a lot since the last report: tell the host now (fewer credit stalls)
            if self._buf_lines <= self._rep_lines - self.buffer_lines // 8 or \
                    self._buf_bytes <= self._rep_bytes - self.buffer_bytes // 8:
                self._tx_pending_status = True
        if self.next_line > job.last_line:
            self.state = P.State.DONE
            self.rec.finish(job)
        elif self.next_line > self.stop_line:
            self.state = P.State.STOPPED
        elif upto < limit:
            self.state = P.State.UNDERRUN
            self.faults |= P.Fault.UNDERRUN
            self.underruns += 1
            log.warning("underrun: line %d due, buffered up to %d", self.buffered_end, self.buffered_end - 1)
        self._tx_pending_status = self._tx_pending_status or self.state != P.State.ACTIVE

    def _emit(self, a: int, b: int):
        """Fire lines a..b (all buffered, a == next_line): pop them off the buffer, record them."""
        while a <= b:
            seg = self._segs[0]
            first, lv, nbytes = seg
            take = min(b, first + lv.shape[0] - 1) - a + 1
            part = lv[:take]
            self.rec.record(self.job, a, part)
            if take == lv.shape[0]:
                self._segs.popleft()
                self._buf_bytes -= nbytes
            else:
                seg[0] = first + take
                seg[1] = lv[take:]
            self._buf_lines -= take
            self.lines_fired += take
            a += take
        self.last_fired = b
        self.next_line = b + 1
