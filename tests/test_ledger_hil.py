"""The fired ledger judged by the simulated driver's own record (issue 23): the binder counted equals the
drops the simulator fired (its printed/ PNGs) times the profile's drop volumes, per nozzle too; a kill -9 of
the daemon mid-print and a restart count nothing twice and lose nothing; a job that needs more binder than
is on hand is refused with the figures."""
from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import wait_until
from driver_record import assert_fired_exactly, wait_record_written
from test_printer_hil import Sim, small_job, wait_state
from test_recovery_hil import KEY, Api as _Api, _killpg, start_daemon, wait_job, wait_machine_at_rest
from helixhost.geometry.machine import Machine
from helixhost.host import ledger, materials
from helixhost.host.pipeline import image_to_levels
from helixhost.host.printing import PrintController
from helixhost.host.store import JobStore

pytestmark = pytest.mark.timeout(240)


class Api(_Api):
    def call_raw(self, method: str, path: str, body=None, timeout=60):
        """(status, JSON body) without raising on an HTTP error."""
        import json
        import urllib.error
        import urllib.request
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base + path, data=data, method=method,
                                     headers={"X-Api-Key": KEY, "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:
                return r.status, json.loads(r.read() or b"{}")
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read() or b"{}")


def fired_by_driver(rec: Path, machine: Machine, revs) -> dict:
    """What the simulator's record says it fired: drops per level, per nozzle, binder (pl)."""
    from PIL import Image
    lv_count = np.zeros(1 << machine.bits_per_pixel, dtype=np.int64)
    per_nozzle = np.zeros(machine.num_nozzles, dtype=np.int64)
    for n in revs:
        p = rec / "printed" / f"rev_{n:05d}.png"
        assert p.is_file(), f"the simulator wrote no {p}"
        lv = image_to_levels(np.asarray(Image.open(p)), machine.bits_per_pixel)      # (L, N)
        lv_count += np.bincount(lv.ravel(), minlength=len(lv_count))
        per_nozzle += np.count_nonzero(lv, axis=0)
    vol = np.asarray(machine.drop_volumes_pl, dtype=float)
    return {"levels": lv_count, "drops": int(lv_count[1:].sum()), "binder_pl": float(lv_count @ vol),
            "nozzles": per_nozzle}


def assert_ledger_matches(store, jid, fired: dict) -> None:
    tot = ledger.job_totals(store, jid)
    assert tot is not None, "the ledger counted nothing"
    assert tot["levels"][1:] == fired["levels"][1:].tolist(), (tot, fired["levels"])
    assert tot["drops"] == fired["drops"] > 0
    assert tot["binder_ml"] == pytest.approx(fired["binder_pl"] * 1e-9, rel=1e-12)
    assert ledger.by_nozzle(store, jid) == fired["nozzles"].tolist()
    parts = ledger.by_part(store, jid)
    assert sum(p["drops"] for p in parts.values()) == fired["drops"]


@pytest.mark.parametrize("codec", [1, "auto"])
async def test_binder_counted_is_what_the_driver_fired(procs, tmp_path, codec):
    mini = Machine.load("helix-mini")
    rec = tmp_path / "rec"
    sim = Sim(procs, rec, time_scale=5.0)
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    materials.load(store, "binder", 500.0, lot="B-1")
    materials.load(store, "sand", 50.0, lot="S-7")
    pc = PrintController(sim.settings(tmp_path, codec=codec), store, mini, record_dir=rec)
    await pc.start()
    try:
        job = small_job(store, tmp_path, mini)
        await pc.start_job(job["id"])
        await wait_state(pc, ("idle", "error"), 60)
        assert pc.state == "idle", pc.message
        assert_fired_exactly(sim, pc.info.first_line, pc.info.last_line, job_id=job["id"])
        wait_record_written(sim)
        revs = range(pc.info.revolutions.start, pc.info.revolutions.stop)
        fired = fired_by_driver(rec, mini, revs)
        await pc.storeguard.settle(5.0)
        assert_ledger_matches(store, job["id"], fired)
        tot = ledger.job_totals(store, job["id"])
        assert tot["counted_to"] == pc.info.last_line and tot["revolutions"] == len(revs)
        # materials went down by exactly that
        b = materials.get(store, "binder")
        assert b["used"] == pytest.approx(fired["binder_pl"] * 1e-9, rel=1e-9) and b["lot"] == "B-1"
        s = materials.get(store, "sand")
        assert s["used"] == pytest.approx(len(revs) * mini.service["recoating"].sand_kg_per_rev(mini), rel=1e-9)
        use = {u["kind"]: u for u in materials.job_use(store, job["id"])}
        assert use["binder"]["lot"] == "B-1" and use["sand"]["lot"] == "S-7"
        lt = ledger.machine_totals(store, mini.name)
        assert lt["drops"] == fired["drops"] and lt["nozzles"] == fired["nozzles"].tolist()
    finally:
        await pc.close()
        store.close()


