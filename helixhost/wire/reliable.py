"""The inkjet link's reliability and flow control (PROTOCOL.md 3), apart from the port and the session.

:class:`SendWindow` is the host's half of the sequenced stream: it numbers frames, keeps at most
``window_frames`` frames / ``window_bytes`` bytes unacked, sends a LINES frame only when the driver's credits
(``Status.free_lines`` / ``free_bytes`` less what is unacked) leave room for it, takes acks, and retransmits:

* on a NAK status (the driver's duplicate ack after a gap, or after a heartbeat whose header ack = our next
  seq shows it lost the last frame: tail-loss probe), when the driver reports a damaged frame, or when the
  retransmission timer expires (RFC 6298: restarted on every ack of new data, RTO from RTT samples without
  queueing and wire time, Karn's rule, exponential backoff, floor ``rto_min_s``).
* A NAK or a damaged-frame report retransmits again only once the last retransmission has had its own wire
  time to arrive (plus half an RTT): the NAKs that come sooner answer copies sent before it, still on their way,
  not a new loss. While the same frame stays lost (the ack does not move) each further one waits twice as long
  as the last, up to ``rto_max_s``. Unpaced, a frame lost for good (a STOP_AT nobody acknowledges) drew a
  retransmission of the whole window on every NAK its copies raised: faster than the link carries them, so
  megabytes of stale copies queued up and every new frame (the resume's CONFIGURE) waited behind them.

It never touches a port: frames go out through ``send_raw(frame)``, and the session
(:class:`helixhost.wire.link.InkjetLink`) feeds it the driver's STATUS reports, so it is tested with a fake
sender and hand-made reports.
"""
from __future__ import annotations

import collections
import logging
import time

from .. import wire as P

log = logging.getLogger("helixhost.link")
SEQ_MOD = 1 << 16


def before(a: int, b: int) -> bool:
    """seq a comes before seq b (mod 2**16, within half the space)."""
    return 0 < (b - a) % SEQ_MOD < SEQ_MOD // 2


class Tx:
    """One frame in the window: its message, futures (on the wire; acked), sequence number and send time."""
    __slots__ = ("msg", "frame", "seq", "t_sent", "retx", "lines", "nbytes", "fut", "acked_fut")

    def __init__(self, msg, fut, acked_fut):
        self.msg, self.fut, self.acked_fut = msg, fut, acked_fut
        self.frame = b""
        self.seq = -1
        self.t_sent = 0.0
        self.retx = 0
        self.lines = msg.count if isinstance(msg, P.LineBlock) else 0
        self.nbytes = msg.nbytes if isinstance(msg, P.LineBlock) else 0


def _fail(futs, exc) -> None:
    for f in futs:
        if f is not None and not f.done():
            f.set_exception(exc)
            f.exception()                 # retrieved: nobody may be waiting any more


