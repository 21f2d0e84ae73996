"""Hardware in the loop: the inkjet driver reboots while a restarted daemon recovers (issue 12, chaos finding A).

kill -9 of the daemon mid-print, a new daemon started, and the simulated driver rebooted (control op
``reboot``) as soon as the new daemon is up and idle, before its recovery resumes the job. Before the fix
the recovery's ABORT (sent to stop the machine) carried the old boot's sequence number; the rebooted driver
took it as "discard every frame before that", acked the recovery's whole tile upload unrun, the upload was
never confirmed and the job ended ``failed``. Now: every line of the job fires exactly once (the driver's
own record, across both boots), the job never goes ``failed``, and the link does not call the rebooted driver
"the same" ("its state kept") after it saw the sequence reset."""
from __future__ import annotations

import json
import os
import signal
import threading
import time
import urllib.error
import urllib.request

import pytest
import yaml

from conftest import free_port
from driver_record import assert_fired_exactly
from test_printer_hil import Sim, small_job
from test_recovery_hil import KEY, Api, _killpg, start_daemon, wait_machine_at_rest
from helixhost.machine import Machine
from helixhost.store import JobStore

pytestmark = pytest.mark.timeout(300)


def _post_bg(api: Api, path: str, answers: list) -> None:
    """An operator's POST in a thread (start/resume answer only once streaming): its HTTP code kept."""
    def run():
        req = urllib.request.Request(api.base + path, data=b"{}", method="POST",
                                     headers={"X-Api-Key": KEY, "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=120) as r:
                answers.append((path, r.status, r.read()[:300]))
        except urllib.error.HTTPError as e:
            answers.append((path, e.code, e.read()[:300]))
        except OSError as e:
            answers.append((path, None, repr(e)))
    threading.Thread(target=run, daemon=True).start()


def _printer(api: Api) -> dict:
    st = api.call("GET", "/api/printer", timeout=5)
    return st.get("printer") or st.get("status") or st


@pytest.mark.slow
@pytest.mark.parametrize("moment", ["idle", "tile"])
def test_driver_reboot_while_the_restarted_daemon_recovers_fires_every_line_once(procs, tmp_path, request, moment):
    """``idle``: the reboot strikes as soon as the new daemon is up, before its recovery stops the machine
    (its ABORT then reached the rebooted driver); ``tile``: that, and a second reboot while the recovery
    uploads the drop tile again (its first segment pauses before streaming: the job must stay paused, not
    ``interrupted`` beside a live print task, and a resume finishes it)."""
    mini = Machine.load("helix-mini")
    L = mini.lines_per_rev
    rec = tmp_path / "rec"
    sim = Sim(procs, rec, time_scale=4.0)
    port = free_port()
    d = sim.settings_dict(tmp_path / "data", record_dir=str(rec), auto_resume_after_s=0.5, auto_resume_max=3)
    d["server"].update(port=port, api_key=KEY)
    cfg = tmp_path / "helixhost.yaml"
    cfg.write_text(yaml.safe_dump(d))
    daemon = start_daemon(procs, cfg, port, tmp_path / "daemon1.log")
    request.addfinalizer(lambda: _killpg(daemon.pid))
    api = Api(port)
    tmpstore = JobStore(tmp_path / "scratch.db", files_dir=tmp_path / "scratch")
    small_job(tmpstore, tmp_path, mini, height_mm=4.0)
    tmpstore.close()
    name = api.upload("small.stl", (tmp_path / "small.stl").read_bytes())
    jid = api.call("POST", "/api/jobs", {"file": name})["job"]["id"]
    api.call("POST", f"/api/jobs/{jid}/start")
    t_end = time.monotonic() + 90
    while (_printer(api).get("last_fired") or -1) <= 2 * L:
        assert time.monotonic() < t_end, f"printing did not get going: {_printer(api)}"
        time.sleep(0.02)
    os.kill(daemon.pid, signal.SIGKILL)
    daemon.wait(10)
    at_rest = wait_machine_at_rest(sim)
    killed_at = at_rest["inkjet"]["last_fired"]
    boot0 = at_rest["inkjet"]["boot_id"]

    # the new daemon: reboot the driver the moment it is up and idle, before its recovery resumes the job
    daemon2 = start_daemon(procs, cfg, port, tmp_path / "daemon2.log")
    request.addfinalizer(lambda: _killpg(daemon2.pid))
    t_end = time.monotonic() + 60
    while True:
        try:
            pr = _printer(api)
        except (AssertionError, OSError):
            pr = {}
        ps = pr.get("state")
        if ps in ("idle", "starting"):
            break
        assert time.monotonic() < t_end, f"the restarted daemon never came up idle: {ps}"
        assert daemon2.poll() is None, "the restarted daemon died"
        time.sleep(0.005)
    res = sim.control(op="reboot")["result"]
    assert res["previous_boot_id"] == boot0, res
    struck_in = ps
    boot_ids = [boot0, res["boot_id"]]
    if moment == "tile":
        t_end = time.monotonic() + 90
        while not ((pr := _printer(api)).get("state") == "starting"
                   and "uploading drop tile" in (pr.get("message") or "")):
            assert time.monotonic() < t_end, f"the recovery never uploaded the tile again: {pr.get('message')}"
            assert pr.get("state") != "printing", f"printing without a tile upload: {pr.get('message')}"
            time.sleep(0.005)
        boot_ids.append(sim.control(op="reboot")["result"]["boot_id"])

    # the operator: a paused job is resumed, an interrupted one started again; never `failed`
    answers, seen, acted = [], [], 0
    t_end = time.monotonic() + 180
    while True:
        job = api.call("GET", f"/api/jobs/{jid}")["job"]
        ps = _printer(api).get("state")
        if not seen or seen[-1] != (job["state"], ps):
            seen.append((job["state"], ps))
        assert job["state"] != "failed", f"job failed after a transient reboot: {job.get('message')} ({seen})"
        if job["state"] == "completed":
            break
        assert daemon2.poll() is None, "the restarted daemon died"
        assert time.monotonic() < t_end, f"job {jid} still {job['state']} ({job.get('message')}); {seen}; {answers}"
        if ps in ("paused", "idle") and job["state"] in ("paused", "interrupted") and \
                len(answers) == acted:      # the last action has answered
            acted += 1
            assert acted <= 5, f"more than 5 operator actions (resumes, starts, a fault reset): {answers}; {seen}"
            verb = "resume" if job["state"] == "paused" else "start"
            path = f"/api/jobs/{jid}/{verb}"
            if answers and answers[-1][1] == 409 and b"reset the fault" in answers[-1][2]:
                # what the refusal says to do first: the drive's comm watchdog tripped while no daemon ran (the
                # kill), and the recovery paused before its segment reset it (the tile upload met the reboot)
                path = "/api/printer/reset"
            _post_bg(api, path, answers)
            time.sleep(0.5)
        time.sleep(0.05)

    # judged by the driver's own record, across both boots: every line of the job once, none twice
    store = JobStore(tmp_path / "data" / "helixhost.db", files_dir=tmp_path / "data" / "files")
    try:
        rep = next(json.loads(e["message"]) for e in store.events(jid, limit=1000) if e["kind"] == "report")
    finally:
        store.close()
    st = assert_fired_exactly(sim, rep["first_line"], rep["last_line"], job_id=jid)
    boots = st["record"]["boots"]
    assert [b["boot_id"] for b in boots] == boot_ids, boots
    # the reboot struck before the restarted daemon fired anything: the first boot's part ends where the kill left it
    assert boots[0]["last_fired"] == killed_at, (boots, killed_at, struck_in)
    assert sum(b["firings"] for b in boots) == rep["last_line"] - rep["first_line"] + 1, boots
    # the link said the driver restarted, not "its state kept", once it had seen the sequence reset
    log2 = (tmp_path / "daemon2.log").read_text(errors="replace")
    assert "its state kept" not in log2, [ln for ln in log2.splitlines() if "reopened" in ln]
