"""Nothing is lost: kill -9 of the daemon mid-print and a restart resume with nothing printed twice and
nothing skipped; where resuming is not safe the machine stops and the job says exactly why."""
from __future__ import annotations

import asyncio
import json
import os
import signal
import time
import urllib.request
from pathlib import Path

import pytest
import yaml

from conftest import PYTHON, free_port, wait_port, wait_until
from driver_record import assert_fired_exactly, assert_fired_prefix, wait_record_written
from test_printer_hil import RecordWatcher, Sim, compare_records, small_job, wait_state
from helixhost.machine import Machine
from helixhost.printer import PrintController
from helixhost.store import JobStore

pytestmark = pytest.mark.timeout(240)
KEY = "test-key-0123456789"


class Api:
    def __init__(self, port: int):
        self.base = f"http://127.0.0.1:{port}"

    def call(self, method: str, path: str, body=None, timeout=30):
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base + path, data=data, method=method,
                                     headers={"X-Api-Key": KEY, "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:
                return json.loads(r.read() or b"{}")
        except urllib.error.HTTPError as e:
            raise AssertionError(f"{method} {path}: HTTP {e.code}: {e.read().decode(errors='replace')}") from None

    def upload(self, name: str, data: bytes) -> str:
        boundary = "helixhosttestboundary"
        body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"{name}\"\r\n"
                f"Content-Type: application/octet-stream\r\n\r\n").encode() + data + f"\r\n--{boundary}--\r\n".encode()
        req = urllib.request.Request(self.base + "/api/files", data=body, method="POST",
                                     headers={"X-Api-Key": KEY,
                                              "Content-Type": f"multipart/form-data; boundary={boundary}"})
        with urllib.request.urlopen(req, timeout=30) as r:
            out = json.loads(r.read())
        return out.get("file", {}).get("name") or out.get("name")


def start_daemon(procs, cfg: Path, port: int, log: Path):
    p = procs.start([PYTHON, "-m", "helixhost.cli", "serve", "--config", str(cfg)],
                    stdout=open(log, "ab"), stderr=open(log.with_suffix(".err"), "ab"))
    wait_port(port, 30, p)
    return p


