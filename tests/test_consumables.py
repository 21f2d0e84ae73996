"""Consumables and maintenance (issue 23) without the machine: the ledger's arithmetic on exact counts, the
profile sections, head health, the start check over HTTP (refusal with figures, audited override, blocking
maintenance), /metrics, and the CLI on a data dir.  The drops the driver fires: tests/test_ledger_hil.py."""
from __future__ import annotations

import json
import logging
import subprocess

import aiohttp
import numpy as np
import pytest
import yaml
from aiohttp.test_utils import TestServer

from conftest import PYTHON
from test_api import KEY, SlowStartController, Harness, box_stl, make_settings, upload
from helixhost.config import ConfigError
from helixhost.geometry.machine import Machine
from helixhost.host import headhealth, ledger, maintenance, materials
from helixhost.host.api import API_KEY_APP, make_app
from helixhost.host.daemon import Engine
from helixhost.host.ledger_tally import Tally
from helixhost.host.logs import RingBufferHandler
from helixhost.host.store import JobStore

MINI = Machine.load("helix-mini")


def mini_with(**sections) -> Machine:
    d = yaml.safe_load(open(MINI.source))
    d.update(sections)
    return Machine.from_dict(d, source="<test profile>")


# -- the ledger's arithmetic ----------------------------------------------------------------------
class _Pipe:
    def __init__(self, machine, first_line):
        self.machine, self.exclusions = machine, []
        self.info = type("I", (), {"first_line": first_line})()


def test_ledger_counts_each_line_once_whatever_the_journal_steps(tmp_path):
    """Random drop levels for 3 revolutions, journalled in uneven steps (repeats, back steps, a re-handed
    revolution): the totals, per level, per part and per nozzle equal the direct sums of what fired."""
    m = MINI
    L, N = m.lines_per_rev, m.num_nozzles
    rng = np.random.default_rng(5)
    store = JobStore(tmp_path / "db.sqlite")
    job = store.create_job("builtin:propeller")
    jid = job["id"]
    feed = ledger.feed_for(store)
    first = 10 * L
    feed._meta[jid] = {"machine": m, "first_line": first, "pipe": _Pipe(m, first), "exclusions": ()}
    levels = {}
    for n in (10, 11, 12):
        lv = (rng.random((L, N)) < 0.02).astype(np.uint8) * rng.integers(1, 4, (L, N), dtype=np.uint8)
        levels[n] = lv
        t = Tally(m, n, first)
        for k0 in range(0, L, 2048):
            t.add(k0, lv[k0:k0 + 2048])
        feed.add(jid, type("R", (), {"counts": t.done()})())
    all_fired = np.concatenate([levels[n] for n in (10, 11, 12)])
    binder_ml = float(np.bincount(all_fired.ravel(), minlength=4) @ np.array(m.drop_volumes_pl)) * 1e-9
    materials.load(store, "binder", binder_ml * 1.05, lot="B-1")        # ends at 5 %: below its 10 % low mark
    steps = [first + 5, first + 5, first + 3000, first + 2999, first + L + 17, first + 2 * L - 1, first + 3 * L - 1]
    for s in steps:
        ledger.journal_write(store, jid, s)
        assert store.journal_read(jid) == s
    fired = np.concatenate([levels[n] for n in (10, 11, 12)])
    tot = ledger.job_totals(store, jid)
    assert tot["counted_to"] == first + 3 * L - 1 and tot["lines"] == 3 * L and tot["revolutions"] == 3
    want = np.bincount(fired.ravel(), minlength=4)
    assert tot["levels"][1:] == want[1:].tolist()
    assert tot["binder_ml"] == pytest.approx(float(want @ np.array(m.drop_volumes_pl)) * 1e-9, rel=1e-12)
    assert ledger.by_nozzle(store, jid) == np.count_nonzero(fired, axis=0).tolist()
    assert ledger.by_part(store, jid) == {1: {"drops": int(want[1:].sum()), "binder_ml": tot["binder_ml"]}}
    b = materials.get(store, "binder")
    assert b["on_hand"] == pytest.approx(binder_ml * 0.05) and b["low"]
    low = [e for e in store.events(jid) if e["kind"] == "material_low"]
    assert len(low) == 1 and "binder is low" in low[0]["message"], low
    use = {u["kind"]: u for u in materials.job_use(store, jid)}
    assert use["activator"]["lot"] is None and use["sand"]["used"] > 0            # used, though not loaded
    assert use["binder"] == {"kind": "binder", "lot": "B-1", "used": pytest.approx(binder_ml),
                                                "unit": "ml"}
    # the same line journalled again (a restart's recovery) counts nothing
    ledger.journal_write(store, jid, first + 3 * L - 1)
    assert ledger.job_totals(store, jid) == tot
    store.close()


