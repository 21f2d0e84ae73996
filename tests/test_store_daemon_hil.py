"""Hardware in the loop, the daemon as its own process (issue 12, s12h: store robustness).

- The data dir fills (RLIMIT_FSIZE 0 on the daemon, as the chaos harness does) mid-print: the job pauses with
  the writes it could not make kept in memory only; the daemon is then SIGKILLed (those writes die with it),
  the disk is freed (a new process), and the restarted daemon recovers the job from the driver's own record:
  the job completes, every line fired exactly once by the driver's record, the store's integrity check ok.
- Another process holds the SQLite file in BEGIN EXCLUSIVE for 3 s mid-print: the API's status
  (GET /api/printer) answers within 0.5 s throughout, a request that must write (POST /api/jobs) answers 503
  naming the database and the lock within its bound, and the print ends with every line exactly once.
"""
from __future__ import annotations

import importlib.util
import json
import os
import resource
import signal
import sqlite3
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
import yaml

from conftest import PYTHON, free_port
from driver_record import assert_fired_exactly, assert_fired_prefix
from helixhost.host.store_calls import API_BUSY_MS
from helixhost.machine import Machine
from helixhost.store import JobStore
from test_printer_hil import Sim, small_job
from test_recovery_hil import KEY, Api, _killpg, start_daemon, wait_job

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]


def integrity(path) -> str:
    c = sqlite3.connect(path)
    try:
        return c.execute("PRAGMA integrity_check").fetchone()[0]
    finally:
        c.close()


def printer(api: Api) -> dict:
    st = api.call("GET", "/api/printer")
    return st.get("printer") or st.get("status") or st


def setup(procs, tmp_path, time_scale=4.0, height_mm=4.0):
    mini = Machine.load("helix-mini")
    sim = Sim(procs, tmp_path / "rec", time_scale=time_scale)
    port = free_port()
    d = sim.settings_dict(tmp_path / "data")
    d["server"].update(port=port, api_key=KEY)
    cfg = tmp_path / "helixhost.yaml"
    cfg.write_text(yaml.safe_dump(d))
    daemon = start_daemon(procs, cfg, port, tmp_path / "daemon1.log")
    api = Api(port)
    scratch = JobStore(tmp_path / "scratch.db", files_dir=tmp_path / "scratch")
    small_job(scratch, tmp_path, mini, height_mm=height_mm)
    scratch.close()
    name = api.upload("small.stl", (tmp_path / "small.stl").read_bytes())
    jid = api.call("POST", "/api/jobs", {"file": name})["job"]["id"]
    return mini, sim, cfg, port, daemon, api, jid


def wait_fired(api: Api, line: int, timeout=60.0) -> dict:
    t_end = time.monotonic() + timeout
    while True:
        pr = printer(api)
        if (pr.get("last_fired") or -1) > line:
            return pr
        assert time.monotonic() < t_end, f"printing did not get past line {line}: {pr}"
        time.sleep(0.02)


def report_of(db, jid) -> dict:
    store = JobStore(db, files_dir=db.parent / "files")
    try:
        return next(json.loads(e["message"]) for e in store.events(jid, limit=1000) if e["kind"] == "report")
    finally:
        store.close()


def test_daemon_killed_while_the_disk_is_full_recovers_to_exactly_once(procs, tmp_path, request):
    mini, sim, cfg, port, daemon, api, jid = setup(procs, tmp_path)
    request.addfinalizer(lambda: _killpg(daemon.pid))
    db = tmp_path / "data" / "helixhost.db"
    api.call("POST", f"/api/jobs/{jid}/start")
    L = mini.lines_per_rev
    wait_fired(api, 2 * L)
    _soft, hard = resource.prlimit(daemon.pid, resource.RLIMIT_FSIZE)
    resource.prlimit(daemon.pid, resource.RLIMIT_FSIZE, (0, hard))     # the data dir is full for the daemon
    t_end = time.monotonic() + 30
    while True:
        pr = printer(api)
        if pr.get("state") == "paused":
            break
        assert pr.get("state") in ("printing", "pausing"), pr
        assert time.monotonic() < t_end, f"the job did not pause on the full disk: {pr}"
        time.sleep(0.05)
    assert pr.get("store_problem") and pr.get("store_pending") is True, pr
    time.sleep(0.5)
    paused_at = assert_fired_prefix(sim, 0, job_id=jid, may_be_empty=True)
    # what the store holds: the pause never reached it (kept in the daemon's memory only)
    c = sqlite3.connect(db)
    state, = c.execute("SELECT state FROM jobs WHERE id=?", (jid,)).fetchone()
    row = c.execute("SELECT abs_line FROM journal WHERE job_id=?", (jid,)).fetchone()
    c.close()
    assert state == "printing", state
    journal = None if row is None else row[0]
    assert journal is None or journal <= paused_at, (journal, paused_at)
    # SIGKILL: the kept writes die with the process; the disk is "freed" (the new process has no limit)
    os.kill(daemon.pid, signal.SIGKILL)
    daemon.wait(10)
    time.sleep(1.5)
    daemon2 = start_daemon(procs, cfg, port, tmp_path / "daemon2.log")
    request.addfinalizer(lambda: _killpg(daemon2.pid))
    job = wait_job(api, jid, ("completed", "failed", "interrupted", "aborted", "paused"), 120, daemon2)
    for _ in range(3):           # a loaded machine may pause for an underrun: the operator resumes
        if job["state"] != "paused":
            break
        api.call("POST", f"/api/jobs/{jid}/resume")
        job = wait_job(api, jid, ("completed", "failed", "interrupted", "aborted", "paused"), 120, daemon2)
    assert job["state"] == "completed", job
    rep = report_of(db, jid)
    assert rep["first_line"] < paused_at < rep["last_line"], (rep, paused_at)
    assert_fired_exactly(sim, rep["first_line"], rep["last_line"], job_id=jid)
    daemon2.send_signal(signal.SIGTERM)
    daemon2.wait(30)
    assert integrity(db) == "ok"


