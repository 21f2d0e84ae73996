"""The verdict of a qualification run (``check-driver``, ``check-drive``): its exit status and its count line."""
from __future__ import annotations

from typing import Iterable


def exit_code(statuses: Iterable[str]) -> int:
    """0 every check passed (or did not apply, or warned); 1 a check failed; 2 none failed but some were
    skipped (the run is incomplete)."""
    statuses = list(statuses)
    if "FAIL" in statuses:
        return 1
    if "SKIP" in statuses:
        return 2
    return 0


def counts(statuses: Iterable[str], kinds: Iterable[str]) -> dict:
    """How many checks ended in each of ``kinds`` (e.g. PASS, FAIL, SKIP)."""
    statuses = list(statuses)
    return {k: statuses.count(k) for k in kinds}
