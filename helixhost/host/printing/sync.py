"""The sync checker: the inkjet driver's last fired line against the drive's position.

The driver fires line ``A`` when the encoder crosses ``A = floor(turns * L)``; the host reads the drive
(``turns`` at ``t_host``) and the driver (its last fired line, up to one status period old) separately.
The fired line must lie in ``[drive line - slack, drive line + travel since the reading + slack]``,
where the slack is the tolerance plus what the arm can travel in the age of the readings. Three
checks in a row outside that window stop the print with a message that says where to look.

The age of the drive's reading: the drive samples its position when the request arrives, somewhere
between the request's send time (``DriveState.t_sent``, stamped before the first block goes out) and
the answer's arrival (``t_host``, stamped after every block was awaited and decoded). On a loaded
event loop, or with a multi-block status read, the two lie hundreds of ms apart (chaos finding B: at
load 15-26 a job failed "out of sync" by -6000..-9400 lines, the driver ahead of a reading that was
older than ``now - t_host`` said). So the window's upper bound (how far the arm may have travelled
since the reading) uses the age since ``t_sent`` (the largest it can be), and its lower bound the age
since ``t_host`` (the smallest: the arm only moves forward, and may be slowing down, so no travel is
added below the drive's line). A sample without ``t_sent`` counts from ``t_host``.

What counts as a strike: a miss on a NEW drive sample (told apart by ``t_host``; the monitor checks
more often than the drive is polled, so one stale sample checked three times is not three strikes),
with the driver's report of known, small age (``report_age_s`` below :data:`REPORT_MAX_AGE_S`; a
report of unknown age says nothing about now). :data:`STRIKES` strikes in a row stop the arm and
pause the job with the reason (the controller: cause ``"sync"``, never resumed by itself): the
operator checks the encoder and the driver's trigger, then resumes from the driver's last fired line.
"""
from __future__ import annotations

import math

from .segment import Segment

#: consecutive checks outside the window that stop a print (one late report is not a desync)
STRIKES = 3
#: the oldest driver report (seconds since it last changed) a miss may be counted on
REPORT_MAX_AGE_S = 0.15


class SyncChecker:
    def __init__(self, lines_per_rev: int, tolerance_lines: int, poll_hz: float):
        self.lines_per_rev = int(lines_per_rev)
        self.tol = int(tolerance_lines)
        self.poll_hz = float(poll_hz)
        self.strikes = 0
        self._struck_on: float | None = None      # t_host of the sample of the last strike

    def restart(self) -> None:
        self.strikes = 0
        self._struck_on = None

    def window(self, seg: Segment, turns: float, age_s: float, wall_rate: float,
               age_max_s: float | None = None) -> tuple[int, float, float, float]:
        """(drive line, lo, hi, slack) of the lines the driver may have fired by now; updates the
        segment's peak rate (the highest seen bounds what the arm can have travelled). ``age_s``: the
        reading's age since its answer arrived, ``age_max_s`` since its request went out (the upper
        bound's travel; default ``age_s``)."""
        seg.peak_rate = max(seg.peak_rate, wall_rate)
        rate = 1.2 * seg.peak_rate
        drive_line = math.floor(turns * self.lines_per_rev)
        slack = self.tol + rate * (0.1 + 2.0 / max(self.poll_hz, 1.0)) + 2
        age_hi = age_s if age_max_s is None else max(age_s, age_max_s)
        return drive_line, drive_line - slack, drive_line + rate * age_hi + slack, slack

    def check(self, seg: Segment, st, last: int, now: float, wall_rate: float, last_line: int,
              report_age_s: float | None = 0.0) -> str | None:
        """One check (the caller makes it only while the arm is ramped and the driver's report fresh).
        Returns None while in sync, or the reason to stop after STRIKES misses in a row, each on a new
        drive sample with a driver report of known age under REPORT_MAX_AGE_S."""
        t_sent = getattr(st, "t_sent", 0.0) or st.t_host
        drive_line, lo, hi, slack = self.window(seg, st.turns, max(0.0, now - st.t_host), wall_rate,
                                                max(0.0, now - min(t_sent, st.t_host)))
        in_job = seg.start_line + self.tol < drive_line < min(last_line, seg.stop_line or last_line)
        if in_job and not lo <= last <= hi:
            if report_age_s is None or report_age_s > REPORT_MAX_AGE_S or self._struck_on == st.t_host:
                return None                      # no new evidence: neither a strike nor a reset
            self.strikes += 1
            self._struck_on = st.t_host
            if self.strikes >= STRIKES:
                return (f"out of sync: the driver's last fired line {last} and the drive's position "
                        f"(line {drive_line}, turn {st.turns:.5f}) differ by {drive_line - last} "
                        f"lines, beyond the tolerance of {self.tol} lines (+{slack - self.tol:.0f} for the "
                        f"age of the readings); check the encoder wiring and the driver's line "
                        f"trigger")
        else:
            self.strikes = 0
            self._struck_on = None
        return None
