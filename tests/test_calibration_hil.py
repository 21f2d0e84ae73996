"""Hardware in the loop (issue 14): the nozzle check printed through the daemon's print controller on a real
``helixhost-sim`` process; the simulated driver's own record of what it fired is read like a photo."""
from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from helixhost.calibration.jobs import decode_points, generate
from helixhost.geometry.pattern import GridPattern
from helixhost.machine import Machine
from helixhost.pipeline import image_to_levels
from helixhost.printer import PrintController
from helixhost.store import JobStore
from test_printer_hil import RecordWatcher, Sim, wait_state

pytestmark = pytest.mark.timeout(180)


async def test_nozzle_check_prints_and_every_nozzle_reads_back_from_the_driver_record(procs, tmp_path):
    mini = Machine.load("helix-mini")
    job = generate("nozzle-check", mini, tmp_path / "cal")
    sim = Sim(procs, tmp_path / "rec", time_scale=10.0)
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    pc = PrintController(sim.settings(tmp_path), store, mini, record_dir=tmp_path / "rec")
    watch = RecordWatcher(tmp_path / "rec")
    await pc.start()
    try:
        name = store.add_file(job.job_file.name, job.job_file.read_bytes())
        jid = store.create_job(name)["id"]
        await pc.start_job(jid)
        await wait_state(pc, ("idle", "error"), 90)
        assert pc.state == "idle", pc.message
        assert store.get_job(jid)["state"] == "completed"
        want = GridPattern.load(job.job_file).revolutions
        last = tmp_path / "rec" / "printed" / f"rev_{want.stop - 1:05d}.png"
        t_end = time.monotonic() + 20                               # the driver writes its record at the end,
        while time.monotonic() < t_end:                             # a revolution in pieces: wait until it rests
            pend = list(last.parent.glob("*.tmp.png"))
            if last.exists() and not pend and time.time() - last.stat().st_mtime > 0.5:
                break
            await asyncio.sleep(0.05)
        printed = watch.stop()
        top = max(printed)
        assert top == GridPattern.load(job.job_file).revolutions.stop - 1
        lv = image_to_levels(printed[top], mini.bits_per_pixel)     # (L, N) drop levels the driver fired
        k, j = np.nonzero(lv > 0)
        ang = mini.phi0_rad + 2 * math.pi * k / mini.lines_per_rev + mini.nozzle_phase_rad[j]
        r = mini.nozzle_radius_mm[j]
        ids = decode_points(np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1),
                            GridPattern.load(job.job_file).info)
        dash = ids >= 0
        assert np.array_equal(ids[dash], j[dash])                   # every drop read as the nozzle that fired it
        missing = sorted(set(range(mini.num_nozzles)) - set(ids[dash].tolist()))
        assert missing == [], f"nozzles without a visible dash: {missing}"
    finally:
        watch.stop()
        await pc.close()
        store.close()
