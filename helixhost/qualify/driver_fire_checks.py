"""The driver conformance checks that fire lines (PROTOCOL.md sections 5, 6, 6b): the encoder must move, so a
:class:`JogDrive` turns the lead screw slowly forward through :class:`helixhost.motion.DriveClient` while they run
(``check-driver --drive URL``). Each is a function of the session returning its detail line."""
from __future__ import annotations

import asyncio

import numpy as np

from .. import wire as P
from .driver_session import BPP, NOZZLES, CheckSkipped, DriverSession, ensure


class JogDrive:
    """The lead-screw drive as the suite's encoder: enabled and jogging at ``jog_rps`` between on() and off()."""

    def __init__(self, url: str, drive_map: str, lines_per_rev: int, jog_rps: float, time_scale: float = 1.0):
        self.url, self.drive_map = url, drive_map
        self.L, self.jog_rps, self.time_scale = int(lines_per_rev), float(jog_rps), float(time_scale)
        self.drive = None

    async def on(self) -> None:
        from ..motion import DriveClient
        self.drive = DriveClient(self.url, self.drive_map, poll_hz=20, time_scale=self.time_scale)
        await self.drive.connect()
        await self.drive.fault_reset()
        await self.drive.enable()
        await self.drive.set_velocity(self.jog_rps, wait=True)

    async def off(self) -> None:
        d, self.drive = self.drive, None
        if d is None:
            return
        try:
            await d.stop()
            await d.disable()
        finally:
            await d.close()

    def lines_per_s(self) -> float:
        return self.jog_rps * self.L * self.time_scale


async def _job_ahead(ds: DriverSession, count: int, lead_s: float = 0.6) -> tuple[int, int]:
    """A configure-able range of ``count`` lines starting ``lead_s`` ahead of the encoder."""
    st = await ds.configure(0, 0)            # any job: STATUS reports the encoder under our L
    enc = st.encoder_line
    await ds.abort_all()
    first = enc + int(ds.encoder.lines_per_s() * lead_s) + 50
    return first, first + count - 1


