"""The build record survives a daemon SIGKILL mid-print (issue 22): a marked job on the simulator, the daemon
killed with kill -9 while it prints and started again; the job completes, the serials are the ones given before
the kill, the record's binder per part adds up to the simulator's own drop count, it names the recovery and
the operator's key, every mark decodes from the driver's record, and the record is the same when asked again."""
from __future__ import annotations

import os
import signal
import time
import urllib.request

import pytest
import yaml

from conftest import free_port
from driver_record import assert_fired_exactly, wait_record_written
from test_marks_hil import check_pdf, marked_job, sim_drop_count
from test_printer_hil import Sim
from test_recovery_hil import KEY, Api, _killpg, start_daemon, wait_job, wait_machine_at_rest
from helixhost.machine import Machine
from helixhost.store import JobStore

pytest.importorskip("pylibdmtx.pylibdmtx", reason="libdmtx (apt libdmtx0b) + pylibdmtx read the marks back")
pytestmark = pytest.mark.timeout(400)


def get_bytes(api: Api, path: str) -> bytes:
    req = urllib.request.Request(api.base + path, headers={"X-Api-Key": KEY})
    with urllib.request.urlopen(req, timeout=120) as r:
        return r.read()


@pytest.mark.slow
def test_record_after_kill9_mid_print(procs, tmp_path, request):
    from helixhost.host.record.verify import printed_source, verify_marks
    mini = Machine.load("helix-mini")
    rec = tmp_path / "rec"
    sim = Sim(procs, rec, time_scale=4.0)
    port = free_port()
    d = sim.settings_dict(tmp_path / "data", record_dir=str(rec))
    d["server"].update(port=port, api_key=KEY)
    cfg = tmp_path / "helixhost.yaml"
    cfg.write_text(yaml.safe_dump(d))
    daemon = start_daemon(procs, cfg, port, tmp_path / "daemon1.log")
    api = Api(port)
    scratch = JobStore(tmp_path / "scratch.db", files_dir=tmp_path / "scratch")
    _, path = marked_job(scratch, tmp_path, parts=4)
    scratch.close()
    api.upload("tag.stl", (tmp_path / "tag.stl").read_bytes())
    name = api.upload("tags.yaml", (tmp_path / "tags.yaml").read_bytes())
    jid = api.call("POST", "/api/jobs", {"file": name})["job"]["id"]
    before = api.call("GET", f"/api/jobs/{jid}/parts")
    api.call("POST", f"/api/jobs/{jid}/start")
    L = mini.lines_per_rev
    t_end = time.monotonic() + 90
    while (api.call("GET", "/api/printer").get("last_fired") or -1) < 2 * L:
        assert time.monotonic() < t_end, "printing did not get going"
        time.sleep(0.02)
    os.kill(daemon.pid, signal.SIGKILL)
    daemon.wait(10)
    request.addfinalizer(lambda: _killpg(daemon.pid))
    wait_machine_at_rest(sim)
    daemon2 = start_daemon(procs, cfg, port, tmp_path / "daemon2.log")
    job = wait_job(api, jid, ("completed", "failed", "interrupted", "aborted"), 120, daemon2)
    assert job["state"] == "completed", job
    wait_record_written(sim)
    after = api.call("GET", f"/api/jobs/{jid}/parts")
    assert after["parts"] == before["parts"] and after["build"]["uuid"] == before["build"]["uuid"]
    t_end = time.monotonic() + 120
    while True:        # after a restart the ledger counts the lines fired before the kill in the background
        ans = api.call("GET", f"/api/jobs/{jid}/record", timeout=180)
        if ans["reproducible"]:
            break
        assert "fired ledger has counted" in ans["record"]["reproducible_why"], ans["record"]["reproducible_why"]
        assert time.monotonic() < t_end, ans["record"]["reproducible_why"]
        time.sleep(0.5)
    r = ans["record"]
    rep = next(e for e in r["events"] if e["kind"] == "end")
    assert_fired_exactly(sim, r["lines"]["first"], r["lines"]["last"], job_id=jid)
    assert rep["line"] == r["lines"]["last"]
    assert any(e["kind"] == "recovery" for e in r["events"]), [e["kind"] for e in r["events"]]
    assert r["operator"]["started_by"] == "legacy"             # the key that started it (server.api_key)
    assert sum(p["drops_fired"] for p in r["parts"]) == sim_drop_count(rec / "printed") > 0
    assert [p["serial"] for p in r["parts"]] == [p["serial"] for p in before["parts"]]
    # the record asked again is the same, byte for byte (and its sha256 in the audit trail twice)
    again = api.call("GET", f"/api/jobs/{jid}/record", timeout=180)
    assert again["sha256"] == ans["sha256"]
    pdf = get_bytes(api, f"/api/jobs/{jid}/record.pdf")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "record.pdf").write_bytes(pdf)
    check_pdf(tmp_path / "out" / "record.pdf", [p["serial"] for p in before["parts"]])
    store = JobStore(tmp_path / "data" / "helixhost.db", files_dir=tmp_path / "data" / "files")
    try:
        rows = verify_marks(store.get_job(jid), store.serials_get(jid), mini, path,
                            printed_source(rec / "printed", L, mini.num_nozzles))
        assert all(x["ok"] for x in rows) and len(rows) == 4, rows
        audit = [a for a in store.audit_list(50) if a["method"] == "RECORD"]
        # newest first: the two last GET .../record and the GET .../record.pdf wrote the same record
        assert len(audit) >= 3 and all(ans["sha256"]["record.json"] in a["detail"] for a in audit[:3]), audit[:3]
    finally:
        store.close()