def test_ledger_without_counts_writes_the_journal_alone(tmp_path):
    store = JobStore(tmp_path / "db.sqlite")
    jid = store.create_job("builtin:propeller")["id"]
    ledger.journal_write(store, jid, 1234)          # a job the ledger does not know: only the journal
    assert store.journal_read(jid) == 1234 and ledger.job_totals(store, jid) is None
    store.close()


# -- profile sections -------------------------------------------------------------------------------
@pytest.mark.parametrize("section, words", [
    ({"maintenance": [{"item": "wipe", "every": {"drops": 10, "weeks": 2}}]}, ["weeks", "unknown"]),
    ({"maintenance": [{"item": "wipe", "every": {}}]}, ["due by nothing"]),
    ({"maintenance": [{"item": "wipe", "every": {"days": 1}}, {"item": "wipe", "every": {"days": 2}}]}, ["twice"]),
    ({"maintenance": [{"item": "wipe", "head": 5, "every": {"days": 1}}]}, ["head", "out of range"]),
    ({"recoating": {"overfill": 0.5}}, ["recoating.overfill", "out of range"]),
    ({"head_health": {"warn_blow": 7}}, ["warn_blow", "unknown"]),
])
def test_service_sections_refuse_bad_input_naming_the_key(section, words):
    with pytest.raises(ConfigError) as e:
        mini_with(**section)
    assert all(w in str(e.value) for w in words), str(e.value)


def test_sand_per_revolution_is_the_spread_annulus():
    rec = MINI.service["recoating"]
    want = np.pi * (MINI.r_max_mm ** 2 - MINI.r_min_mm ** 2) * MINI.layer_mm * rec.overfill
    assert rec.sand_mm3_per_rev(MINI) == pytest.approx(want)
    assert rec.sand_kg_per_rev(MINI) == pytest.approx(want * 1e-3 * rec.bulk_density_g_cm3 * 1e-3)


# -- head health ------------------------------------------------------------------------------------
def test_head_health_mapping_trend_and_warnings(tmp_path):
    assert [headhealth.score(k, 430) for k in (0, 2, 3, 22)] == [10, 10, 9, 0]
    store = JobStore(tmp_path / "db.sqlite")
    h0 = MINI.heads[0]
    headhealth.record_check(store, MINI, [], by="t")
    headhealth.record_check(store, MINI, list(range(h0.first, h0.first + 3)), by="t")
    h = headhealth.health(store, MINI)
    assert h[0]["score"] == 9 and h[0]["trend"] == -1 and h[1]["score"] == 10
    assert any("fell from 10 to 9" in w for w in h[0]["warnings"]) and not h[1]["warnings"]
    headhealth.record_check(store, MINI, list(range(h0.first, h0.first + 20)), by="t")   # 4.7 %: past 3 %
    h = headhealth.health(store, MINI)
    assert h[0]["score"] == 1 and h[0]["history"] == [10, 9, 1]
    assert any("below 7" in w for w in h[0]["warnings"]) and any("density compensation" in w for w in h[0]["warnings"])
    store.close()


