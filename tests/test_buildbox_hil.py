"""The build box (issue 24): after a job printed, the next one waits until an operator confirms the box is
empty; the drive goes limp (switch on disabled) when idle and before the box is opened, by the simulated
drive's own state; a scheduled job waits for its time, and for the box."""
from __future__ import annotations

import time
import urllib.error
import urllib.request
import json

import pytest
import yaml

from conftest import free_port, wait_until
from test_printer_hil import Sim, small_job
from test_recovery_hil import KEY, Api, start_daemon, wait_job
from helixhost.geometry.machine import Machine
from helixhost.host.store import JobStore

pytestmark = pytest.mark.timeout(300)


def raw(api: Api, method: str, path: str, body=None) -> tuple[int, dict]:
    req = urllib.request.Request(api.base + path, data=None if body is None else json.dumps(body).encode(),
                                 method=method, headers={"X-Api-Key": KEY, "Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, json.loads(r.read() or b"{}")
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"{}")


@pytest.mark.slow
def test_the_next_job_waits_for_an_empty_box_and_the_idle_drive_goes_limp(procs, tmp_path):
    mini = Machine.load("helix-mini")
    sim = Sim(procs, tmp_path / "rec", time_scale=4.0)
    port = free_port()
    d = sim.settings_dict(tmp_path / "data")
    d["server"].update(port=port, api_key=KEY)
    d["print"]["build_box_interlock"] = True
    d["drive"]["idle_disable_s"] = 2
    cfg = tmp_path / "helixhost.yaml"
    cfg.write_text(yaml.safe_dump(d))
    daemon = start_daemon(procs, cfg, port, tmp_path / "daemon.log")
    api = Api(port)
    scratch = JobStore(tmp_path / "scratch.db", files_dir=tmp_path / "scratch")
    small_job(scratch, tmp_path, mini, height_mm=1.2)
    scratch.close()
    name = api.upload("small.stl", (tmp_path / "small.stl").read_bytes())
    assert raw(api, "GET", "/api/printer/build_box")[1]["state"] == "empty"
    j1 = api.call("POST", "/api/jobs", {"file": name})["job"]["id"]
    j2 = api.call("POST", "/api/jobs", {"file": name})["job"]["id"]
    api.call("POST", f"/api/jobs/{j1}/start")
    assert wait_job(api, j1, ("completed", "failed", "aborted"), 120, daemon)["state"] == "completed"
    box = raw(api, "GET", "/api/printer/build_box")[1]
    assert box["state"] == "full" and box["job"]["id"] == j1, box
    code, body = raw(api, "POST", f"/api/jobs/{j2}/start")
    assert code == 409 and "build box is full" in body["error"]["message"], (code, body)
    assert api.call("GET", f"/api/jobs/{j2}")["job"]["state"] == "queued"
    # idle: the simulated drive itself goes to 'switch on disabled' within idle_disable_s + a tick or two
    wait_until(lambda: sim.control(op="status")["drive"]["state"] == "switch on disabled", 20,
               lambda: f"the idle drive still holds torque: {sim.control(op='status')['drive']['state']}")
    code, body = raw(api, "POST", "/api/printer/build_box", {"action": "open"})
    assert code == 200 and body["state"] == "open", body
    assert sim.control(op="status")["drive"]["state"] == "switch on disabled"
    code, body = raw(api, "POST", "/api/printer/build_box", {"action": "emptied", "note": "cake removed"})
    assert code == 200 and body["state"] == "empty" and body["last"]["who"] == "legacy", body
    audit = api.call("GET", "/api/audit")
    assert any(a["path"] == "/api/printer/build_box" and a["method"] == "POST" for a in audit.get("audit", audit.get("entries", []))), audit
    # a scheduled job: held until its time, then it starts by itself (the box is empty now)
    j3 = api.call("POST", "/api/jobs", {"file": name, "start_at": time.time() + 4})["job"]["id"]
    code, body = raw(api, "POST", f"/api/jobs/{j3}/start")
    assert code == 409 and "scheduled" in body["error"]["message"], body
    job = wait_job(api, j3, ("completed", "failed", "aborted"), 120, daemon)
    assert job["state"] == "completed", job
    assert raw(api, "GET", "/api/printer/build_box")[1]["state"] == "full"


def test_start_at_must_be_a_time():
    from helixhost.host.buildbox import parse_start_at
    assert parse_start_at("2026-12-22T22:00:00Z") == 1797976800.0
    assert parse_start_at(12.5) == 12.5 and parse_start_at(None) is None
    with pytest.raises(ValueError, match="ISO 8601"):
        parse_start_at("tonight")
