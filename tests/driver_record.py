"""What a print made, judged by the simulated driver's own record, not by the host's report.

The host's report computes ``lines_fired`` from the last fired line, and merged record PNGs
(``np.minimum`` of every version) hide a line fired twice. The simulated driver counts every firing
itself (``helixsim.inkjet``: ``status()["lines_fired_twice"]`` and ``status()["record"]``), so hardware-in-
the-loop tests ask it:

    assert_fired_exactly(sim, first_line, last_line, job_id=...)   # a whole print: each line once
    assert_fired_exactly(sim, first_line, last_fired)                # a stopped print: a prefix, each once

``sim`` is anything :func:`driver_status` understands: a ``Sim`` of tests/test_printer_hil.py (asked over
its control port), an in-process ``InkjetSim``, the path of the ``driver.json`` the simulator writes into
its record dir when it stops, or an inkjet status dict itself.
"""
from __future__ import annotations

import json
from pathlib import Path

from helixhost.printer import wire_job_id


def driver_status(sim) -> dict:
    """The inkjet driver's own status dict (with ``lines_fired_twice`` and ``record``)."""
    if isinstance(sim, dict):
        st = sim
    elif isinstance(sim, (str, Path)):
        p = Path(sim)
        if p.is_dir():
            p = p / "driver.json"
        if not p.is_file():
            raise AssertionError(f"the simulated driver wrote no record {p} (it writes it as it stops)")
        st = json.loads(p.read_text())
    elif hasattr(sim, "control"):
        ans = sim.control(op="status")
        assert ans.get("ok") and ans.get("inkjet"), f"simulator status without an inkjet driver: {ans}"
        st = ans["inkjet"]
    elif hasattr(sim, "status") and hasattr(sim, "record_summary"):
        st = sim.status()
    else:
        raise TypeError(f"driver_status: cannot get a driver status from {type(sim).__name__}")
    for key in ("lines_fired_twice", "record"):
        if key not in st:
            raise AssertionError(f"driver status has no {key!r} (an older simulator?): {sorted(st)}")
    return st


def assert_fired_exactly(sim, first_line: int, last_line: int, job_id=None) -> dict:
    """Lines ``first_line..last_line`` of the current job fired, each exactly once, and nothing else;
    no line fired twice in any job of this driver. ``job_id``: the store's job id (or the wire id) the
    record must belong to. Returns the driver's status."""
    st = driver_status(sim)
    rec = st["record"]
    want = int(last_line) - int(first_line) + 1
    assert want > 0, f"nothing to check: lines {first_line}..{last_line}"
    problems = []
    if st["lines_fired_twice"] != 0 or rec["fired_twice"] != 0:
        problems.append(f"{st['lines_fired_twice']} line(s) fired twice ({rec['fired_twice']} in this job)")
    if job_id is not None and rec["job_id"] != wire_job_id(job_id):
        problems.append(f"the record is of job {rec['job_id']}, not of job {job_id} ({wire_job_id(job_id)})")
    if rec["ranges"] != [[int(first_line), int(last_line)]]:
        problems.append(f"fired lines {rec['ranges'][:8]}{' ...' if rec['ranges_count'] > 8 else ''} "
                        f"({rec['ranges_count']} ranges), expected [[{first_line}, {last_line}]]")
    if rec["lines"] != want or rec["firings"] != want:
        problems.append(f"{rec['lines']} distinct lines in {rec['firings']} firings, expected {want} of each")
    assert not problems, "the driver's own record: " + "; ".join(problems)
    return st


def assert_fired_prefix(sim, first_line: int, job_id=None, may_be_empty: bool = False) -> int:
    """A print stopped part way (pause, abort, e-stop, fault): the current job fired ``first_line`` up to
    the driver's own ``last_fired``, each line once, nothing after it. Returns that last line.
    ``may_be_empty``: stopped so early that nothing may have fired yet (then ``first_line - 1``)."""
    st = driver_status(sim)
    last = st["last_fired"]
    rec = st["record"]
    if may_be_empty and rec["ranges_count"] == 0 and last is not None and last < first_line:
        assert st["lines_fired_twice"] == 0 and rec["firings"] == 0, st
        assert job_id is None or rec["job_id"] == wire_job_id(job_id), (rec, job_id)
        return int(first_line) - 1
    assert last is not None and last >= first_line, f"the driver fired nothing of the job from line {first_line}: {st}"
    assert_fired_exactly(st, first_line, last, job_id=job_id)
    return int(last)


def wait_record_written(sim, timeout: float = 20.0) -> dict:
    """Wait until the simulated driver has every revolution PNG it fired on disk (it writes them in a
    thread, so they may lag the DONE the host saw); returns its status. Call before comparing PNGs."""
    import time
    t_end = time.monotonic() + timeout
    while True:
        st = driver_status(sim)
        if st.get("pngs_pending", 0) == 0:
            return st
        assert time.monotonic() < t_end, f"the driver still writes {st['pngs_pending']} record PNG(s) after {timeout} s"
        time.sleep(0.02)
