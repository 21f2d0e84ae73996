"""The state of one segment of printing (a new job, or a resume from the line after the last one fired).

One typed record instead of a dict of string keys: the sender, the monitor, the speed governor and the
sync checker each write their own fields, and a misspelt field is an error, not a silent new key.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(slots=True)
class Segment:
    """Counters of the running segment (absolute line numbers, host monotonic seconds)."""
    start_line: int                          # first line this segment prints
    rev_n: int                               # revolution of start_line
    sent_to: int = -1                        # lines < sent_to are sent to the driver (set to start_line)
    stop_line: int | None = None             # a pause is under way: the driver fires up to this line
    t0: float = field(default_factory=time.monotonic)
    # sender: the revolution in hand and where it is
    rev: Any = None                          # pipeline.RevolutionData being sent
    firsts: np.ndarray | None = None         # first line of each block of ``rev``
    cum: np.ndarray | None = None            # cumulative wire bytes of those blocks
    idx: int = 0                             # index of the block being sent
    sender_blocked_since: float | None = None    # waiting for credit since (None: not waiting)
    # monitor
    ramped: bool = False                     # the arm was sent to print speed
    t_ramp: float | None = None              # when
    uptime: Any = None                       # the driver's uptime_ms of its latest report
    t_status: float | None = None            # when that report changed (freshness of the driver's word)
    t_progress: float = 0.0                  # last progress event
    # sync checker: highest observed line rate this segment (bounds the arm's travel between readings)
    peak_rate: float = 0.0
    # speed governor: time scale observed from the drive (1 on a machine, X on a simulator X times faster)
    ts_est: float | None = None
    # pause
    stopping_done: bool = False              # stop_at sent and the drive told to stop
    t_pause: float | None = None             # when the pause began (its deadline: bounded.PAUSE_S)
    pause_cause: str | None = None           # what interrupted it (StopPrint.cause; heal.py decides on it)
    pause_reason: str | None = None          # a recoverable interruption: why

    def __post_init__(self):
        if self.sent_to < 0:
            self.sent_to = self.start_line

    def buffered(self, last_fired: int) -> int:
        """Lines sent to the driver and not fired yet."""
        return max(0, self.sent_to - max(last_fired + 1, self.start_line))

    def in_hand(self) -> int:
        """Lines of the revolution the sender holds that are not sent yet (waiting for credit)."""
        rev = self.rev
        return max(0, rev.end_line - max(self.sent_to, rev.first_line)) if rev is not None else 0

    def lookahead(self, last_fired: int, queued_lines: int = 0) -> int:
        """Lines ready to send ahead of the arm: buffered in the driver + encoded and waiting (the rest of
        the revolution in the sender's hand, waiting for credit, and ``queued_lines`` finished behind it).
        With codec 2 the driver's buffer fills in an instant and the sender holds most of what is ready:
        not counting it made the arm slow down for a lookahead that was there."""
        return self.buffered(last_fired) + self.in_hand() + queued_lines

    def status_age(self, uptime, now: float) -> float:
        """Seconds since the driver's report last changed (it counts ``uptime_ms`` in every report)."""
        if uptime != self.uptime:
            self.uptime, self.t_status = uptime, now
        return now - (self.t_status if self.t_status is not None else now)
