"""Crash recovery: may a print the daemon left behind resume, and from which line?

Three witnesses: the store's journal (the driver's last confirmed fired line, written while printing),
the inkjet driver (the job it holds and its last fired line; it keeps both when the host goes quiet)
and the drive (where the arm is). They must agree before anything fires again: a resume continues at
the driver's last fired line + 1; any disagreement leaves the job ``interrupted`` with the reason.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Recovery:
    """The decision: ``resume`` from ``last + 1`` (``last`` None: nothing fired yet, from the start), or
    not, ``message`` saying why (for the job's state and the log)."""
    resume: bool
    last: int | None
    message: str


def decide(*, job_id, wire_id: int, auto_resume: bool, journal: int | None, driver_job, driver_last,
           turns: float, drive_fault: bool, lines_per_rev: int, tolerance_lines: int) -> Recovery:
    """Cross-check journal, driver and drive (the drive's position as ``turns``). ``wire_id`` is the job id
    as the driver stores it; ``driver_job`` / ``driver_last`` what the driver reports (None: nothing)."""
    L, tol = int(lines_per_rev), int(tolerance_lines)

    def refuse(why: str) -> Recovery:
        return Recovery(False, None, why)

    if not auto_resume:
        return refuse("auto_resume is off in the settings; start the job again by hand")
    if driver_job is not None and int(driver_job) != wire_id:
        return refuse(f"the inkjet driver holds job {driver_job}, not this job ({wire_id}): "
                      f"it was reconfigured or restarted, so what was fired is unknown")
    if driver_last is None or int(driver_last) < 0:
        if journal is not None:
            return refuse(f"the inkjet driver reports no fired line, but the journal says line {journal} "
                          f"fired: the driver lost its state (power cycle?)")
        last = None
    else:
        last = int(driver_last)
        if journal is not None and last < journal:
            return refuse(f"the driver's last fired line {last} is before the journal's {journal}: "
                          f"the driver lost lines it had fired (restarted?)")
        arm = math.floor(turns * L)
        if last > arm + tol:
            return refuse(f"the driver's last fired line {last} is ahead of the arm (line {arm}, turn "
                          f"{turns:.4f}) by {last - arm} lines (tolerance {tol}): driver and drive "
                          f"disagree on where the print is (encoder or zero lost)")
    arm_line = math.floor(turns * L)
    if last is not None and arm_line < last - tol:
        return refuse(f"the arm is at line {arm_line} (turn {turns:.4f}), behind the last fired line "
                      f"{last}: the drive lost its position (re-zeroed or power cycled); home the "
                      f"machine and start the job again")
    return Recovery(True, last, f"recovering job {job_id} after a restart: driver job {driver_job}, last fired "
                                f"{last}, journal {journal}, arm at turn {turns:.4f}"
                                f"{' (drive in fault)' if drive_fault else ''}")
