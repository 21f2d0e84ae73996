"""The check every hardware-in-the-loop print test makes (tests/driver_record.py) can fail: a line fired
twice, a line skipped, a record of another job are each seen by the simulated driver's own record."""
from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest

from driver_record import assert_fired_exactly, driver_status
from helixhost import protocol as P
from helixhost.link import InkjetLink
from helixsim.clock import SimClock
from helixsim.inkjet import InkjetSim

pytestmark = pytest.mark.timeout(60)
L, N = 500, 40


class Enc:
    def __init__(self, clock):
        self.clock, self.t0, self.p0, self.v = clock, clock.now(), -1.0, 0.0

    def set(self, turns, rps):
        self.t0, self.p0, self.v = self.clock.now(), turns, rps

    def turns_at(self, t):
        return self.p0 + self.v * (t - self.t0)


async def _fire(sim, link, enc, clock, job_id, first, last, stop_at=None, lv=None):
    """Configure lines first..last of job_id, send them, turn the encoder through them until the driver
    is DONE (or STOPPED at stop_at)."""
    lv = np.random.default_rng(first).integers(0, 4, (last - first + 1, N)).astype(np.uint8) if lv is None else lv
    enc.set(enc.turns_at(clock.now()), 0.0)
    await link.configure(job_id, N, 2, L, first, last)
    if stop_at is not None:
        await link.stop_at(stop_at)
    for b in P.encode_line_blocks(first, lv, 2):
        await link.send_block(b)
    await link.drain()
    enc.set((first - 5) / L, 0.0)
    await asyncio.sleep(0.01)
    enc.set(enc.turns_at(clock.now()), 2.0)              # 1000 lines/s
    want = P.State.DONE if stop_at is None else P.State.STOPPED
    return await link.wait_status(lambda s: s.state == want, 10)


@pytest.fixture
async def rig(tmp_path):
    clock = SimClock(1.0)
    enc = Enc(clock)
    sim = InkjetSim(clock, enc, record_dir=tmp_path)
    port = await sim.serve_tcp("127.0.0.1", 0)
    link = InkjetLink(f"socket://127.0.0.1:{port}")
    await link.open()
    yield sim, link, enc, clock
    await link.close()
    await sim.close()


async def test_a_clean_print_passes_and_the_record_says_so(rig, tmp_path):
    sim, link, enc, clock = rig
    await _fire(sim, link, enc, clock, 7, 0, 299, stop_at=149)
    await _fire(sim, link, enc, clock, 7, 150, 299)       # resumed exactly at last_fired + 1
    st = assert_fired_exactly(sim, 0, 299, job_id=7)
    rec = dict(st["record"])
    bid = rec.pop("boot_id")            # one boot of the board, and what it fired (a reboot starts another)
    assert rec.pop("boots") == [{"boot_id": bid, "firings": 300, "last_fired": 299}]
    assert rec == {"job_id": 7, "codec": 1, "lines": 300, "firings": 300, "fired_twice": 0, "ranges": [[0, 299]],
                            "ranges_count": 1}
    # the whole-print check refuses a shorter or a longer claim, and another job's id
    with pytest.raises(AssertionError, match=r"fired lines \[\[0, 299\]\].*expected \[\[0, 300\]\]"):
        assert_fired_exactly(sim, 0, 300)
    with pytest.raises(AssertionError, match=r"expected \[\[0, 298\]\]"):
        assert_fired_exactly(sim, 0, 298)
    with pytest.raises(AssertionError, match="the record is of job 7, not of job 8"):
        assert_fired_exactly(sim, 0, 299, job_id=8)
    # the record the simulator writes into its record dir as it stops says the same
    await sim.close()
    saved = json.loads((tmp_path / "driver.json").read_text())
    assert saved["record"] == st["record"] and saved["lines_fired_twice"] == 0
    assert_fired_exactly(tmp_path, 0, 299, job_id=7)


async def test_a_line_fired_twice_is_counted_and_fails_the_check(rig):
    """The host bug the check is for: a resume before last_fired + 1. The merged PNG of the revolution
    looks perfect (the same levels fired again), the driver's record does not."""
    sim, link, enc, clock = rig
    lv = np.random.default_rng(3).integers(0, 4, (300, N)).astype(np.uint8)
    st = await _fire(sim, link, enc, clock, 9, 0, 299, stop_at=149, lv=lv)
    assert st.last_fired == 149
    await _fire(sim, link, enc, clock, 9, 149, 299, lv=lv[149:])     # line 149 again: fired twice
    st = driver_status(sim)
    assert st["lines_fired_twice"] == 1
    rec = dict(st["record"])
    bid = rec.pop("boot_id")
    assert rec.pop("boots") == [{"boot_id": bid, "firings": 301, "last_fired": 299}]
    assert rec == {"job_id": 9, "codec": 1, "lines": 300, "firings": 301, "fired_twice": 1, "ranges": [[0, 299]],
                            "ranges_count": 1}
    with pytest.raises(AssertionError, match=r"1 line\(s\) fired twice \(1 in this job\).*301 firings"):
        assert_fired_exactly(sim, 0, 299, job_id=9)
    # a later clean job on the same driver still fails: a double firing is never forgotten
    await _fire(sim, link, enc, clock, 10, 0, 99)
    assert driver_status(sim)["record"]["fired_twice"] == 0
    with pytest.raises(AssertionError, match=r"1 line\(s\) fired twice \(0 in this job\)"):
        assert_fired_exactly(sim, 0, 99, job_id=10)


async def test_a_skipped_line_fails_the_check(rig):
    sim, link, enc, clock = rig
    await _fire(sim, link, enc, clock, 11, 0, 299, stop_at=149)
    await _fire(sim, link, enc, clock, 11, 151, 299)      # line 150 never fired
    st = driver_status(sim)
    assert st["lines_fired_twice"] == 0 and st["record"]["ranges"] == [[0, 149], [151, 299]]
    with pytest.raises(AssertionError, match=r"\[\[0, 149\], \[151, 299\]\] \(2 ranges\).*299 distinct lines"):
        assert_fired_exactly(sim, 0, 299, job_id=11)


async def test_a_stopped_print_is_a_prefix_or_nothing(rig):
    sim, link, enc, clock = rig
    from driver_record import assert_fired_prefix
    await link.configure(12, N, 2, L, 0, 299)                  # configured, nothing fired yet
    await link.wait_status(lambda s: s.state == P.State.ACTIVE, 5)
    with pytest.raises(AssertionError, match="fired nothing of the job from line 0"):
        assert_fired_prefix(sim, 0, job_id=12)
    assert assert_fired_prefix(sim, 0, job_id=12, may_be_empty=True) == -1
    with pytest.raises(AssertionError):
        assert_fired_prefix(sim, 0, job_id=13, may_be_empty=True)
    await _fire(sim, link, enc, clock, 12, 0, 299, stop_at=119)
    assert assert_fired_prefix(sim, 0, job_id=12) == 119
    with pytest.raises(AssertionError, match=r"expected \[\[1, 119\]\]"):
        assert_fired_prefix(sim, 1, job_id=12)
