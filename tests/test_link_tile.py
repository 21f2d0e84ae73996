"""Protocol 1.1 over a real link: tile upload to the simulated driver over TCP, codec-2 prints whose fired
record equals FiringPlanner's levels (and codec 1's pictures), and the refusals with their reasons."""
from __future__ import annotations

import asyncio

import numpy as np
import pytest
from PIL import Image

from helixhost import builtin
from helixhost import protocol as P
from helixhost.datapath import FiringPlanner
from helixhost.link import DriverRefusedError, InkjetLink, LinkError
from helixhost.machine import Machine
from helixhost.slicer import HelixSlicer
from helixsim.clock import SimClock
from helixsim.inkjet import InkjetSim

pytestmark = pytest.mark.timeout(90)
FAST = 30_000_000          # simulated link 10x the reference, so a helix-mini tile (885 kB) takes 0.3 s


class MovableEncoder:
    def __init__(self, clock, turns=0.0, rps=0.0):
        self.clock = clock
        self.set(turns, rps)

    def set(self, turns, rps):
        self.t0, self.p0, self.v = self.clock.now(), float(turns), float(rps)

    def turns_at(self, t):
        return self.p0 + self.v * (t - self.t0)


@pytest.fixture(scope="module")
def mini():
    m = Machine.load("helix-mini")
    p = FiringPlanner(m)
    s = HelixSlicer(builtin.propeller(m), m)
    return m, p, s


@pytest.fixture
async def rig():
    clock = SimClock(1.0)
    enc = MovableEncoder(clock, turns=-1.0)
    sims, links = [], []

    async def make(**kw):
        kw.setdefault("baudrate", FAST)
        kw.setdefault("keep_levels", True)
        sim = InkjetSim(clock, enc, **kw)
        sims.append(sim)
        port = await sim.serve_tcp("127.0.0.1", 0)
        link = InkjetLink(f"socket://127.0.0.1:{port}")
        links.append(link)
        await link.open()
        return sim, link, port

    def another_link(port):
        link = InkjetLink(f"socket://127.0.0.1:{port}")
        links.append(link)
        return link

    yield clock, enc, make, another_link
    for ln in links:
        await ln.close()
    for s in sims:
        await s.close()


async def test_tile_upload_over_tcp_and_skip_when_held(rig, mini):
    clock, enc, make, another_link = rig
    m, planner, _ = mini
    sim, link, port = await make()
    assert link.info["codecs"] == [1, 2] and link.tile["tile_state"] == "NONE"
    tid = P.tile_id_of(planner.tile, m.bits_per_pixel)
    r = await link.upload_tile(tid, planner.tile, m.bits_per_pixel)
    packed = planner.period * P.line_bytes(m.num_nozzles, m.bits_per_pixel)
    assert r["uploaded"] and packed < r["bytes"] < packed * 1.01          # frame overhead < 1 %
    assert np.array_equal(sim.tile, planner.tile) and sim.tile_info.tile_id == tid
    assert link.tile == {"tile_id": tid, "period": planner.period, "nozzles": m.num_nozzles,
                         "bits_per_pixel": m.bits_per_pixel, "tile_state": "READY", "received": packed,
                         "total_bytes": packed, "capacity": sim.tile_capacity}
    # the link modelled 30 Mbaud: the upload cannot have been faster than the bytes allow
    assert r["seconds"] >= r["bytes"] / (FAST / 10) * 0.9
    # held: skipped, on this link and on a new session (the driver reports it after HELLO)
    again = await link.upload_tile(tid, planner.tile, m.bits_per_pixel)
    assert not again["uploaded"] and again["bytes"] == 0
    await link.close()
    link2 = another_link(port)
    await link2.open()
    assert link2.tile["tile_id"] == tid and link2.tile["tile_state"] == "READY"
    assert not (await link2.upload_tile(tid, planner.tile, m.bits_per_pixel))["uploaded"]
    assert sim.tiles_loaded == 1


