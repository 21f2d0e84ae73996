"""The seeded chaos suite (bench/chaos.py, issue 12): its line count against the driver's record, its fault
registry, and a short fixed selection of whole prints with faults at chosen moments (real simulator and daemon
processes), judged by the simulated driver's own record; plus a negative control that shows the arm check
can fail (the drive's watchdog switched off, the daemon killed mid-print)."""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import PYTHON, ROOT

BENCH = ROOT / "bench"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(BENCH))
    try:
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(BENCH))
    return mod


chaos = _load("chaos")


def _ink(ranges, firings=None, twice=0, total_twice=0):
    lines = sum(b - a + 1 for a, b in ranges)
    return {"lines_fired_twice": total_twice,
            "record": {"job_id": 1, "lines": lines, "firings": lines if firings is None else firings,
                       "fired_twice": twice, "ranges": [list(r) for r in ranges], "ranges_count": len(ranges)}}


def test_count_lines_against_the_driver_record():
    ok = chaos.count_lines(_ink([(0, 999)]), 0, 999)
    assert (ok["once"], ok["twice"], ok["missing"], ok["extra"]) == (1000, 0, 0, 0)
    gap = chaos.count_lines(_ink([(0, 499), (600, 999)]), 0, 999)
    assert gap["missing"] == 100 and gap["twice"] == 0
    dup = chaos.count_lines(_ink([(0, 999)], firings=1010, twice=10), 0, 999)
    assert dup["twice"] == 10 and dup["once"] == 990
    # a line fired twice in an earlier job of this driver still counts; firings beyond lines do too
    assert chaos.count_lines(_ink([(0, 999)], total_twice=3), 0, 999)["twice"] == 3
    assert chaos.count_lines(_ink([(0, 999)], firings=1004), 0, 999)["twice"] == 4
    out = chaos.count_lines(_ink([(-5, 1004)]), 0, 999)
    assert out["extra"] == 10 and out["missing"] == 0


def test_fault_registry_and_schedules():
    faults = _load("_chaos_faults")
    assert {"link_drop", "link_dead", "drive_fault", "watchdog_trip", "daemon_kill", "worker_kill",
            "storage_full", "sqlite_locked", "clock_step", "driver_reboot", "serial_unplug"} <= set(faults.FAULTS)
    for f in faults.FAULTS.values():
        assert f.moments and set(f.moments) <= set(faults.MOMENTS), f.name
        assert f.words and f.what, f.name
    # the same seed draws the same schedule; faults come singly and in pairs
    avail = {n: f for n, f in faults.FAULTS.items() if not f.needs or f.needs[0][1] != "reboot"}
    import random
    a = [chaos.draw_schedule(random.Random(7 + i), avail) for i in range(40)]
    b = [chaos.draw_schedule(random.Random(7 + i), avail) for i in range(40)]
    assert a == b and {len(s) for s in a} == {1, 2}
    with pytest.raises(SystemExit, match="unknown fault"):
        chaos.parse_only("no_such_fault@mid")
    with pytest.raises(SystemExit, match="cannot strike"):
        chaos.parse_only("worker_kill@idle")