@pytest.mark.slow
def test_kill9_mid_print_counts_nothing_twice(procs, tmp_path, request):
    """SIGKILL of the daemon mid-print, a restart: the ledger equals the driver's record exactly."""
    mini = Machine.load("helix-mini")
    rec = tmp_path / "rec"
    sim = Sim(procs, rec, time_scale=4.0)
    from conftest import free_port
    port = free_port()
    d = sim.settings_dict(tmp_path / "data", record_dir=str(rec))
    d["server"].update(port=port, api_key=KEY)
    cfg = tmp_path / "helixhost.yaml"
    cfg.write_text(yaml.safe_dump(d))
    daemon = start_daemon(procs, cfg, port, tmp_path / "daemon1.log")
    api = Api(port)
    api.call("POST", "/api/materials/binder/load", {"amount": 1000, "lot": "B-42"})
    api.call("POST", "/api/materials/sand/load", {"amount": 80, "lot": "S-3"})
    scratch = JobStore(tmp_path / "scratch.db", files_dir=tmp_path / "scratch")
    small_job(scratch, tmp_path, mini, height_mm=4.0)
    scratch.close()
    name = api.upload("small.stl", (tmp_path / "small.stl").read_bytes())
    jid = api.call("POST", "/api/jobs", {"file": name})["job"]["id"]
    code, body = api.call_raw("POST", f"/api/jobs/{jid}/start", timeout=120)   # the estimate first: materials
    assert code in (200, 202), body
    L = mini.lines_per_rev
    wait_until(lambda: (api.call("GET", "/api/printer").get("last_fired") or -1) > 2 * L, 60, "printing did not go")
    os.kill(daemon.pid, signal.SIGKILL)
    daemon.wait(10)
    request.addfinalizer(lambda: _killpg(daemon.pid))
    s = wait_machine_at_rest(sim)
    killed_at = s["inkjet"]["last_fired"]
    daemon2 = start_daemon(procs, cfg, port, tmp_path / "daemon2.log")
    job = wait_job(api, jid, ("completed", "failed", "interrupted", "aborted"), 90, daemon2)
    assert job["state"] == "completed", job
    wait_record_written(sim)
    store = JobStore(tmp_path / "data" / "helixhost.db", files_dir=tmp_path / "data" / "files")
    try:
        import json
        rep = next(json.loads(e["message"]) for e in store.events(jid, limit=1000) if e["kind"] == "report")
        assert rep["first_line"] + 2 * L < killed_at < rep["last_line"], (rep, killed_at)
        assert_fired_exactly(sim, rep["first_line"], rep["last_line"], job_id=jid)
        revs = range(rep["first_line"] // L, rep["last_line"] // L + 1)
        fired = fired_by_driver(rec, mini, revs)

        def counted():
            t = ledger.job_totals(store, jid)
            return t if t and t["counted_to"] == rep["last_line"] else None
        wait_until(counted, 30, lambda: f"the ledger did not reach the last line: {ledger.job_totals(store, jid)}")
        assert_ledger_matches(store, jid, fired)
        # the lines fired after the last journal write before the kill were counted by the restarted daemon
        log2 = (tmp_path / "daemon2.log").read_text() + (tmp_path / "daemon2.err").read_text()
        assert "fired before the restart" in log2, log2[-2000:]
        m = api.call("GET", "/api/materials")
        binder = next(x for x in m["materials"] if x["kind"] == "binder")
        assert binder["used"] == pytest.approx(fired["binder_pl"] * 1e-9, rel=1e-9), binder
        # a job that needs more binder than is on hand is refused, with the figures
        api.call("POST", "/api/materials/binder/set", {"amount": 0.0001})
        jid2 = api.call("POST", "/api/jobs", {"file": name})["job"]["id"]
        code, body = api.call_raw("POST", f"/api/jobs/{jid2}/start", timeout=120)
        assert code == 409 and body["error"]["code"] == "materials_short", body
        msg = body["error"]["message"]
        assert "binder" in msg and "0.00 ml on hand" in msg and "needs" in msg, msg
        short = body["short"]
        assert short[0]["kind"] == "binder" and short[0]["need"] > 0.0001
        assert api.call("GET", f"/api/jobs/{jid2}")["job"]["state"] == "queued"
    finally:
        store.close()


async def test_abort_mid_revolution_counts_exactly_what_fired(procs, tmp_path):
    """An abort stops mid-revolution (mid-chunk): binder exact at once, per nozzle exact once settled."""
    mini = Machine.load("helix-mini")
    rec = tmp_path / "rec"
    sim = Sim(procs, rec, time_scale=2.0)
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    pc = PrintController(sim.settings(tmp_path, codec="auto"), store, mini, record_dir=rec)
    await pc.start()
    try:
        job = small_job(store, tmp_path, mini, height_mm=4.0)
        await pc.start_job(job["id"])
        L = mini.lines_per_rev
        import asyncio
        while (pc._read_last_fired() or -1) < pc.info.first_line + L + L // 3:
            await asyncio.sleep(0.02)
        await pc.abort()
        await wait_state(pc, ("idle", "error"), 30)
        assert store.get_job(job["id"])["state"] == "aborted"
        wait_record_written(sim)
        st = sim.control(op="status")["inkjet"]
        last = st["last_fired"]
        assert_fired_exactly(st, pc.info.first_line, last, job_id=job["id"])
        fired = fired_by_driver(rec, mini, range(pc.info.first_line // L, last // L + 1))

        def settled():
            t = ledger.job_totals(store, job["id"])
            return t if t and t["counted_to"] == last and t["nozzle_to"] == last else None
        wait_until(settled, 60, lambda: f"not settled: {ledger.job_totals(store, job['id'])}, last fired {last}")
        assert last % L != L - 1                     # it did stop mid-revolution
        assert_ledger_matches(store, job["id"], fired)
    finally:
        await pc.close()
        store.close()
