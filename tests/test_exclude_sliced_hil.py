"""After an exclusion the job's ``sliced/rev_*.png`` (what the host sends) show the part gone from the
exclusion line on (issue 13), so printed == sliced stays true: judged against the simulated driver's own
``printed/`` record and against the expectation test_exclude_hil computes independently (the
uninterrupted job's levels with the part, sliced on its own, blank from line A)."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from driver_record import assert_fired_exactly, wait_record_written
from test_exclude_hil import check_record, three_boxes
from test_printer_hil import Rig, mini, wait_line, wait_state  # noqa: F401  (fixture)

pytestmark = pytest.mark.timeout(240)


@pytest.mark.parametrize("codec,paused", [(1, False), ("auto", True)])
async def test_sliced_pictures_show_the_excluded_part_gone(procs, tmp_path, mini, codec, paused):
    """running (codec 1: the next revolution boundary) and paused (codec 2: mid-revolution, a revolution
    whose sliced picture was written before the pause)."""
    async with Rig(procs, tmp_path, mini, time_scale=2.0, codec=codec) as r:
        job, path = three_boxes(r.store, tmp_path)
        await r.pc.start_job(job["id"])
        L = mini.lines_per_rev
        info = r.pc.info
        await wait_line(r.pc, info.first_line + L + L // 3)
        if paused:
            await r.pc.pause()
        ex = await r.pc.exclude(job["id"], 2)
        A = ex["from_line"]
        if paused:
            assert A % L != 0, "a paused exclusion should fall mid-revolution here"
            assert (tmp_path / "rec" / "sliced" / f"rev_{A // L:05d}.png").exists(), \
                "the revolution of the line was not written before the exclusion: the test proves less"
            await r.pc.resume()
        await wait_state(r.pc, ("idle", "error"), 120)
        assert r.pc.state == "idle", r.pc.message
        st = wait_record_written(r.sim)
        assert_fired_exactly(st, info.first_line, info.last_line, job_id=job["id"])
        printed = r.watcher.stop()
    sliced = {n: np.asarray(Image.open(tmp_path / "rec" / "sliced" / f"rev_{n:05d}.png")) for n in info.revolutions}
    differ = [n for n in info.revolutions if not np.array_equal(sliced[n], printed[n])]
    assert not differ, f"sliced != printed in revolutions {differ} (exclusion from line {A}, revolution {A // L})"
    check_record(sliced, path, mini, info.revolutions, A, part=2)
