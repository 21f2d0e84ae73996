"""``GET /metrics`` of a real ``helixhost serve`` printing on a real ``helixhost-sim`` (separate processes,
loopback): parsed with prometheus_client's own parser, values judged against the simulator's own status
(control port), access by viewer key and by scrape token, faults by kind after an injected drive fault."""
from __future__ import annotations

import asyncio
import json
import math
import signal
import subprocess
import time

import aiohttp
import pytest

from conftest import PYTHON
from test_api import start_daemon
from test_printer_hil import Sim

parser = pytest.importorskip("prometheus_client.parser")
pytestmark = pytest.mark.timeout(240)
TOKEN = "scrape-token-0123456789abcdef"


def parse(text: str) -> dict:
    """{family name: (type, [(labels, value)])} through prometheus_client's parser."""
    out = {}
    for fam in parser.text_string_to_metric_families(text):
        out[fam.name] = (fam.type, [(dict(s.labels), s.value) for s in fam.samples])
    return out


def one(m: dict, name: str, **labels) -> float:
    fam = name[:-6] if name.endswith("_total") and name not in m else name
    vals = [v for lab, v in m[fam][1] if all(lab.get(k) == x for k, x in labels.items())]
    assert len(vals) == 1, (name, labels, m.get(fam))
    return vals[0]


def test_metrics_during_a_real_print(procs, tmp_path):
    sim = Sim(procs, tmp_path / "rec", time_scale=2.0)          # slow enough for a loaded machine
    data = tmp_path / "data"
    r = subprocess.run([PYTHON, "-m", "helixhost.cli", "keys", "--data-dir", str(data), "add", "grafana",
                        "--role", "viewer", "--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    viewer = json.loads(r.stdout)["key"]
    cfg = sim.settings_dict(data)
    cfg["server"].update(metrics_token=TOKEN, log_file="daemon.log")
    p, port, data, out = start_daemon(procs, tmp_path, cfg)
    admin = (data / "api_key").read_text().strip()
    base = f"http://127.0.0.1:{port}"

    async def go():
        async with aiohttp.ClientSession(base) as s:
            async def scrape(headers):
                async with s.get("/metrics", headers=headers) as r:
                    assert r.status == 200, await r.text()
                    assert r.headers["Content-Type"].startswith("text/plain; version=0.0.4")
                    return parse(await r.text())

            adm = {"X-Api-Key": admin}
            async with s.post("/api/jobs", json={"file": "builtin:propeller"}, headers=adm) as r:
                jid = (await r.json())["job"]["id"]
            t_end = time.monotonic() + 60
            while True:                                 # the engine connects in the background
                async with s.post(f"/api/jobs/{jid}/start", headers=adm) as r:
                    if r.status in (200, 202):
                        break
                    assert time.monotonic() < t_end, await r.text()
                await asyncio.sleep(0.5)
            t_end = time.monotonic() + 60
            while True:
                async with s.get("/api/printer", headers=adm) as r:
                    st = await r.json()
                if st["state"] == "printing" and (st.get("last_fired") or 0) > 0:
                    break
                assert time.monotonic() < t_end, st
                await asyncio.sleep(0.2)

            before = await asyncio.to_thread(sim.control, op="status")
            m1 = await scrape({"X-Api-Key": viewer})
            after = await asyncio.to_thread(sim.control, op="status")
            await asyncio.sleep(1.5)
            m2 = await scrape({"Authorization": f"Bearer {TOKEN}"})

            # states: exactly one printer state and one job state are 1
            assert one(m1, "helixhost_printer_state", state="printing") == 1
            assert sum(v for _, v in m1["helixhost_printer_state"][1]) == 1
            assert one(m1, "helixhost_job_state", state="printing") == 1
            assert one(m1, "helixhost_job_id") == jid
            # lines fired against the simulated driver's own count, read just before and after the scrape
            last = one(m1, "helixhost_inkjet_last_fired_line")
            assert before["inkjet"]["last_fired"] - 5000 <= last <= after["inkjet"]["last_fired"]
            fired1, fired2 = one(m1, "helixhost_job_lines_fired"), one(m2, "helixhost_job_lines_fired")
            assert 0 < fired1 < fired2
            p1, p2 = one(m1, "helixhost_job_progress_ratio"), one(m2, "helixhost_job_progress_ratio")
            assert 0 < p1 < p2 < 1
            # link counters are counters, and the bytes the host sent are what the driver received
            for name in ("helixhost_link_retransmits", "helixhost_link_crc_errors", "helixhost_inkjet_underruns",
                         "helixhost_link_sent_bytes", "helixhost_faults"):
                assert m1[name][0] == "counter", name
            sent = one(m1, "helixhost_link_sent_bytes_total")
            assert 0 < sent <= after["inkjet"]["bytes_rx"] + 1
            assert one(m1, "helixhost_link_crc_errors_total") == 0
            assert 0 <= one(m1, "helixhost_buffer_fill_ratio") <= 1
            assert one(m1, "helixhost_buffer_lines") >= 0
            lag = {lab["stat"]: v for lab, v in m1["helixhost_loop_lag_seconds"][1]}
            # ordered and plausible (seconds, not ms); the size depends on the machine's load (5.6 s seen at load 16)
            assert set(lag) == {"p50", "p99", "max"} and 0 <= lag["p50"] <= lag["p99"] <= lag["max"] < 60
            # the drive: its CiA 402 state, speed and following error against the simulated drive
            assert one(m1, "helixhost_drive_state", state=before["drive"]["state"]) == 1
            assert one(m1, "helixhost_drive_fault") == 0 and one(m1, "helixhost_drive_connected") == 1
            assert one(m1, "helixhost_drive_speed_rps") > 0
            fe = one(m1, "helixhost_drive_following_error_turns")
            ref = after["drive"]["following_error_turns"]
            assert math.isfinite(fe) and abs(fe - ref) <= max(0.01, 0.5 * abs(ref)), (fe, ref)
            assert one(m1, "helixhost_faults_total", source="drive", kind="drive_fault") == 0

            # access: no credential, a wrong token, the scrape token elsewhere
            async with s.get("/metrics") as r:
                assert r.status == 401
            async with s.get("/metrics", headers={"Authorization": "Bearer wrong-wrong-wrong-wrong"}) as r:
                assert r.status == 401 and r.headers["WWW-Authenticate"].startswith("Bearer ")
            async with s.get("/api/jobs", headers={"Authorization": f"Bearer {TOKEN}"}) as r:
                assert r.status == 401

            # a drive fault: counted by kind
            await asyncio.to_thread(sim.control, op="inject", target="drive", fault="drive_fault")
            t_end = time.monotonic() + 30
            while True:
                m3 = await scrape({"X-Api-Key": viewer})
                if one(m3, "helixhost_faults_total", source="drive", kind="drive_fault") >= 1:
                    break
                assert time.monotonic() < t_end, m3.get("helixhost_faults")
                await asyncio.sleep(0.3)
            assert one(m3, "helixhost_printer_state", state="printing") == 0
    asyncio.run(go())
    p.send_signal(signal.SIGTERM)
    rest = p.communicate(timeout=60)[0].decode()
    assert p.returncode == 0, rest
