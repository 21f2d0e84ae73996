"""``helixhost-sim`` as a real process: ready line, Modbus, control port, faults, clean SIGTERM."""
from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import subprocess
import sys

import pytest

from conftest import free_port
from helixhost.motion import DriveClient, OPERATION_ENABLED

pytestmark = pytest.mark.timeout(90)


def sim_cmd(*args):
    exe = shutil.which("helixhost-sim")
    return ([exe] if exe else [sys.executable, "-m", "helixsim"]) + list(args)


def start_sim(procs, *args):
    p = procs.start(sim_cmd(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    assert line, f"helixhost-sim printed nothing; stderr: {p.stderr.read() if p.poll() is not None else ''}"
    ready = json.loads(line)
    assert ready["ready"] is True and ready["pid"] == p.pid
    return p, ready


async def control(port, req):
    r, w = await asyncio.open_connection("127.0.0.1", port)
    try:
        w.write((req if isinstance(req, str) else json.dumps(req)).encode() + b"\n")
        await w.drain()
        return json.loads(await asyncio.wait_for(r.readline(), 5))
    finally:
        w.close()


async def test_sim_process_drive_and_control(procs):
    mport = free_port()
    p, ready = start_sim(procs, "--modbus-port", str(mport), "--drive-map", "lowword-rpm-gearbox",
                         "--time-scale", "4", "--control-port", "0")
    assert ready["modbus_port"] == mport and ready["control_port"] > 0
    cport = ready["control_port"]
    c = DriveClient(f"tcp://127.0.0.1:{mport}", "lowword-rpm-gearbox", poll_hz=50, time_scale=4.0)
    events = []
    c.add_listener(events.append)
    await c.connect()
    try:
        await c.enable()
        await c.zero(0.0)
        await c.set_velocity(2.0, accel_rps2=8.0, wait=True)
        await asyncio.sleep(0.25)                # 1 simulated second at time scale 4
        st = await control(cport, {"op": "status"})
        assert st["ok"] and st["drive"]["state"] == OPERATION_ENABLED
        assert st["drive"]["velocity_rps"] == pytest.approx(2.0, rel=0.01)
        assert st["drive"]["time_scale"] == 4.0
        s = await c.next_sample()
        assert s.turns == pytest.approx(st["drive"]["turns"], abs=2.0 * 4 * 0.2 + 0.05)
        # bad requests are answered and do not kill the sim
        for bad in ("not json", {"op": "explode"}, {"op": "inject", "target": "drive", "fault": "meltdown"},
                    {"op": "inject", "target": "toaster", "fault": "drive_fault"}, [1, 2]):
            ans = await control(cport, bad)
            assert ans["ok"] is False and ans["error"]
        assert p.poll() is None
        # a drive fault through the control port reaches the host's watchdog
        ans = await control(cport, {"op": "inject", "target": "drive", "fault": "drive_fault", "code": 0x7121})
        assert ans["ok"] and ans["result"]["code"] == 0x7121
        for _ in range(100):
            if any(e["type"] == "drive_fault" for e in events):
                break
            await asyncio.sleep(0.02)
        ev = [e for e in events if e["type"] == "drive_fault"]
        assert ev and ev[0]["error_code"] == 0x7121
        assert not any(e["type"] == "position_jump" for e in events)     # steady motion is no glitch
        await c.fault_reset()
        assert not c.state.fault
        assert (await control(cport, {"op": "clear"}))["ok"]
    finally:
        await c.close()
    procs.stop(p)
    assert p.returncode == 0


async def test_killed_host_leaves_the_drive_safe(procs):
    """The host process dies mid-move; the drive's comm watchdog stops the motor on its own."""
    mport = free_port()
    p, ready = start_sim(procs, "--modbus-port", str(mport), "--control-port", "0", "--comm-timeout", "0.5")
    host = procs.start([sys.executable, "-c", f"""
import asyncio
from helixhost.motion import DriveClient
async def main():
    c = DriveClient("tcp://127.0.0.1:{mport}", poll_hz=50)
    await c.connect(); await c.enable(); await c.set_velocity(1.0, wait=True)
    print("moving", flush=True)
    await asyncio.sleep(60)
asyncio.run(main())
"""], stdout=subprocess.PIPE, text=True)
    assert host.stdout.readline().strip() == "moving"
    st = await control(ready["control_port"], {"op": "status"})
    assert st["drive"]["state"] == OPERATION_ENABLED and st["drive"]["velocity_rps"] > 0.9
    os.killpg(host.pid, signal.SIGKILL)
    host.wait(5)
    for _ in range(100):
        st = await control(ready["control_port"], {"op": "status"})
        if st["drive"]["state"] == "fault" and abs(st["drive"]["velocity_rps"]) < 1e-6:
            break
        await asyncio.sleep(0.05)
    assert st["drive"]["state"] == "fault"
    assert "communication lost" in st["drive"]["fault_reason"]
    assert abs(st["drive"]["velocity_rps"]) < 1e-6
    ans = await control(ready["control_port"], {"op": "shutdown"})
    assert ans["ok"]
    assert p.wait(10) == 0


def test_sim_rejects_bad_arguments():
    r = subprocess.run(sim_cmd("--modbus-port", "0", "--drive-map", "no-such-drive"), capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 2 and "no-such-drive" in r.stderr and "generic-cia402" in r.stderr
    r = subprocess.run(sim_cmd("--modbus-port", "99999"), capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "0..65535" in r.stderr
    r = subprocess.run(sim_cmd("--modbus-port", "0", "--protocol-version", "2.0"), capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 2 and "--protocol-version" in r.stderr and "'1.0', '1.1'" in r.stderr


async def test_sim_process_with_inkjet(procs):
    pytest.importorskip("helixsim.inkjet")
    p, ready = start_sim(procs, "--modbus-port", "0", "--inkjet-port", "0", "--control-port", "0")
    assert ready["inkjet_url"].startswith("socket://127.0.0.1:")
    st = await control(ready["control_port"], {"op": "status"})
    assert st["ok"] and st["inkjet"] is not None and st["drive"]["state"] == "switch on disabled"
    assert st["inkjet"]["version"] == "1.2" and st["inkjet"]["record"]["job_id"] is None
    ans = await control(ready["control_port"], {"op": "inject", "target": "inkjet", "fault": "nonsense"})
    assert ans["ok"] is False and "nonsense" in ans["error"]
    assert (await control(ready["control_port"], {"op": "clear"}))["ok"]
    procs.stop(p)
    assert p.returncode == 0
