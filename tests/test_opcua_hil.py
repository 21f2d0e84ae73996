"""The OPC UA server (issue 24) read by an independent client: node-opcua (tests/opcua_client), not asyncua.
It connects over Basic256Sha256 Sign & Encrypt with an API key as the user, browses Machines/<name> by
browse name, reads the identification (AMTechnologyIdentifier = BJT) and watches the current layer rise
while a job prints on the simulator. Anonymous access and a wrong key are refused."""
from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from conftest import free_port, needs, wait_until
from test_printer_hil import Sim, small_job
from test_recovery_hil import KEY, Api, start_daemon, wait_job
from helixhost.geometry.machine import Machine
from helixhost.host.store import JobStore

CLIENT = Path(__file__).parent / "opcua_client"
pytest.importorskip("asyncua", reason="the OPC UA extra is not installed: pip install -e '.[opcua]'")
pytestmark = [pytest.mark.timeout(300), needs(
    None if shutil.which("node") and (CLIENT / "node_modules" / "node-opcua").is_dir() else
    "node and node-opcua are not installed (apt-get install nodejs npm; cd tests/opcua_client && npm ci)")]


def client(endpoint, user, password, machine, watch_s, until_stdin=False, **kw) -> subprocess.Popen:
    """The node-opcua client; with ``until_stdin`` it watches until its stdin is closed (at most ``watch_s``)."""
    extra = ["until-stdin-closes"] if until_stdin else []
    return subprocess.Popen(["node", str(CLIENT / "client.js"), endpoint, user, password, machine, str(watch_s)]
                            + extra, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.PIPE if until_stdin else subprocess.DEVNULL, **kw)


def lines_of(p: subprocess.Popen, timeout: float) -> list[dict]:
    out, err = p.communicate(timeout=timeout)
    got = [json.loads(x) for x in out.splitlines() if x.startswith("{")]
    assert got, f"the OPC UA client printed nothing (exit {p.returncode}): {err[-2000:]}"
    return got


@pytest.fixture
def rig(procs, tmp_path):
    sim = Sim(procs, tmp_path / "rec", time_scale=3.0)
    port, opc = free_port(), free_port()
    d = sim.settings_dict(tmp_path / "data")
    d["server"].update(port=port, api_key=KEY)
    d["opcua"] = {"enabled": True, "endpoint": f"opc.tcp://127.0.0.1:{opc}/helixhost", "update_s": 0.25}
    cfg = tmp_path / "helixhost.yaml"
    cfg.write_text(yaml.safe_dump(d))
    daemon = start_daemon(procs, cfg, port, tmp_path / "daemon.log")
    api = Api(port)
    wait_until(lambda: api.call("GET", "/api/notify")["opcua"].get("running"), 60,
               lambda: f"the OPC UA server did not start: {api.call('GET', '/api/notify')['opcua']}")
    return sim, api, daemon, f"opc.tcp://127.0.0.1:{opc}/helixhost"


@pytest.mark.slow
def test_an_outside_client_browses_the_machine_and_watches_the_layer_rise(rig, tmp_path):
    sim, api, daemon, endpoint = rig
    mini = Machine.load("helix-mini")
    scratch = JobStore(tmp_path / "scratch.db", files_dir=tmp_path / "scratch")
    small_job(scratch, tmp_path, mini, height_mm=2.5)
    scratch.close()
    name = api.upload("small.stl", (tmp_path / "small.stl").read_bytes())
    jid = api.call("POST", "/api/jobs", {"file": name})["job"]["id"]
    watcher = client(endpoint, "legacy", KEY, "helix-mini", 120, until_stdin=True)
    seen = []                    # the job starts once the client has browsed and subscribed (it prints so)

    def read():
        for line in watcher.stdout:
            seen.append(line)
    import threading
    t = threading.Thread(target=read, daemon=True)
    t.start()
    wait_until(lambda: any('"subscribed"' in x or '"error"' in x for x in seen), 90,
               lambda: f"the OPC UA client did not subscribe: {seen}")
    api.call("POST", f"/api/jobs/{jid}/start")
    job = wait_job(api, jid, ("completed", "failed", "aborted", "interrupted"), 120, daemon)
    assert job["state"] == "completed", job
    # the end of the run reaches the client as a state change after Executing: then the watch may stop
    def run_ended():
        states = [g["value"] for g in map(json.loads, [x for x in list(seen) if x.startswith("{")])
                  if g.get("change") == "state"]
        return "Executing" in states and states[-1] != "Executing"
    wait_until(run_ended, 30, lambda: f"the OPC UA client never saw the run end: {seen[-5:]}")
    watcher.stdin.close()
    watcher.wait(90)
    t.join(10)
    got = [json.loads(x) for x in seen if x.startswith("{")]
    got = [g for g in got if "subscribed" not in g]
    assert "error" not in got[0], got[0]
    found = got[0]["found"]
    ns = found["namespaces"]
    assert found["technology"]["value"] == "BJT"
    assert ns[found["technology"]["ns"]] == "http://opcfoundation.org/UA/AdditiveManufacturing/"
    assert ns[found["state"]["ns"]] == "http://opcfoundation.org/UA/Machinery/"
    assert found["state"]["value"] in ("NotExecuting", "Executing")
    layers = [c["value"] for c in got if c.get("change") == "layer"]
    states = [c["value"] for c in got if c.get("change") == "state"]
    assert "Executing" in states, states
    assert layers == sorted(layers) and len(set(layers)) >= 3, layers       # it rose, revolution by revolution
    assert max(layers) >= (job.get("revolutions") or 4) - 2, (layers, job.get("revolutions"))
    assert got[-1] == {"done": True}


def test_anonymous_and_a_wrong_key_are_refused(rig):
    sim, api, daemon, endpoint = rig
    tries = (("-", "-"), ("legacy", "not-the-key-000000"), ("nobody", KEY))
    clients = [client(endpoint, user, pw, "helix-mini", 1) for user, pw in tries]     # three at once
    for (user, _), c in zip(tries, clients):
        got = lines_of(c, 60)
        assert "error" in got[-1], (user, got)