class SendWindow:
    """Sequence numbers, window, credits, acks and retransmission (see the module docstring)."""

    def __init__(self, send_raw, *, window_frames: int = 32, window_bytes: int = 48 * 1024,
                 rto_initial_s: float = 1.0, rto_min_s: float = 0.25, rto_max_s: float = 2.0,
                 baudrate: int = 3_000_000, stats: dict | None = None):
        if not (1 <= window_frames <= SEQ_MOD // 4):
            raise ValueError(f"window_frames must be 1..{SEQ_MOD // 4}, got {window_frames}")
        self.send_raw = send_raw
        self.window_frames = int(window_frames)
        self.window_bytes = int(window_bytes)
        self.rto_min_s, self.rto_max_s = float(rto_min_s), float(rto_max_s)
        self.rto = float(rto_initial_s)
        self.srtt = None
        self.rttvar = None
        self.seq = 0
        self.unacked: collections.OrderedDict[int, Tx] = collections.OrderedDict()
        self.pending: collections.deque[Tx] = collections.deque()
        self.last_retx = 0.0
        self.retx_wire_s = 0.0            # wire time of the last retransmission (its copies take that long)
        self._fast_ack: int | None = None   # the driver's ack at the last NAK / frame-error retransmission
        self._fast_repeats = 0            # those retransmissions since, at that same ack (the frame lost again)
        # retransmission timer (RFC 6298 5.1/5.3): started when a frame goes out into an empty window,
        # restarted on every ack of new data and on every retransmission
        self.timer_t0 = 0.0
        self.wire_s_per_byte = 10.0 / max(1, int(baudrate))       # 8N1
        self.peer_errors: int | None = None
        self.retx_log: collections.deque = collections.deque(maxlen=20)    # why the last retransmits happened
        self.stats = stats if stats is not None else {}
        for k in ("retransmits", "retransmit_events", "naks", "lines_tx", "line_bytes_tx", "credit_waits",
                  "error_retransmits"):
            self.stats.setdefault(k, 0)

    @property
    def busy(self) -> bool:
        """Frames unacked or waiting for window or credit."""
        return bool(self.unacked or self.pending)

    def queue(self, tx: Tx) -> None:
        self.pending.append(tx)

    def withdraw(self, tx: Tx) -> bool:
        """Take a frame back that is not on the wire yet (its sender was cancelled); True if it was pending.
        A frame on the wire stays: it has its sequence number and the driver may have it."""
        try:
            self.pending.remove(tx)
        except ValueError:
            return False
        return True

    def credit(self, status: P.Status | None) -> tuple[int, int]:
        """(lines, bytes) the driver can still take beyond what is unacked."""
        if status is None:
            return 0, 0
        lines = status.free_lines - sum(t.lines for t in self.unacked.values())
        nbytes = status.free_bytes - sum(t.nbytes for t in self.unacked.values())
        return lines, nbytes

    def pump(self, status: P.Status | None) -> None:
        """Send pending frames while the window and the credits allow."""
        while self.pending:
            tx = self.pending[0]
            if len(self.unacked) >= self.window_frames:
                return
            inflight = sum(len(t.frame) for t in self.unacked.values())
            flen = P.frame_len(tx.msg)
            if self.unacked and inflight + flen > self.window_bytes:
                return
            if tx.lines:
                fl, fb = self.credit(status)
                if tx.lines > fl or tx.nbytes > fb:
                    self.stats["credit_waits"] += 1
                    return
            self.pending.popleft()
            tx.seq = self.seq
            self.seq = (self.seq + 1) % SEQ_MOD
            tx.frame = P.encode(tx.msg, seq=tx.seq)
            tx.t_sent = time.monotonic()
            if not self.unacked:
                self.timer_t0 = tx.t_sent
            self.unacked[tx.seq] = tx
            if tx.lines:
                self.stats["lines_tx"] += tx.lines
                self.stats["line_bytes_tx"] += tx.nbytes
            self.send_raw(tx.frame)
            if not tx.fut.done():
                tx.fut.set_result(None)

    def retransmit(self, why: str) -> None:
        """Every unacked frame again, now; the timer restarts."""
        now = time.monotonic()
        self.retx_log.append({"why": why, "frames": len(self.unacked), "waited_s": round(now - self.timer_t0, 4),
                              "rto_s": round(self.rto, 4), "srtt_s": self.srtt and round(self.srtt, 4)})
        self.last_retx = now
        self.retx_wire_s = sum(self.wire_s(tx) for tx in self.unacked.values())
        self.timer_t0 = now
        self.stats["retransmit_events"] += 1
        for tx in self.unacked.values():
            tx.retx += 1
            tx.t_sent = now
            self.stats["retransmits"] += 1
            self.send_raw(tx.frame)
        log.debug("retransmitted %d frames (%s), rto %.3f", len(self.unacked), why, self.rto)

    def wire_s(self, tx: Tx) -> float:
        """Nominal time the frame takes on the wire at the link's baud rate."""
        return len(tx.frame) * self.wire_s_per_byte

    def rtt_sample(self, r: float) -> None:
        if self.srtt is None:
            self.srtt, self.rttvar = r, r / 2
        else:
            self.rttvar = 0.75 * self.rttvar + 0.25 * abs(self.srtt - r)
            self.srtt = 0.875 * self.srtt + 0.125 * r
        self.rto = min(self.rto_max_s, max(self.rto_min_s, self.srtt + max(0.001, 4 * self.rttvar)))

    def ack_in_window(self, ack: int) -> bool:
        """The ack lies within [oldest unacked, next seq]; outside, the driver restarted (a desync)."""
        lo = next(iter(self.unacked)) if self.unacked else self.seq
        return (ack - lo) % SEQ_MOD <= (self.seq - lo) % SEQ_MOD

    def window_text(self) -> str:
        lo = next(iter(self.unacked)) if self.unacked else self.seq
        return f"{lo}..{self.seq}"

    def restart_at(self, ack: int, exc: BaseException) -> None:
        """The driver restarted: what is unacked fails with ``exc``; numbering goes on from its ``ack``."""
        for tx in self.unacked.values():
            if tx.acked_fut is not None and not tx.acked_fut.done():
                tx.acked_fut.set_exception(exc)
        self.unacked.clear()
        self.seq = ack
        self._fast_ack = None

    def take_status(self, s: P.Status, now: float) -> None:
        """A STATUS within the window: its ack frees frames (one RTT sample per ack of new data), its NAK flag or
        a grown crc_errors count retransmits."""
        newest = None
        while self.unacked:
            seq, tx = next(iter(self.unacked.items()))
            if not before(seq, s.ack):
                break
            self.unacked.popitem(last=False)
            newest = tx
            if tx.acked_fut is not None and not tx.acked_fut.done():
                tx.acked_fut.set_result(None)
        if newest is not None:
            # one RTT sample per ack of new data (Karn: none when that frame was retransmitted), measured as the
            # timer measures it: from when the frame could first be answered (sent, or the previous ack if it
            # queued behind earlier frames) less its own wire time, which the timer adds back per frame
            if newest.retx == 0:
                self.rtt_sample(max(0.0, now - max(newest.t_sent, self.timer_t0) - self.wire_s(newest)))
            self.timer_t0 = now
        errs, self.peer_errors = self.peer_errors, s.crc_errors
        if s.flags & P.Status.FLAG_NAK and self.unacked:
            self.stats["naks"] += 1
            self._fast_retransmit(s.ack, now, "nak")
        elif errs is not None and s.crc_errors != errs and self.unacked:
            # the driver threw away a damaged frame since its last report: if it was the last one we sent,
            # no later frame reveals the gap (no NAK), so resend now instead of waiting for the RTO
            self.stats["error_retransmits"] += 1
            self._fast_retransmit(s.ack, now, "driver frame error")
        if newest is not None:
            self.rto = min(self.rto, self.rto_max_s)

    def _fast_retransmit(self, ack: int, now: float, why: str) -> None:
        """Retransmit on a NAK / damaged-frame report, paced (see the module docstring): not before the last
        retransmission's copies had their wire time to arrive, plus half an RTT; at the same ack, twice as long
        each time, up to ``rto_max_s``."""
        if ack != self._fast_ack:                 # the driver took something since: a new loss
            self._fast_ack, self._fast_repeats = ack, 0
        wait = ((self.srtt or self.rto) * 0.5 + self.retx_wire_s) * (1 << min(self._fast_repeats, 16))
        if now - self.last_retx > min(wait, self.rto_max_s):
            self.retransmit(why)
            self._fast_repeats += 1

    def check_timer(self, now: float, last_status_t: float) -> None:
        """The retransmission timer, judged on a tick that was not itself late: it expires RTO + the oldest
        frame's wire time after it started, and only once the driver has spoken since the frame could have
        reached it (a driver that says nothing is busy or gone, and its next report acks what it has taken)."""
        if not self.unacked:
            return
        oldest = next(iter(self.unacked.values()))
        if now - self.timer_t0 > self.rto + self.wire_s(oldest) and \
                last_status_t > self.timer_t0 + self.wire_s(oldest):
            self.rto = min(self.rto_max_s, self.rto * 2)
            self.retransmit("rto")

    def fail_pending(self, exc: BaseException) -> None:
        """Frames not yet sent fail with ``exc`` (both futures) and leave the queue."""
        while self.pending:
            tx = self.pending.popleft()
            _fail((tx.fut, tx.acked_fut), exc)

    def fail_unacked(self, exc: BaseException, keep: bool = True) -> None:
        """Whoever waits for an ack of an unacked frame gets ``exc``; ``keep``: the frames stay in the window."""
        for tx in self.unacked.values():
            _fail((tx.fut, tx.acked_fut), exc)
        if not keep:
            self.unacked.clear()