def _run(tmp_path: Path, *args, timeout=170) -> tuple[dict, list]:
    rows = tmp_path / "rows.jsonl"
    p = subprocess.run([PYTHON, str(BENCH / "chaos.py"), "--out", str(tmp_path / "work"), "--json-out", str(rows),
                        "--time-scale", "1.5", "--height-mm", "3.2", *args],
                       capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    return summary, [json.loads(x) for x in rows.read_text().splitlines()], p.stdout


FIXED = ["daemon_kill@mid+daemon_kill@recovery",        # SIGKILL twice in a row, the second while recovering
         "link_frames_dup@tile+link_frames_reorder@ramp",  # frames twice during the tile upload, then swapped
         "drive_fault@idle+clock_step@pause",              # reset on start; the clock steps while paused (finding 7)
         "modbus_drop@mid+drive_fault@last_rev",           # seed 29 (findings 1, 2): paused twice, arm stopped
         "serial_unplug@mid"]                              # pty mode: the cable pulled mid-print, plugged back
# (the pause/resume moment is back since s12f fixed chaos finding 7, the resume hang: a line block left queued
# by the pause held the resume's CONFIGURE behind it; BENCHMARKS.md "Chaos suite")


@pytest.mark.slow
@pytest.mark.timeout(480)
def test_fixed_selection_every_line_exactly_once(tmp_path):
    # one at a time (--parallel 1): two whole prints at once add to the load this test must hold at
    summary, rows, out = _run(tmp_path, *[a for s in FIXED for a in ("--only", s)], timeout=460)
    assert summary["scenarios"] == len(FIXED) == len(rows)
    assert [r["index"] for r in rows] == list(range(len(FIXED))) and summary["parallel"] == 1
    assert sum(summary["outcomes"].values()) == len(FIXED) and summary["seconds"] > 0
    assert summary["passed"] == len(FIXED), out
    assert summary["lines_fired_twice"] == 0 and summary["lines_missing"] == 0 and summary["unsafe_states"] == 0
    for r in rows:
        # every scheduled fault was applied (not skipped), and the driver fired each line of the job once
        assert len(r["fired"]) >= len(r["faults"].split("+")), r
        assert all("error" not in f["detail"] and "skipped" not in f["detail"] for f in r["fired"]), r["fired"]
        assert r["once"] == summary["job_lines"] and r["twice"] == r["missing"] == r["extra"] == 0, r
        assert r["store"]["integrity"] == "ok" and r["store"]["job_state"] == "completed", r["store"]
    kills = [f for f in rows[0]["fired"] if f["fault"] == "daemon_kill"]
    assert len(kills) == 2 and kills[1]["seen"].startswith("recovery"), rows[0]["fired"]
    assert rows[1]["proxy"]["duplicated"] >= 1 and rows[1]["proxy"]["reordered"] >= 1, rows[1]["proxy"]
    assert rows[1]["fired"][0]["seen"] == "tile", rows[1]["fired"]
    assert [f["seen"] for f in rows[2]["fired"]] == ["idle", "pause"], rows[2]["fired"]
    # the pause moment: the harness paused and the resume after the clock step was taken (finding 7: it hung)
    assert any(a["post"].endswith("/resume") and a["code"] == 200 for a in rows[2]["actions"]), rows[2]["actions"]
    assert [s["state"] for s in rows[3]["stops"]] == ["paused", "paused"], rows[3]["stops"]    # not failed
    # the serial unplug ran in pty mode (no proxy), and the simulator's own cable record says it was pulled
    # once and plugged back once
    assert [r["mode"] for r in rows] == ["tcp"] * (len(FIXED) - 1) + ["pty"], [r["mode"] for r in rows]
    assert rows[4]["proxy"] is None and rows[4]["fired"][0]["fault"] == "serial_unplug", rows[4]
    assert rows[4]["cable"]["unplugs"] == 1 and rows[4]["cable"]["replugs"] == 1, rows[4]["cable"]
    # what the simulator build lacks is listed, by asking the simulator (here: its control ops)
    from helixsim import control
    src = open(control.__file__).read()
    assert ("driver_reboot" in summary["not_available"]) == ('"reboot"' not in src)
    assert ("serial_unplug" in summary["not_available"]) == ('"unplug"' not in src)
    (tmp_path / "summary.json").write_text(json.dumps(summary))


@pytest.mark.slow
@pytest.mark.timeout(200)
def test_the_arm_check_fails_when_the_drive_has_no_watchdog(tmp_path):
    """Negative control: with the sim drive's Modbus watchdog off, a SIGKILLed daemon leaves the arm turning;
    the suite must report an unsafe state from the drive's own record."""
    summary, rows, out = _run(tmp_path, "--sim-comm-timeout", "0", "--expect", "0:64385",
                              "--only", "daemon_kill@mid", timeout=180)
    assert summary["unsafe_states"] >= 1 and summary["passed"] == 0, out
    assert any("the arm moved" in f for f in rows[0]["findings"]), rows[0]["findings"]