async def print_rev(sim, link, enc, m, n, blocks, codec, tile_id=None):
    L = m.lines_per_rev
    await link.configure(7, m.num_nozzles, m.bits_per_pixel, L, n * L, n * L + L - 1, codec=codec, tile_id=tile_id)
    enc.set(n - 0.1, 2.0)                           # reaches line n*L after 50 ms, then 14,308 lines/s
    for b in blocks:
        await link.send_block(b)
    await link.drain(20)
    await link.wait_status(lambda s: s.state == P.State.DONE, 20)
    assert sim.underruns == 0 and not sim.errors_sent, sim.errors_sent


async def test_codec2_print_fires_the_planners_levels_and_codec1_pictures(rig, mini, tmp_path):
    clock, enc, make, _ = rig
    m, planner, s = mini
    L, N, bpp = m.lines_per_rev, m.num_nozzles, m.bits_per_pixel
    n = s.revolutions[len(s.revolutions) // 5]
    want = planner.firing(s, n)
    assert want.any()
    # codec 2: the tile once, then coverage runs in the print loop's 4096-line chunks
    sim2, link2, _ = await make(record_dir=tmp_path / "c2")
    tid = P.tile_id_of(planner.tile, bpp)
    await link2.upload_tile(tid, planner.tile, bpp)
    runs = s.runs(n)
    blocks2 = [b for k0 in range(0, L, 4096)
               for b in P.encode_run_blocks(n * L + k0, runs, N, bpp, k0, min(L, k0 + 4096))]
    await print_rev(sim2, link2, enc, m, n, blocks2, 2, tid)
    lines, fired = sim2.fired_levels()
    assert np.array_equal(lines, np.arange(n * L, n * L + L)) and np.array_equal(fired, want)
    # codec 1, same job, other driver: same fired record, same picture; codec 2 needed far fewer bytes
    sim1, link1, _ = await make(record_dir=tmp_path / "c1")
    blocks1 = [b for k0, lv in planner.revolution(s, n) for b in P.encode_line_blocks(n * L + k0, lv, bpp)]
    enc.set(-1.0, 0.0)
    await print_rev(sim1, link1, enc, m, n, blocks1, 1)
    lines1, fired1 = sim1.fired_levels()
    assert np.array_equal(lines1, lines) and np.array_equal(fired1, fired)
    await sim1.close()
    await sim2.close()
    png = f"printed/rev_{n:05d}.png"
    a, b = np.asarray(Image.open(tmp_path / "c1" / png)), np.asarray(Image.open(tmp_path / "c2" / png))
    assert a.shape == (N, L) and np.array_equal(a, b) and (a < 255).any()
    assert sum(b.nbytes for b in blocks2) < sum(b.nbytes for b in blocks1)


async def test_codec2_refusals_say_what_to_do(rig, mini):
    clock, enc, make, _ = rig
    m, planner, _ = mini
    L, N, bpp = m.lines_per_rev, m.num_nozzles, m.bits_per_pixel
    sim, link, _ = await make()
    with pytest.raises(LinkError, match=r"needs the tile: await link.upload_tile"):
        await link.configure(1, N, bpp, L, 0, L - 1, codec=2)
    with pytest.raises(DriverRefusedError, match=r"BAD_CONFIG: codec 2 needs a drop tile and this driver holds none"):
        await link.configure(1, N, bpp, L, 0, L - 1, codec=2, tile_id=1234)
    # wrong shape: not a (P, N) uint8 array, levels beyond bpp, and a tile of another machine
    with pytest.raises(LinkError, match=r"tile must be a uint8 array \(period, nozzles\)"):
        await link.upload_tile(5, planner.tile[0], bpp)
    with pytest.raises(LinkError, match=r"tile level 3 exceeds the 1-bit range"):
        await link.upload_tile(5, planner.tile, 1)
    small = np.ascontiguousarray(planner.tile[:64, :100])
    await link.upload_tile(77, small, bpp)
    with pytest.raises(DriverRefusedError, match=r"tile 0x0000004d is 100 nozzles at 2 bpp, the job 860 at 2"):
        await link.configure(1, N, bpp, L, 0, L - 1, codec=2, tile_id=77)
    with pytest.raises(DriverRefusedError, match=r"codec 2 with tile 0x00000063, but this driver holds tile 0x0000004d"):
        await link.configure(1, 100, bpp, L, 0, L - 1, codec=2, tile_id=99)
    # codec-2 blocks in a codec-1 job are refused (BAD_BLOCK), the job itself keeps going
    await link.configure(2, 100, bpp, L, 0, L - 1)
    blk = P.encode_run_blocks(0, (np.array([0, 1]), np.array([3]), np.array([9])), 100, bpp)[0]
    await link.send_block(blk)
    await link.drain(5)
    await link.wait_status(lambda s: s.faults & P.Fault.BAD_DATA, 5)
    assert any("configured for codec 1" in t for _, t in sim.errors_sent)
    # a corrupt upload is not taken (CRC), and no tile is held afterwards
    msgs = P.tile_messages(88, small, bpp)
    bad = P.TileBegin(**{**{f: getattr(msgs[0], f) for f in P.TileBegin.FIELDS}, "crc": msgs[0].crc ^ 1})
    await link._reliable(bad, wait_ack=True)
    for mm in msgs[1:-1]:
        await link._reliable(mm, wait_ack=False)
    with pytest.raises(DriverRefusedError, match=r"BAD_TILE: tile 0x00000058 not taken: CRC-32"):
        await link._reliable(msgs[-1], wait_ack=True)
    assert sim.tile is None
    # too big for the driver: refused before a byte of data is sent
    sim_s, link_s, _ = await make(tile_capacity=1 << 16)
    with pytest.raises(LinkError, match=r"does not fit the driver's 65536 bytes: use a shorter period_lines"):
        await link_s.upload_tile(5, planner.tile, bpp)


async def test_tile_is_kept_while_a_codec2_job_runs(rig, mini):
    clock, enc, make, _ = rig
    m, planner, _ = mini
    sim, link, _ = await make()
    small = np.ascontiguousarray(planner.tile[:32, :64])
    await link.upload_tile(3, small, 2)
    await link.configure(1, 64, 2, 1000, 0, 999, codec=2, tile_id=3)
    with pytest.raises(DriverRefusedError, match=r"a codec-2 job is ACTIVE on the current tile: abort or finish it"):
        await link.upload_tile(4, small[:16], 2)
    assert sim.tile_info.tile_id == 3
    await link.abort()
    assert (await link.upload_tile(4, small[:16], 2))["uploaded"] and sim.tile_info.tile_id == 4


async def test_a_1_0_driver_refuses_cleanly(rig, mini):
    clock, enc, make, _ = rig
    m, planner, _ = mini
    sim, link, _ = await make(version=(1, 0))
    assert link.info["version_minor"] == 0 and link.info["codecs"] == [1] and link.tile is None
    with pytest.raises(LinkError, match=r"speaks protocol 1.0 without codec 2 \(needs 1.1\): update the driver"):
        await link.upload_tile(5, planner.tile, 2)
    with pytest.raises(LinkError, match=r"configure\(codec=2\).*update the driver firmware, or print with codec 1"):
        await link.configure(1, 64, 2, 1000, 0, 999, codec=2, tile_id=5)
    # what a 1.0 firmware does with 1.1 frames if a host sends them anyway: BAD_MESSAGE, acked, nothing changes
    ext = P.Configure(job_id=1, first_line=0, last_line=999, lines_per_rev=1000, nozzles=64, codec=2, tile_id=5)
    with pytest.raises(DriverRefusedError, match=r"BAD_MESSAGE: Configure: payload is 28 bytes, must be 20"):
        await link._reliable(ext, wait_ack=True)
    with pytest.raises(DriverRefusedError, match=r"BAD_MESSAGE: unknown message type 0x07"):
        await link._reliable(P.tile_messages(5, planner.tile[:4], 2)[0], wait_ack=True)
    assert sim.job is None
    # codec 1 works unchanged
    await link.configure(2, 64, 2, 1000, 0, 99)
    lv = np.zeros((100, 64), np.uint8)
    lv[:, 5:20] = 2
    for b in P.encode_line_blocks(0, lv, 2):
        await link.send_block(b)
    enc.set(-0.05, 1.0)
    await link.wait_status(lambda s: s.state == P.State.DONE, 10)
    assert np.array_equal(sim.fired_levels()[1], lv)
