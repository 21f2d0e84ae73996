"""The daemon's calibration API (issue 14): queue a calibration job, read its sheet, enter readings."""
from __future__ import annotations

import logging
import shutil
from pathlib import Path

import pytest
import yaml

from helixhost.calibration.apply import history_path
from helixhost.machine import Machine
from test_api import _harness

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
async def hc(tmp_path):
    """API harness whose machine is a copy of helix-mini in tmp_path (applying writes to it)."""
    prof = tmp_path / "profiles" / "helix-mini.yaml"
    prof.parent.mkdir()
    shutil.copy(ROOT / "config" / "machines" / "helix-mini.yaml", prof)
    hh, ring = await _harness(tmp_path)
    hh.api.machine = Machine.load(prof)
    hh.profile = prof
    yield hh
    await hh.api.engine.close()
    await hh.server.close()
    hh.store.close()
    logging.getLogger("helixhost").removeHandler(ring)


async def test_queue_a_calibration_job_and_preview_it(hc):
    async with hc.session() as s:
        async with s.post("/api/calibration/nozzle-check") as r:
            assert r.status == 201, await r.text()
            body = await r.json()
        assert body["job"]["state"] == "queued" and body["file"].endswith(".yaml")
        assert "first + 10 * G + S" in body["sheet"]
        async with s.get(f"/api/jobs/{body['job']['id']}/preview.png") as r:   # sliced like any job
            assert r.status == 200 and (await r.read())[:8] == b"\x89PNG\r\n\x1a\n"
        async with s.post("/api/calibration/coupon") as r:
            assert r.status == 201
            assert (await r.json())["file"].endswith(".stl")
        async with s.get("/api/calibration/head-align/sheet.png") as r:
            assert r.status == 200 and r.content_type == "image/png"
        async with s.post("/api/calibration/bogus") as r:
            assert r.status == 404 and "nozzle-check" in (await r.json())["error"]["message"]


async def test_apply_readings_diff_then_write(hc):
    before = hc.profile.read_text()
    async with hc.session() as s:
        async with s.post("/api/calibration/apply/nozzle-check", json={"readings": {"missing": [5, 6]}}) as r:
            assert r.status == 200, await r.text()
            body = await r.json()
        assert body["written"] is False and "+nozzles_out: [5, 6]" in body["diff"]
        assert hc.profile.read_text() == before
        async with s.post("/api/calibration/apply/nozzle-check",
                          json={"readings": {"missing": [5, 6]}, "write": True}) as r:
            body = await r.json()
        assert body["written"] is True and "restart" in body["message"]
        assert Machine.load(hc.profile).nozzles_out == (5, 6)
        assert yaml.safe_load(history_path(hc.profile).read_text())[-1]["changes"][0]["new"] == [5, 6]
        # the daemon keeps the profile it loaded until it restarts
        assert hc.api.machine.nozzles_out == ()
        async with s.post("/api/calibration/apply/density-ladder", json={"readings": {"fill": 3}}) as r:
            assert r.status == 422 and "out of range" in (await r.json())["error"]["message"]
        async with s.post("/api/calibration/apply/coupon", json={}) as r:
            assert r.status == 400