def _locker_script() -> str:
    """The lock holder of bench/bench_store_lock.py (a separate process holding BEGIN EXCLUSIVE)."""
    spec = importlib.util.spec_from_file_location("bench_store_lock", ROOT / "bench" / "bench_store_lock.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.LOCKER


def timed(api: Api, method, path, body=None, timeout=10):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(api.base + path, data=data, method=method,
                                 headers={"X-Api-Key": KEY, "Content-Type": "application/json"})
    t0 = time.monotonic()
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            code, out = r.status, json.loads(r.read() or b"{}")
    except urllib.error.HTTPError as e:
        code, out = e.code, json.loads(e.read() or b"{}")
    return time.monotonic() - t0, code, out


def test_locked_database_never_freezes_the_api(procs, tmp_path, request):
    mini, sim, cfg, port, daemon, api, jid = setup(procs, tmp_path, time_scale=3.0)
    request.addfinalizer(lambda: _killpg(daemon.pid))
    db = tmp_path / "data" / "helixhost.db"
    api.call("POST", f"/api/jobs/{jid}/start")
    wait_fired(api, mini.lines_per_rev)
    locker = procs.start([PYTHON, "-c", _locker_script(), str(db), "3.0"], stdout=subprocess.PIPE, text=True)
    assert locker.stdout.readline().strip() == "locked"
    t_lock = time.monotonic()
    worst, n, posted = 0.0, 0, None
    while time.monotonic() - t_lock < 3.2:
        dt, code, out = timed(api, "GET", "/api/printer")
        assert code == 200, (code, out)
        worst, n = max(worst, dt), n + 1
        if posted is None and time.monotonic() - t_lock > 0.5:
            posted = timed(api, "POST", "/api/jobs", {"file": "small.stl"})
        time.sleep(0.05)
    locker.wait(10)
    # a GET that waited on the lock would take the store's whole busy bound (or the lock's 3 s); how fast it
    # answers under no lock contention is bench/'s (timing claims live in benchmarks, issue 20)
    assert worst < API_BUSY_MS / 1000, f"GET /api/printer took {worst:.2f} s with the database locked ({n} requests)"
    dt, code, out = posted
    assert code == 503, (dt, code, out)     # answered while the lock held (2.5 s more of it): it did not wait it out
    msg = out["error"]["message"]
    assert "locked" in msg and str(db) in msg, msg
    # once the lock is gone the same request goes through
    dt, code, out = timed(api, "POST", "/api/jobs", {"file": "small.stl"})
    assert code in (200, 201) and out["job"]["state"] == "queued", (code, out)
    job = wait_job(api, jid, ("completed", "failed", "interrupted", "aborted", "paused"), 120, daemon)
    for _ in range(3):           # a lock past the journal's margin (or an underrun) pauses: the operator resumes
        if job["state"] != "paused":
            break
        api.call("POST", f"/api/jobs/{jid}/resume")
        job = wait_job(api, jid, ("completed", "failed", "interrupted", "aborted", "paused"), 120, daemon)
    assert job["state"] == "completed", job
    rep = report_of(db, jid)
    assert_fired_exactly(sim, rep["first_line"], rep["last_line"], job_id=jid)
    print(f"GET /api/printer during a 3 s lock: {n} requests, worst {worst * 1000:.0f} ms; "
          f"POST /api/jobs: 503 in {posted[0]:.2f} s")
    daemon.send_signal(signal.SIGTERM)
    daemon.wait(30)
    assert integrity(db) == "ok"