async def _fire_job(ds: DriverSession, codec: int) -> str:
    K = 600
    first, last = await _job_ahead(ds, K)
    tid = ds.tile_id if codec == P.CODEC_TILE else 0
    st0 = await ds.configure(first, last, codec=codec, tile_id=tid)
    m = ds.link.mark()
    nbytes = 0
    if codec == P.CODEC_TILE:
        runs = [[(2, 9)] if (i // 7) % 2 else [(0, 3), (5, 16)] for i in range(K)]
        offs = np.cumsum([0] + [len(r) for r in runs])
        S = np.array([a for r in runs for a, _ in r])
        E = np.array([b for r in runs for _, b in r])
        blocks = P.encode_run_blocks(first, (offs, S, E), NOZZLES, BPP, max_lines=200)
    else:
        blocks = [ds.block(first + i, 200, seed=i) for i in range(0, K, 200)]
    for b in blocks:
        ds.sseq(b)
        nbytes += b.nbytes
    st = await ds.acked(m, what="the job's blocks")
    ensure(st.buffered_end == last + 1, f"after the blocks buffered_end is {st.buffered_end}, expected {last + 1}")
    ensure(st.free_lines == ds.info.buffer_lines - K and st.free_bytes == ds.info.buffer_bytes - nbytes,
           f"credits after {K} lines / {nbytes} bytes: free {st.free_lines} / {st.free_bytes}, expected "
           f"{ds.info.buffer_lines - K} / {ds.info.buffer_bytes - nbytes}")
    timeout = (last - st.encoder_line) / ds.encoder.lines_per_s() + 3.0
    done = await ds.status(lambda s: s.state != P.State.ACTIVE, timeout, since=m)
    last_st = ds.link.since(m, P.Status)[-1]
    ensure(done is not None, f"job {first}..{last} still ACTIVE after {timeout:.1f} s: last_fired "
                             f"{last_st.last_fired}, encoder {last_st.encoder_line}")
    ensure(done.state == P.State.DONE, f"job ended in {done.state_name} (faults {done.fault_names}), last_fired "
                                       f"{done.last_fired} of {first}..{last}")
    ensure(done.last_fired == last and done.next_line == last + 1,
           f"DONE with last_fired {done.last_fired}, next_line {done.next_line}; expected {last}, {last + 1}")
    fired = (done.lines_fired - st0.lines_fired) & 0xFFFFFFFF
    ensure(fired == K, f"lines_fired grew by {fired}, the job has {K} lines (each must fire exactly once)")
    ensure(done.underruns == st0.underruns, "underruns grew during a fully buffered job")
    fin = await ds.status(since=ds.link.mark())
    ensure(fin.free_lines == ds.info.buffer_lines and fin.free_bytes == ds.info.buffer_bytes,
           f"credits did not come back after firing: free {fin.free_lines} / {fin.free_bytes}")
    return f"{K} lines in {len(blocks)} blocks fired once each at {ds.encoder.lines_per_s():.0f} lines/s; credits back"


async def c_fire_codec1(ds: DriverSession):
    return await _fire_job(ds, P.CODEC_DRLE)


async def c_fire_codec2(ds: DriverSession):
    if not ds.codec2 or ds.tile is None:
        raise CheckSkipped("needs codec 2 and the test tile (check 'tile')")
    return await _fire_job(ds, P.CODEC_TILE)


async def c_underrun(ds: DriverSession):
    K = 600
    first, last = await _job_ahead(ds, K)
    st0 = await ds.configure(first, last)
    m = ds.link.mark()
    ds.sseq(ds.block(first, 200))
    await ds.acked(m, what="the first block")
    timeout = (last - st0.encoder_line) / ds.encoder.lines_per_s() + 3.0
    st = await ds.status(lambda x: x.state != P.State.ACTIVE, timeout, since=m)
    ensure(st is not None, "the arm passed the buffered lines and the job stayed ACTIVE")
    ensure(st.state == P.State.UNDERRUN and st.faults & P.Fault.UNDERRUN,
           f"expected UNDERRUN with its fault, got {st.state_name} {st.fault_names}")
    ensure(st.last_fired == first + 199, f"UNDERRUN with last_fired {st.last_fired}, expected {first + 199} "
                                         f"(every buffered line fires)")
    ensure(st.underruns == st0.underruns + 1, "underruns did not grow by 1")
    m = ds.link.mark()
    ds.sseq(ds.block(first + 200, 200))        # late lines: buffered, but nothing fires until CONFIGURE
    await ds.acked(m, what="a late block")
    await asyncio.sleep(0.5)
    st2 = ds.link.since(m, P.Status)[-1]
    ensure(st2.last_fired == first + 199 and st2.state == P.State.UNDERRUN,
           f"lines fired after UNDERRUN (last_fired {st2.last_fired})")
    return f"UNDERRUN at line {first + 200}; nothing fired after it"


async def c_stop_at_firing(ds: DriverSession):
    K = 600
    first, last = await _job_ahead(ds, K)
    await ds.configure(first, last)
    m = ds.link.mark()
    for i in range(0, K, 200):
        ds.sseq(ds.block(first + i, 200, seed=i))
    stop = first + 299
    ds.sseq(P.StopAt(line=stop))
    st0 = await ds.acked(m, what="the blocks and STOP_AT")
    timeout = (last - st0.encoder_line) / ds.encoder.lines_per_s() + 3.0
    st = await ds.status(lambda x: x.state != P.State.ACTIVE, timeout, since=m)
    ensure(st is not None and st.state == P.State.STOPPED, f"expected STOPPED, got {st.state_name if st else None}")
    await asyncio.sleep(0.3)
    st = ds.link.since(m, P.Status)[-1]
    ensure(st.last_fired == stop, f"STOPPED with last_fired {st.last_fired}, expected the STOP_AT line {stop}")
    return f"fired {first}..{stop}, then STOPPED"
