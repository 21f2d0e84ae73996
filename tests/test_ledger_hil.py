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
from test_recovery_hil import KEY, Api, _killpg, start_daemon, wait_job, wait_machine_at_rest
from helixhost.geometry.machine import Machine
from helixhost.host import ledger, materials
from helixhost.host.pipeline import image_to_levels
from helixhost.host.printing import PrintController
from helixhost.host.store import JobStore

pytestmark = pytest.mark.timeout(240)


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
    port = free = None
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
    api.call("POST", f"/api/jobs/{jid}/start")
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
        m = api.call("GET", "/api/materials")
        binder = next(x for x in m["materials"] if x["kind"] == "binder")
        assert binder["used"] == pytest.approx(fired["binder_pl"] * 1e-9, rel=1e-9), binder
        # a job that needs more binder than is on hand is refused, with the figures
        api.call("POST", "/api/materials/binder/set", {"amount": 0.0001})
        jid2 = api.call("POST", "/api/jobs", {"file": name})["job"]["id"]
        code, body = api.call_raw("POST", f"/api/jobs/{jid2}/start")
        assert code == 409 and body["error"]["code"] == "materials_short", body
        msg = body["error"]["message"]
        assert "binder" in msg and "0.00 ml on hand" in msg and "needs" in msg, msg
        short = body["error"]["short"]
        assert short[0]["kind"] == "binder" and short[0]["need"] > 0.0001
        assert api.call("GET", f"/api/jobs/{jid2}")["job"]["state"] == "queued"
    finally:
        store.close()
