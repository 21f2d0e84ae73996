"""The sync checker: the inkjet driver's last fired line against the drive's position.

The driver fires line ``A`` when the encoder crosses ``A = floor(turns * L)``; the host reads the drive
(``turns`` at ``t_host``) and the driver (its last fired line, up to one status period old) separately.
The fired line must lie in ``[drive line - slack, drive line + travel since the reading + slack]``,
where the slack is the tolerance plus what the arm can travel in the age of the readings. Three
checks in a row outside that window stop the print with a message that says where to look.
"""
from __future__ import annotations

import math

from .segment import Segment

#: consecutive checks outside the window that stop a print (one late report is not a desync)
STRIKES = 3


class SyncChecker:
    def __init__(self, lines_per_rev: int, tolerance_lines: int, poll_hz: float):
        self.lines_per_rev = int(lines_per_rev)
        self.tol = int(tolerance_lines)
        self.poll_hz = float(poll_hz)
        self.strikes = 0

    def restart(self) -> None:
        self.strikes = 0

    def window(self, seg: Segment, turns: float, age_s: float, wall_rate: float) -> tuple[int, float, float, float]:
        """(drive line, lo, hi, slack) of the lines the driver may have fired by now; updates the
        segment's peak rate (the highest seen bounds what the arm can have travelled)."""
        seg.peak_rate = max(seg.peak_rate, wall_rate)
        rate = 1.2 * seg.peak_rate
        drive_line = math.floor(turns * self.lines_per_rev)
        slack = self.tol + rate * (0.1 + 2.0 / max(self.poll_hz, 1.0)) + 2
        return drive_line, drive_line - slack, drive_line + rate * age_s + slack, slack

    def check(self, seg: Segment, st, last: int, now: float, wall_rate: float, last_line: int) -> str | None:
        """One check (the caller makes it only while the arm is ramped and the driver's report fresh).
        Returns None while in sync, or the reason to stop after STRIKES misses in a row."""
        drive_line, lo, hi, slack = self.window(seg, st.turns, max(0.0, now - st.t_host), wall_rate)
        in_job = seg.start_line + self.tol < drive_line < min(last_line, seg.stop_line or last_line)
        if in_job and not lo <= last <= hi:
            self.strikes += 1
            if self.strikes >= STRIKES:
                return (f"out of sync: the driver's last fired line {last} and the drive's position "
                        f"(line {drive_line}, turn {st.turns:.5f}) differ by {drive_line - last} "
                        f"lines, beyond the tolerance of {self.tol} lines (+{slack - self.tol:.0f} for the "
                        f"age of the readings); check the encoder wiring and the driver's line "
                        f"trigger")
        else:
            self.strikes = 0
        return None
