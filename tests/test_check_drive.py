"""``helixhost check-drive``: commissioning against helixhost-sim's drive (a separate process, Modbus TCP on
loopback). Both shipped maps pass against a drive that really is what they describe; a map with the wrong word
order or scaling fails the right check, and the suggested map (the diff applied) then passes. The simulator's
control port (its own record of the screw) judges that the jog really moved and the drive was left safe."""
from __future__ import annotations

import asyncio
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from helixhost.qualify.drive import DriveCommissioning, exit_code, table

pytestmark = pytest.mark.timeout(180)
DRIVES = Path(__file__).resolve().parents[1] / "config" / "drives"


def sim_cmd(*args):
    # this interpreter's own sim: a helixhost-sim found on PATH may be another install (a pyenv shim)
    return [sys.executable, "-m", "helixsim"] + list(args)


def start_sim(procs, drive_map):
    p = procs.start(sim_cmd("--modbus-port", "0", "--control-port", "0", "--drive-map", drive_map),
                    stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    ready = json.loads(p.stdout.readline())
    assert ready["ready"] and ready["drive_map"] == drive_map
    return ready


async def sim_drive(port: int) -> dict:
    r, w = await asyncio.open_connection("127.0.0.1", port)
    try:
        w.write(b'{"op": "status"}\n')
        await w.drain()
        return json.loads(await asyncio.wait_for(r.readline(), 5))["drive"]
    finally:
        w.close()


async def commission(ready, map_arg):
    c = DriveCommissioning(f"tcp://127.0.0.1:{ready['modbus_port']}", str(map_arg), jog_rps=0.1, jog_s=1.5,
                           watchdog_wait_s=1.8)
    findings = await c.run()
    return c, {f.name: f for f in findings}, findings


@pytest.mark.parametrize("name", ["generic-cia402", "lowword-rpm-gearbox"])
async def test_shipped_maps_pass_against_their_drive(procs, name):
    ready = start_sim(procs, name)
    before = await sim_drive(ready["control_port"])
    c, by, findings = await commission(ready, name)
    assert exit_code(findings) == 0, table(findings)
    for n in ("map", "statusword", "modes", "state_machine", "word_order", "direction", "scaling",
              "following_error", "quick_stop", "watchdog"):
        assert by[n].status == "PASS", table(findings)
    assert c.diff() == ""
    after = await sim_drive(ready["control_port"])
    moved = after["turns"] - before["turns"]
    assert 0.1 < moved < 0.5, moved                      # the jog: 0.1 turns/s for 1.5 s (+ ramps)
    assert abs(after["velocity_rps"]) < 1e-6 and after["state"] != "operation enabled"   # left safe
    if name == "lowword-rpm-gearbox":                    # velocity in rpm: counts per motor rev is measured
        assert "counts per motor revolution measured (map: 10000)" in by["scaling"].detail


def _variant(tmp_path, name, **subs) -> Path:
    text = (DRIVES / f"{name}.yaml").read_text()
    for old, new in subs.items():
        assert old in text
        text = text.replace(old, new)
    p = tmp_path / f"{name}-wrong.yaml"
    p.write_text(text)
    return p


async def test_wrong_word_order_and_counts_per_rev_are_found_and_fixed(procs, tmp_path):
    ready = start_sim(procs, "lowword-rpm-gearbox")
    wrong = _variant(tmp_path, "lowword-rpm-gearbox", **{"word_order: low_word_first": "word_order: high_word_first",
                                                         "counts_per_rev: 10000 ": "counts_per_rev: 40000 "})
    c, by, findings = await commission(ready, wrong)
    assert exit_code(findings) == 1
    assert by["word_order"].status == "FAIL" and "the drive sends low_word_first" in by["word_order"].detail
    assert by["scaling"].status == "FAIL" and "10000 counts per motor revolution" in by["scaling"].detail
    d = c.diff()
    assert "+word_order: low_word_first" in d and "+counts_per_rev: 10000" in d, d
    fixed = tmp_path / "fixed.yaml"
    fixed.write_text(c.fixed_text())
    c2, by2, findings2 = await commission(ready, fixed)
    assert exit_code(findings2) == 0 and c2.diff() == "", table(findings2)


async def test_wrong_word_order_and_velocity_scale_on_the_generic_map(procs, tmp_path):
    ready = start_sim(procs, "generic-cia402")
    wrong = _variant(tmp_path, "generic-cia402", **{"word_order: high_word_first": "word_order: low_word_first",
                                                    "  velocity: counts_per_s\n":
                                                        "  velocity: counts_per_s\n  velocity_scale: 2.0\n"})
    c, by, findings = await commission(ready, wrong)
    assert by["word_order"].status == "FAIL" and "high_word_first" in by["word_order"].detail
    assert by["scaling"].status == "FAIL" and "velocity_scale should be 1" in by["scaling"].detail, by["scaling"]
    d = c.diff()
    assert "+word_order: high_word_first" in d and "+  velocity_scale: 1" in d, d


def test_cli_without_confirmation_does_not_move(procs, tmp_path):
    ready = start_sim(procs, "generic-cia402")
    exe = shutil.which("helixhost")
    cmd = ([exe] if exe else [sys.executable, "-m", "helixhost.cli"])
    r = subprocess.run(cmd + ["check-drive", f"tcp://127.0.0.1:{ready['modbus_port']}", "--map", "generic-cia402",
                              "--json", str(tmp_path / "f.json")], capture_output=True, text=True, timeout=60,
                       stdin=subprocess.DEVNULL)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "pass --yes" in r.stderr and "SKIP" in r.stdout
    f = {x["name"]: x["status"] for x in json.loads((tmp_path / "f.json").read_text())["findings"]}
    assert f["state_machine"] == "PASS" and f["word_order"] == "SKIP"
    st = asyncio.run(sim_drive(ready["control_port"]))
    assert abs(st["turns"]) < 1e-9                        # the screw never moved
    r = subprocess.run(cmd + ["check-drive", f"tcp://127.0.0.1:{ready['modbus_port']}", "--map", "nosuch"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 3 and "nosuch" in r.stderr


def test_measured_values_are_snapped_only_when_close():
    from helixhost.qualify.drive import nice
    assert nice(9984) == 10000 and nice(130900) == 131072 and nice(0.999395) == 1.0
    assert nice(1234.5) == 1230 and nice(0.0437) == 0.0437          # nothing round nearby: 3 digits kept