def test_two_first_readers_of_the_plan_agree_and_no_use_is_negative(tmp_path, monkeypatch):
    """CI found a card reading "ok -9.9e-8 / 1e-7 days": two dashboard refreshes read a new item's plan at once;
    the one whose counters were taken first read the other's later "first seen" baseline. Forced here: reader A
    takes its counters, then reader B reads the whole plan a moment later, then A goes on."""
    m = mini_with(maintenance=[{"item": "wipe", "every": {"days": 1.0}}])
    store = JobStore(tmp_path / "db.sqlite")
    real, clock = maintenance.counters, [1000.0]
    monkeypatch.setattr(maintenance.time, "time", lambda: clock[0])

    def a_then_b(store_, machine):
        cur = real(store_, machine)                 # A's counters at t = 1000
        monkeypatch.setattr(maintenance, "counters", real)
        clock[0] = 1000.5
        b = maintenance.plan(store_, machine)       # B sees the item first, at t = 1000.5
        assert b[0]["limits"][0]["used"] == 0.0
        return cur
    monkeypatch.setattr(maintenance, "counters", a_then_b)
    a = maintenance.plan(store, m)[0]["limits"][0]
    assert a["used"] == 0.0 and a["left"] == 1.0, a
    rows = store._db.execute("SELECT COUNT(*) FROM maintenance_log WHERE item='wipe'").fetchone()[0]
    assert rows == 1, f"{rows} first-seen baselines for one item"
    clock[0] = 1000.5 + 86400 * 1.5                 # a day and a half on: overdue for every reader
    p = maintenance.plan(store, m)[0]
    assert p["state"] == "overdue" and abs(p["fraction"] - 1.5) < 1e-9, p
    store.close()


# -- over HTTP ----------------------------------------------------------------------------------------
@pytest.fixture
async def hc(tmp_path):
    machine = mini_with(maintenance=[{"item": "head-wipe", "every": {"days": 1}},
                                     {"item": "hopper", "every": {"jobs": 1e-9}, "blocking": True}])
    settings = make_settings(tmp_path)
    store = JobStore(tmp_path / "helixhost.db")
    ring = RingBufferHandler(100)
    logging.getLogger("helixhost").addHandler(ring)
    engine = Engine(settings, store, machine, factory=SlowStartController)
    app = make_app(settings, store, KEY, machine=machine, engine=engine, ring=ring)
    srv = TestServer(app, host="127.0.0.1", port=0)
    await srv.start_server()
    await engine.start()
    yield Harness(srv, store, app[API_KEY_APP])
    await engine.close()
    await srv.close()
    store.close()
    logging.getLogger("helixhost").removeHandler(ring)


async def test_start_refused_with_figures_then_override_audited(hc):
    async with hc.session() as s:
        r = await s.post("/api/materials/binder/load", json={"amount": 0.001, "lot": "B-9"})
        assert r.status == 200, await r.text()
        r = await s.post("/api/materials/sand/load", json={"amount": 100, "lot": "S-1"})
        assert r.status == 200
        r = await s.post("/api/maintenance/hopper/done", json={"note": "cleaned"})     # not blocking now
        assert r.status == 200, await r.text()
        name = (await upload(s, "cube.stl", box_stl(10.0)))[1]["file"]["name"]
        jid = (await (await s.post("/api/jobs", json={"file": name})).json())["job"]["id"]
        r = await s.post(f"/api/jobs/{jid}/start")
        body = await r.json()
        assert r.status == 409 and body["error"]["code"] == "materials_short", body
        short = body["short"]
        assert [x["kind"] for x in short] == ["binder"] and short[0]["on_hand"] == pytest.approx(0.001)
        est = (await (await s.get(f"/api/jobs/{jid}/estimate")).json())["estimate"]
        assert short[0]["need"] == pytest.approx(est["binder_ml"], rel=1e-6) and est["binder_ml"] > 0.001
        assert f"needs {est['binder_ml']:.2f} ml, 0.00 ml on hand" in body["error"]["message"]
        assert (await (await s.get(f"/api/jobs/{jid}")).json())["job"]["state"] == "queued"
        r = await s.post(f"/api/jobs/{jid}/start", json={"override": True})
        assert r.status in (200, 202), await r.text()
        audit = (await (await s.get("/api/audit?limit=20")).json())["audit"]
        ov = [a for a in audit if a["path"].endswith("#override")]
        assert ov and json.loads(ov[0]["detail"])["short"][0]["kind"] == "binder"
        ev = hc.store.events(jid)
        assert any(e["kind"] == "materials_override" for e in ev)


