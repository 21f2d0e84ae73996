"""The simulated inkjet driver's side of the link's reliability (PROTOCOL.md 3): which sequenced frame it
takes next, its duplicate ack (NAK) after a gap, and the frames an ABORT tells it to ack without running.

:class:`RxSeq` is the receiver half of the window the host's :mod:`helixhost.wire.reliable` keeps: no link,
no board, so it is tested alone. ``expected`` is the next sequence number it takes (0 at power-up, never
reset otherwise) and the ack every frame the board sends carries.
"""
from __future__ import annotations

SEQ_MOD = 1 << 16

#: what :meth:`RxSeq.take` says of a sequenced frame
RUN, DUPLICATE, GAP, DISCARD = "run", "duplicate", "gap", "discard"


class RxSeq:
    """Sequence numbers as the board takes them (see the module docstring)."""

    def __init__(self, nak_on_gap: bool = True, honour_abort: bool = True):
        self.nak_on_gap = nak_on_gap              # False: the ``nak`` break (no NAK flag after a gap)
        self.honour_abort = honour_abort          # False: the ``abort_discard`` break
        self.power_on()

    def power_on(self) -> None:
        self.expected = 0
        self.nak = False                          # the next STATUS carries the NAK flag
        self.discard_before: int | None = None    # frames before this seq (sent before an ABORT): ack, not run

    def take(self, seq: int) -> str:
        """A sequenced frame with ``seq`` arrived: RUN it, or it is a DUPLICATE (ack again), after a GAP (NAK),
        or sent before an ABORT (DISCARD: acked, not run)."""
        d = (seq - self.expected) % SEQ_MOD
        if d != 0:
            if d > SEQ_MOD // 2:
                return DUPLICATE
            self.nak = self.nak_on_gap
            return GAP
        self.expected = (self.expected + 1) % SEQ_MOD
        if self.discard_before is not None:
            if 0 < (self.discard_before - seq) % SEQ_MOD < SEQ_MOD // 2:
                if self.expected == self.discard_before:
                    self.discard_before = None
                return DISCARD
            self.discard_before = None
        return RUN

    def probe(self, host_next: int) -> bool:
        """A HEARTBEAT's header ack (the host's next seq; 0 = no probe): True (and NAK) when frames were lost
        after the last one that arrived (nothing later revealed the gap)."""
        d = (host_next - self.expected) % SEQ_MOD
        if host_next != 0 and 0 < d < SEQ_MOD // 2:
            self.nak = True
            return True
        return False

    def abort(self, through_seq: int) -> None:
        """ABORT: frames sent before it and not yet taken (seq in [expected, through_seq)) are acked, not run."""
        pending = (through_seq - self.expected) % SEQ_MOD
        self.discard_before = through_seq if 0 < pending < SEQ_MOD // 2 and self.honour_abort else None
