"""``helixhost check-driver``: the conformance suite passes against a healthy helixhost-sim (a separate process
on loopback, drive included) and, for each ``--break NAME`` of the simulator, fails the check of the broken
behaviour, naming its spec section, while the other checks run still pass."""
from __future__ import annotations

import asyncio
import json
import shutil
import subprocess
import sys

import pytest

from helixhost.qualify.driver import CHECKS, DriverSuite, exit_code, table
from helixsim.inkjet import BREAKS

pytestmark = pytest.mark.timeout(240)

# break -> (the check that must fail, the spec section its table line must name (PROTOCOL.md), the checks run
# beside it that must still pass)
EXPECT = {
    "hello_nonce": ("hello", "§4", ["configure"]),
    "version": ("version", "§9", ["hello"]),
    "status_period": ("status", "§3", ["configure"]),
    "idle_status": ("idle_status", "§3", ["status"]),
    "bad_crc_count": ("bad_crc", "§2", ["oversize"]),
    "oversize": ("oversize", "§2", ["bad_crc"]),
    "bad_block": ("bad_block_c1", "§6 ", ["lines_errors"]),
    "bad_config": ("bad_config", "§5", ["configure"]),
    "tile_crc": ("tile", "§4", ["configure"]),
    "credits": ("credits", "§3", ["lines_errors"]),
    "nak": ("sequence", "§3", ["abort"]),
    "abort_discard": ("abort", "§4", ["sequence"]),
    "stop_at": ("stop_at", "§5", ["configure"]),
    "heartbeat": ("heartbeat", "§3", ["configure"]),
    "host_lost": ("host_lost", "§3", ["configure"]),
    "firing": ("fire_codec1", "§5", ["stop_at_firing"]),
    "codec2": ("fire_codec2", "§6b", ["tile", "fire_codec1"]),
}


def sim_cmd(*args):
    # this interpreter's own sim: a helixhost-sim found on PATH may be another install (a pyenv shim)
    return [sys.executable, "-m", "helixsim"] + list(args)


