"""Hardware in the loop: SIGKILL of the daemon alone (not its process group) leaves no pipeline worker
behind, even one still starting up when the daemon dies. Judged from /proc: the daemon's children, listed
while it runs, are all gone (or zombies) a few seconds after the kill."""
from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest
import yaml

from conftest import free_port
from helixhost.geometry.machine import Machine
from helixhost.host.store import JobStore
from test_printer_hil import Sim, small_job
from test_recovery_hil import KEY, Api, start_daemon

pytestmark = pytest.mark.timeout(180)


def children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                raw = (p / "stat").read_text()
            except OSError:
                continue
            if int(raw[raw.rindex(")") + 2:].split()[1]) == pid:
                out.append(int(p.name))
    return out


def alive(pid: int) -> bool:
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return raw[raw.rindex(")") + 2] != "Z"


@pytest.mark.parametrize("kill_after_s", [0.3, 2.0])      # workers still spawning / printing
def test_workers_die_with_a_kill9_daemon(procs, tmp_path, kill_after_s):
    mini = Machine.load("helix-mini")
    sim = Sim(procs, tmp_path / "rec", time_scale=4.0)
    port = free_port()
    d = sim.settings_dict(tmp_path / "data")
    d["server"].update(port=port, api_key=KEY)
    cfg = tmp_path / "helixhost.yaml"
    cfg.write_text(yaml.safe_dump(d))
    daemon = start_daemon(procs, cfg, port, tmp_path / "daemon.log")
    api = Api(port)
    scratch = JobStore(tmp_path / "scratch.db", files_dir=tmp_path / "scratch")
    small = small_job(scratch, tmp_path, mini, height_mm=4.0)
    scratch.close()
    name = api.upload("small.stl", (tmp_path / "small.stl").read_bytes())
    t_end = time.monotonic() + 60
    while api.call("GET", "/api/printer").get("state") != "idle":
        assert time.monotonic() < t_end, "the daemon did not connect"
        time.sleep(0.1)
    jid = api.call("POST", "/api/jobs", {"file": name})["job"]["id"]
    api.call("POST", f"/api/jobs/{jid}/start")
    time.sleep(kill_after_s)
    seen: set[int] = set()
    t_end = time.monotonic() + kill_after_s + 0.5
    while time.monotonic() < t_end:              # collect the children as they are spawned
        seen.update(children(daemon.pid))
        time.sleep(0.02)
    assert seen, "the daemon started no worker process"
    os.kill(daemon.pid, signal.SIGKILL)
    daemon.wait(10)
    t_end = time.monotonic() + 5.0
    while any(alive(p) for p in seen) and time.monotonic() < t_end:
        time.sleep(0.05)
    left = [p for p in seen if alive(p)]
    for p in left:                               # never leave them running, whatever the verdict
        try:
            os.kill(p, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert not left, f"{len(left)} of the daemon's {len(seen)} child processes outlived its kill -9: {left}"