async def test_blocking_item_overdue_refuses_the_start(hc):
    async with hc.session() as s:
        hc.store._db.execute("SELECT 1")
        plan = (await (await s.get("/api/maintenance")).json())["maintenance"]
        # one job counted by the ledger makes the hopper (every 1e-9 jobs) overdue
        hc.store._db.execute("INSERT INTO ledger_jobs (job_id, machine, first_line, counted_to, nozzle_to, lines) "
                             "VALUES (99, ?, 0, 10, -1, 11)", (hc.api.machine_profile().name,))
        plan = (await (await s.get("/api/maintenance")).json())["maintenance"]
        hop = next(p for p in plan if p["item"] == "hopper")
        assert hop["state"] == "overdue" and hop["blocking"]
        name = (await upload(s, "cube.stl", box_stl(10.0)))[1]["file"]["name"]
        jid = (await (await s.post("/api/jobs", json={"file": name})).json())["job"]["id"]
        r = await s.post(f"/api/jobs/{jid}/start")
        body = await r.json()
        assert r.status == 409 and body["error"]["code"] == "maintenance_overdue" and body["items"] == ["hopper"]
        assert "hopper" in body["error"]["message"] and "maintenance done" in body["error"]["message"]
        r = await s.post("/api/maintenance/hopper/done", json={"note": "emptied"})
        assert r.status == 200
        r = await s.post(f"/api/jobs/{jid}/start")
        assert r.status in (200, 202), await r.text()
        r = await s.post("/api/maintenance/nothing/done")
        assert r.status == 404 and "head-wipe" in (await r.json())["error"]["message"]
        text = await (await s.get("/metrics")).text()
        assert 'helixhost_maintenance_due_ratio{item="hopper"}' in text
        assert 'helixhost_head_health{head="0"} 10' in text


async def test_viewer_cannot_load_materials_and_bad_amounts_are_named(hc):
    from helixhost.host.access import add_key
    viewer, _ = add_key(hc.store, "v", "viewer")
    operator, _ = add_key(hc.store, "o", "operator")
    async with hc.session(viewer) as s:
        r = await s.post("/api/materials/binder/load", json={"amount": 5})
        assert r.status == 403
        assert (await s.get("/api/consumables")).status == 200
    async with hc.session(operator) as s:
        r = await s.post("/api/materials/binder/load", json={"amount": -5})
        assert r.status == 400 and ">= 0" in (await r.json())["error"]["message"]
        r = await s.post("/api/materials/glue/load", json={"amount": 5})
        assert r.status == 404 and "binder, sand, activator" in (await r.json())["error"]["message"]
        r = await s.post("/api/materials/binder/set", json={"amount": 5})
        assert r.status == 403                                   # a correction is the admin's


# -- CLI ----------------------------------------------------------------------------------------------
def test_cli_materials_and_maintenance_on_a_data_dir(tmp_path):
    JobStore(tmp_path / "helixhost.db").close()

    def cli(*a):
        p = subprocess.run([PYTHON, "-m", "helixhost.cli", *a, "--data-dir", str(tmp_path)], capture_output=True,
                           text=True, timeout=60)
        return p.returncode, p.stdout + p.stderr
    rc, out = cli("materials", "load", "binder", "1500", "--lot", "B-77")
    assert rc == 0 and "1500.00 ml on hand (lot B-77)" in out, out
    rc, out = cli("materials", "list")
    assert rc == 0 and "binder" in out and "B-77" in out and "sand       not loaded" in out, out
    rc, out = cli("maintenance", "list")
    assert rc == 0 and "head-wipe" in out and "screw-lube" in out, out
    rc, out = cli("maintenance", "done", "head-wipe", "--note", "wiped")
    assert rc == 0 and "head-wipe: done" in out, out
    rc, out = cli("maintenance", "done", "nope")
    assert rc == 2 and "no maintenance item 'nope'" in out, out
    store = JobStore(tmp_path / "helixhost.db")
    try:
        log = maintenance.log(store)
        assert log[0]["item"] == "head-wipe" and log[0]["note"] == "wiped" and log[0]["by"].startswith("cli:")
        assert any(a["path"] == "maintenance done head-wipe" for a in store.audit_list(10))
        assert materials.get(store, "binder")["on_hand"] == 1500.0
    finally:
        store.close()