def start_sim(procs, *args, inkjet=("--inkjet-port", "0")):
    p = procs.start(sim_cmd("--modbus-port", "0", *inkjet, "--control-port", "0", *args),
                    stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = p.stdout.readline()
    assert line, "helixhost-sim printed no ready line"
    ready = json.loads(line)
    assert ready["ready"] is True
    return p, ready


async def sim_status(port: int) -> dict:
    r, w = await asyncio.open_connection("127.0.0.1", port)
    try:
        w.write(b'{"op": "status"}\n')
        await w.drain()
        return json.loads(await asyncio.wait_for(r.readline(), 5))
    finally:
        w.close()


def test_every_break_has_an_expectation():
    assert set(EXPECT) == set(BREAKS)


async def test_healthy_sim_passes_everything(procs):
    p, ready = start_sim(procs)
    before = (await sim_status(ready["control_port"]))["inkjet"]
    suite = DriverSuite(ready["inkjet_url"], drive_url=f"tcp://127.0.0.1:{ready['modbus_port']}")
    results = await suite.run()
    print(table(results))
    assert [r.name for r in results if r.status != "PASS"] == [], table(results)
    assert exit_code(results) == 0
    # judged from the simulated driver's own record too: the firing checks fired 4 x 600 lines minus the
    # 400 lines of the underrun job that were never buffered, none twice
    after = (await sim_status(ready["control_port"]))["inkjet"]
    assert after["lines_fired_twice"] == 0
    fired = after["lines_fired"] - before["lines_fired"]
    assert fired >= 600 + 600 + 200 + 300, fired
    assert after["state"] in ("ABORTED", "IDLE")            # the suite leaves the driver aborted


async def test_healthy_sim_over_a_pty_passes_everything(procs):
    """The same suite over a pseudo-terminal (pyserial opens /dev/pts/N as a serial device)."""
    p, ready = start_sim(procs, inkjet=("--inkjet-pty",))
    assert ready["inkjet_url"].startswith("/dev/")
    suite = DriverSuite(ready["inkjet_url"], drive_url=f"tcp://127.0.0.1:{ready['modbus_port']}")
    results = await suite.run()
    assert [r.name for r in results if r.status != "PASS"] == [], table(results)


@pytest.mark.parametrize("name", sorted(EXPECT))
async def test_each_broken_behaviour_fails_its_check(procs, name):
    failing, section, others = EXPECT[name]
    needs_drive = any(c.needs_drive for c in CHECKS if c.name in [failing, *others])
    p, ready = start_sim(procs, "--break", name)
    assert ready["breaks"] == [name]
    drive = f"tcp://127.0.0.1:{ready['modbus_port']}" if needs_drive else None
    suite = DriverSuite(ready["inkjet_url"], drive_url=drive)
    only = [failing, *others]
    results = await suite.run(only=only)
    by = {r.name: r for r in results}
    assert by[failing].status == "FAIL", table(results)
    line = next(ln for ln in table(results).splitlines() if ln.startswith(failing + " "))
    assert "FAIL" in line and f" {section}" in line, line
    for o in others:
        assert by[o].status == "PASS", table(results)
    assert exit_code(results) == 1


async def test_full_suite_against_one_break_fails_only_that_section(procs):
    p, ready = start_sim(procs, "--break", "nak")
    results = await DriverSuite(ready["inkjet_url"]).run()
    failed = [(r.name, r.section) for r in results if r.status == "FAIL"]
    assert failed == [("sequence", "§3 Sequenced")], table(results)
    assert {r.status for r in results if r.name != "sequence"} <= {"PASS", "SKIP"}
    assert exit_code(results) == 1


def test_cli_table_and_exit_codes(procs, tmp_path):
    p, ready = start_sim(procs)
    exe = shutil.which("helixhost")
    base = ([exe] if exe else [sys.executable, "-m", "helixhost.cli"]) + ["check-driver", ready["inkjet_url"]]
    out = tmp_path / "r.json"
    r = subprocess.run(base + ["--only", "hello,configure,bad_crc", "--json", str(out)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "§2 Frame crc" in r.stdout and "3 passed, 0 failed" in r.stdout
    res = json.loads(out.read_text())["results"]
    assert [x["status"] for x in res if x["name"] == "bad_crc"] == ["PASS"]
    # a firing check without --drive is skipped: incomplete, exit 2
    r = subprocess.run(base + ["--only", "fire_codec1"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "needs --drive" in r.stdout
    # a port that does not answer: a clear error, exit 3
    r = subprocess.run(base[:-1] + ["socket://127.0.0.1:1", "--only", "hello"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 3 and "cannot open the inkjet driver port" in r.stderr
    r = subprocess.run(base + ["--only", "nosuch"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "unknown check" in r.stderr


async def test_a_protocol_1_0_board_passes_what_applies():
    """A 1.0 board (the simulated driver with version=(1, 0), in this process, on a loopback socket): codec-2 and
    tile checks do not apply (N/A), everything else passes."""
    from helixsim.clock import ConstantVelocityEncoder, SimClock
    from helixsim.inkjet import InkjetSim
    sim = InkjetSim(SimClock(1.0), ConstantVelocityEncoder(0.0), version=(1, 0))
    port = await sim.serve_tcp("127.0.0.1", 0)
    try:
        results = await DriverSuite(f"socket://127.0.0.1:{port}").run(
            only=["hello", "version", "configure", "bad_config", "tile", "bad_block_c1", "bad_block_c2", "abort"])
    finally:
        await sim.close()
    st = {r.name: r.status for r in results}
    assert st["tile"] == st["bad_block_c2"] == "N/A", table(results)
    assert all(st[n] == "PASS" for n in ("hello", "version", "configure", "bad_config", "bad_block_c1", "abort")), \
        table(results)
    assert exit_code(results) == 0
