"""Hardware in the loop: the drop tile goes up when the daemon connects to an idle driver, so the first
codec-2 job does not wait for it; a job checks the driver still holds this machine's tile and uploads it
again on a mismatch. Judged by the simulated driver's own record: its count of tiles taken
(``tiles_loaded``), the tile it reports holding, and the lines it fired."""
from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from driver_record import assert_fired_exactly, driver_status
from helixhost.host.printing.controller import PrintController
from helixhost.host.store import JobStore
from helixhost.wire import tile_id_of
from test_printer_hil import Sim, small_job, wait_state

pytestmark = pytest.mark.timeout(240)


@pytest.fixture
def mini():
    from helixhost.geometry.machine import Machine
    return Machine.load("helix-mini")


async def until(pred, timeout: float, what):
    t_end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < t_end, f"{what()} after {timeout} s"
        await asyncio.sleep(0.05)


async def run_job(pc, store, sim, job) -> dict:
    await pc.start_job(job["id"])
    await wait_state(pc, ("idle", "error", "paused"), 120)
    assert pc.state == "idle", pc.message
    assert store.get_job(job["id"])["state"] == "completed"
    assert_fired_exactly(sim, pc.info.first_line, pc.info.last_line, job_id=job["id"])
    return pc.last_report


async def test_tile_uploaded_at_connect_the_job_skips_it_and_a_mismatch_uploads_again(procs, tmp_path, mini):
    sim = Sim(procs, tmp_path / "rec", time_scale=5.0)
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    pc = PrintController(sim.settings(tmp_path, codec="auto"), store, mini, record_dir=tmp_path / "rec")
    await pc.start()
    try:
        assert pc.state == "idle", pc.message
        # no job yet: the tile goes up by itself, the printer stays idle meanwhile
        await until(lambda: pc.tile_status["state"] == "held", 60, lambda: f"tile {pc.tile_status}")
        assert pc.state == "idle", pc.message
        tid = pc.tile_status["tile_id"]
        st = driver_status(sim)
        assert st["tiles_loaded"] == 1 and st["tile"]["tile_state"] == "READY" and st["tile"]["tile_id"] == tid, st
        assert pc.tile_status["preloads"] == 1 and pc.tile_status["uploads"] == 1

        job = small_job(store, tmp_path, mini)
        rep = await run_job(pc, store, sim, job)
        assert rep["codec"] == 2
        assert driver_status(sim)["tiles_loaded"] == 1, "the job uploaded the tile again"
        assert not rep["tile_uploaded"] and rep["tile_upload_s"] == 0

        # the driver now holds another tile (another profile's, or one a board kept from elsewhere): the next
        # job sees the mismatch and uploads this machine's tile again
        tid0, tile = pc.tiles.tile_of
        other = np.ascontiguousarray(tile[::-1])
        oid = tile_id_of(other, mini.bits_per_pixel)
        assert oid != tid
        await pc.link.upload_tile(oid, other, mini.bits_per_pixel)
        st = driver_status(sim)
        assert st["tiles_loaded"] == 2 and st["tile"]["tile_id"] == oid, st
        job2 = store.create_job(job["file"])
        rep2 = await run_job(pc, store, sim, job2)
        st = driver_status(sim)
        assert st["tiles_loaded"] == 3 and st["tile"]["tile_id"] == tid, st
        assert rep2["tile_uploaded"] and rep2["tile_upload_s"] > 0
    finally:
        await pc.close()
        store.close()


async def test_a_job_started_during_the_upload_at_connect_waits_for_it_instead_of_starting_over(procs, tmp_path,
                                                                                                 mini):
    sim = Sim(procs, tmp_path / "rec", time_scale=5.0)
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    pc = PrintController(sim.settings(tmp_path, codec="auto"), store, mini, record_dir=tmp_path / "rec")
    job = small_job(store, tmp_path, mini)
    await pc.start()
    try:
        await until(lambda: pc.tile_status["state"] == "uploading", 30, lambda: f"tile {pc.tile_status}")
        rep = await run_job(pc, store, sim, job)        # the 0.9 MB tile takes ~3 s at 3 Mbaud: still going
        st = driver_status(sim)
        assert st["tiles_loaded"] == 1, f"the tile went up {st['tiles_loaded']} times"
        assert st["tile"]["tile_id"] == pc.tile_status["tile_id"] and rep["codec"] == 2
        assert pc.tile_status["uploads"] == 1
    finally:
        await pc.close()
        store.close()