def _killpg(pgid: int) -> None:
    try:
        os.killpg(pgid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def wait_job(api: Api, jid, states, timeout=60.0, proc=None) -> dict:
    t_end = time.monotonic() + timeout
    while True:
        job = api.call("GET", f"/api/jobs/{jid}")["job"]
        if job["state"] in states:
            return job
        assert time.monotonic() < t_end, f"job {jid} still {job['state']} ({job.get('message')})"
        if proc is not None:
            assert proc.poll() is None, "the daemon died"
        time.sleep(0.05)


def sliced_revs(rec: Path, timeout: float = 20.0) -> list[int]:
    """The revolutions the host recorded as sliced, once no ``rev_N.tmp.png`` is being written any more (the
    record writer renames each file into place; a listing mid-write saw 'rev_00012.tmp' and failed)."""
    def writing():      # a tmp file the killed daemon left behind stays for good: only fresh ones are writes
        return [p for p in (rec / "sliced").glob("*.tmp.png") if time.time() - p.stat().st_mtime < 3.0]
    wait_until(lambda: not writing(), timeout, f"{rec}/sliced: still writing")
    return sorted(int(p.name[4:-4]) for p in (rec / "sliced").glob("rev_*.png") if p.name[4:-4].isdigit())


def wait_machine_at_rest(sim, timeout: float = 30.0) -> dict:
    """After the host died: poll the simulator until its driver stopped firing (HOST_LOST, not ACTIVE) and its
    drive stands still (the comm watchdog's quick stop), instead of a fixed sleep; its status then."""
    def at_rest():
        s = sim.control(op="status")
        return s if s["inkjet"]["state"] != "ACTIVE" and abs(s["drive"]["velocity_rps"]) < 1e-3 else None
    return wait_until(at_rest, timeout, lambda: f"the machine still runs: {sim.control(op='status')['drive']}")


@pytest.mark.slow
def test_kill9_mid_print_and_restart_resumes_exactly(procs, tmp_path, request):
    mini = Machine.load("helix-mini")
    rec = tmp_path / "rec"
    sim = Sim(procs, rec, time_scale=4.0)
    watcher = RecordWatcher(rec)
    port = free_port()
    d = sim.settings_dict(tmp_path / "data", record_dir=str(rec))
    d["server"].update(port=port, api_key=KEY)
    cfg = tmp_path / "helixhost.yaml"
    cfg.write_text(yaml.safe_dump(d))
    daemon = start_daemon(procs, cfg, port, tmp_path / "daemon1.log")
    api = Api(port)
    # a few seconds of printing
    tmpstore = JobStore(tmp_path / "scratch.db", files_dir=tmp_path / "scratch")
    small = small_job(tmpstore, tmp_path, mini, height_mm=4.0)
    tmpstore.close()
    name = api.upload("small.stl", (tmp_path / "small.stl").read_bytes())
    jid = api.call("POST", "/api/jobs", {"file": name})["job"]["id"]
    api.call("POST", f"/api/jobs/{jid}/start")
    L = mini.lines_per_rev
    t_end = time.monotonic() + 60
    while True:
        st = api.call("GET", "/api/printer")
        pr = st.get("printer") or st.get("status") or st
        if (pr.get("last_fired") or -1) > 2 * L:
            assert pr["codec"] == 2 and pr["tile"]["uploads"] == 1, pr    # auto on the 1.1 simulator
            break
        assert time.monotonic() < t_end, f"printing did not get going: {st}"
        time.sleep(0.02)
    os.kill(daemon.pid, signal.SIGKILL)
    daemon.wait(10)
    # its pipeline workers (in its process group) outlive a kill -9 of the daemon alone, as they would
    # outside systemd: stop them when the test ends (procs only signals groups whose leader still runs)
    request.addfinalizer(lambda: _killpg(daemon.pid))
    s = wait_machine_at_rest(sim)   # the driver notices the host is gone, the drive's watchdog quick-stops
    daemon2 = start_daemon(procs, cfg, port, tmp_path / "daemon2.log")
    job = wait_job(api, jid, ("completed", "failed", "interrupted", "aborted"), 90, daemon2)
    assert job["state"] == "completed", job
    # the driver kept its drop tile across the host's death: the new daemon did not upload it again
    pr = api.call("GET", "/api/printer")
    assert pr["codec"] == 2 and pr["tile"]["uploads"] == 0 and pr["tile"]["skipped"] >= 1, pr["tile"]
    wait_record_written(sim)
    printed = watcher.stop()
    store = JobStore(tmp_path / "data" / "helixhost.db", files_dir=tmp_path / "data" / "files")
    revs = sliced_revs(rec)
    assert revs, "nothing recorded as sliced"
    eq = compare_records(rec, revs, printed)
    assert all(eq.values()), f"printed != sliced in revolutions {[n for n, v in eq.items() if not v]}"
    # the driver's own count: up to the kill each line fired once; the restarted daemon resumed at
    # last_fired + 1 and, in the end, every line of the job fired exactly once
    rep = next(json.loads(e["message"]) for e in store.events(jid, limit=1000) if e["kind"] == "report")
    killed_at = s["inkjet"]["last_fired"]
    assert rep["first_line"] + 2 * L < killed_at < rep["last_line"], (rep, killed_at)
    assert_fired_exactly(s["inkjet"], rep["first_line"], killed_at, job_id=jid)
    assert_fired_exactly(sim, rep["first_line"], rep["last_line"], job_id=jid)
    # with its host gone the driver stopped firing: host-quiet watchdog, or its buffer ran dry first;
    # either way latched as that fault
    assert s["inkjet"]["state"] in ("HOST_LOST", "UNDERRUN") and s["inkjet"]["state"] in s["inkjet"]["faults"], s
    try:
        rec_events = [e for e in store.events(jid, limit=500) if e["kind"] == "recovery"]
        assert rec_events and "after a restart" in rec_events[0]["message"]
    finally:
        store.close()


async def test_unsafe_recovery_stops_and_says_why(procs, tmp_path):
    """The store says a job was printing up to line X, but the driver knows nothing of it (it was
    restarted): the controller must not resume; the job is interrupted with the reason."""
    mini = Machine.load("helix-mini")
    sim = Sim(procs, tmp_path / "rec", time_scale=4.0)
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    job = small_job(store, tmp_path, mini, height_mm=1.0)
    store.set_state(job["id"], "printing", "printing from line 0")
    store.journal_write(job["id"], 5000)
    pc = PrintController(sim.settings(tmp_path), store, mini)
    await pc.start()
    try:
        j = store.get_job(job["id"])
        assert j["state"] == "interrupted"
        assert "driver" in j["message"] and "not resumed" in j["message"]
        assert pc.state == "idle" and pc.job_id is None
        # the operator may start it again by hand: it continues from the journal
        await pc.start_job(job["id"])
        await wait_state(pc, ("idle", "error"), 60)
        assert store.get_job(job["id"])["state"] == "completed", pc.message
        assert pc.last_report["first_line"] == 0 and pc.last_report["segments"] == 1
        # this driver fired the rest, from the journal's line + 1, each line once (0..5000 were printed before)
        assert_fired_exactly(sim, 5001, pc.info.last_line, job_id=job["id"])
    finally:
        await pc.close()
        store.close()


@pytest.mark.loop_strict
async def test_restart_while_paused_stays_paused_then_resumes_exactly(procs, tmp_path):
    """The daemon stops (close) while a job is paused; a new controller finds it paused, keeps it
    paused, and a resume finishes it with printed == sliced."""
    mini = Machine.load("helix-mini")
    rec = tmp_path / "rec"
    sim = Sim(procs, rec, time_scale=5.0)
    watcher = RecordWatcher(rec)
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    job = small_job(store, tmp_path, mini, height_mm=3.0)
    pc = PrintController(sim.settings(tmp_path), store, mini, record_dir=rec)
    await asyncio.sleep(0)         # the test's set-up ends this callback (see test_printer_hil.Rig.__aenter__)
    await pc.start()
    try:
        await pc.start_job(job["id"])
        t_end = time.monotonic() + 30
        while (pc.status()["last_fired"] or -1) < pc.info.first_line + mini.lines_per_rev:
            assert time.monotonic() < t_end and pc.state in ("printing", "starting"), pc.message
            await asyncio.sleep(0.01)
        last = await pc.pause()
        first = pc.info.first_line
    finally:
        await pc.close()
    assert store.get_job(job["id"])["state"] == "paused"
    assert assert_fired_prefix(sim, first, job_id=job["id"]) == last
    pc2 = PrintController(sim.settings(tmp_path), store, mini, record_dir=rec)
    await asyncio.sleep(0)
    await pc2.start()
    try:
        assert pc2.state == "paused" and pc2.job_id == job["id"], pc2.message
        await asyncio.sleep(0.3)
        assert pc2.status()["last_fired"] == last            # nothing fired while it stayed paused
        await pc2.resume()
        await wait_state(pc2, ("idle", "error"), 60)
        assert store.get_job(job["id"])["state"] == "completed", pc2.message
        info = pc2.info
        assert_fired_exactly(sim, first, info.last_line, job_id=job["id"])
        wait_record_written(sim)
        eq = compare_records(rec, range(info.revolutions.start, info.revolutions.stop), watcher.stop())
        assert all(eq.values()), f"printed != sliced in revolutions {[n for n, v in eq.items() if not v]}"
    finally:
        await pc2.close()
        store.close()
