"""Conformance suite for an inkjet driver board: ``helixhost check-driver URL [--drive URL]``.

Talks the wire protocol of ``firmware_protocol/PROTOCOL.md`` to any driver (``socket://HOST:PORT`` or a serial
device through pyserial) with :class:`~helixhost.qualify.rawlink.RawDriverLink`, frame by frame, and judges the
driver only by what it sends back (HELLO_REPLY, STATUS, ERROR, TILE_STATUS). Each check names the spec section
it tests. Checks that need lines to fire need the encoder to move: with ``--drive URL`` the suite turns the
lead screw slowly forward through :class:`helixhost.motion.DriveClient` (after the operator confirms, or
``--yes``); without it they are SKIPPED and the run is incomplete (exit 2).

The suite configures its own small jobs (16 nozzles, 2 bpp, ``lines_per_rev`` 10,000 by default, job ids
0x5C00..) and leaves the driver ABORTED; it uploads a 4 x 16 test tile on a codec-2 board (the board's
previous tile is dropped: upload the machine's tile again before printing, the host does that by itself).
"""
from __future__ import annotations

import asyncio
import json
import random
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import wire as P
from .rawlink import RawDriverLink

VECTORS = Path(__file__).resolve().parents[2] / "firmware_protocol" / "vectors"
SEQ_MOD = 1 << 16
NOZZLES, BPP = 16, 2
JOB_BASE = 0x5C00


class CheckFailed(Exception):
    pass


class CheckSkipped(Exception):
    """The check does not apply to this driver (reported N/A)."""


class CheckIncomplete(Exception):
    """The check could not run here (reported SKIP: the run is incomplete)."""


def ensure(cond, msg: str) -> None:
    if not cond:
        raise CheckFailed(msg)


@dataclass
class Result:
    name: str
    section: str
    title: str
    status: str = "SKIP"          # PASS, FAIL, SKIP (could not run: incomplete), N/A (does not apply / not selected)
    detail: str = ""
    seconds: float = 0.0

    def as_dict(self) -> dict:
        return dict(name=self.name, section=self.section, title=self.title, status=self.status,
                    detail=self.detail, seconds=round(self.seconds, 3))


@dataclass
class CheckDef:
    name: str
    section: str
    title: str
    fn: str
    needs_drive: bool = False


CHECKS = [
    CheckDef("hello", "§4 HELLO_REPLY", "HELLO: nonce echo, version 1.x, limits, next_seq kept, TILE_STATUS", "c_hello"),
    CheckDef("version", "§9 Versions", "HELLO 1.0 gets no TILE_STATUS; HELLO 2.0 gets ERROR VERSION", "c_version"),
    CheckDef("status", "§3 Ack", "STATUS every 50 ms with ack = expected", "c_status"),
    CheckDef("idle_status", "§3 Idle STATUS period (1.2)", "HELLO 1.2: STATUS every 500 ms with no job, 50 ms with "
             "one; HELLO 1.1: 50 ms", "c_idle_status"),
    CheckDef("configure", "§5 CONFIGURE", "CONFIGURE sets job, lines, credits, state ACTIVE", "c_configure"),
    CheckDef("bad_config", "§5 CONFIGURE invalid", "invalid CONFIGUREs get ERROR BAD_CONFIG, the job stays",
             "c_bad_config"),
    CheckDef("bad_message", "§2 Receiver", "unknown type, short payload, reserved bits: ERROR BAD_MESSAGE, acked",
             "c_bad_message"),
    CheckDef("bad_crc", "§2 Frame crc", "a frame with a bad CRC is dropped, not acked, counted; the next is taken",
             "c_bad_crc"),
    CheckDef("oversize", "§2 Frame len", "a header announcing more than max_payload is rejected at once, counted",
             "c_oversize"),
    CheckDef("tile", "§4 TILE_BEGIN/DATA/END", "tile upload READY with its CRC; bad CRC / period 0 / id 0: BAD_TILE",
             "c_tile"),
    CheckDef("bad_block_c1", "§6 Codec 1", "every codec-1 block of bad_blocks.json: ERROR BAD_BLOCK, fault BAD_DATA",
             "c_bad_block_c1"),
    CheckDef("bad_block_c2", "§6b Codec 2", "every codec-2 block of bad_blocks.json: ERROR BAD_BLOCK", "c_bad_block_c2"),
    CheckDef("lines_errors", "§5 LINES", "LINES/STOP_AT without a job: NO_JOB; a gap or past last_line: OUT_OF_RANGE",
             "c_lines_errors"),
    CheckDef("credits", "§3 Credits", "free_lines/free_bytes per block (dropped leading lines), OVERRUN", "c_credits"),
    CheckDef("sequence", "§3 Sequenced", "a dropped frame: NAK, nothing taken after the gap; retransmit; duplicates",
             "c_sequence"),
    CheckDef("abort", "§4 ABORT", "ABORT flushes; through_seq discards frames sent before it; other job: NO_JOB",
             "c_abort"),
    CheckDef("stop_at", "§5 STOP_AT", "STOP_AT clamps to last_line; before next_line: STOPPED", "c_stop_at"),
    CheckDef("heartbeat", "§3 Heartbeats", "heartbeats alone keep an ACTIVE job from HOST_LOST", "c_heartbeat"),
    CheckDef("host_lost", "§3 Heartbeats (HOST_LOST)", "1 s of silence: HOST_LOST; a heartbeat does not leave it, "
             "CONFIGURE does", "c_host_lost"),
    CheckDef("fire_codec1", "§5 Firing / §6 Codec 1", "codec-1 blocks fire each line once as the encoder moves; "
             "credits return; DONE", "c_fire_codec1", needs_drive=True),
    CheckDef("fire_codec2", "§5 Firing / §6b Codec 2", "codec-2 blocks on the tile fire each line once; DONE",
             "c_fire_codec2", needs_drive=True),
    CheckDef("underrun", "§5 UNDERRUN", "a due line not buffered: UNDERRUN, fault, nothing fires after",
             "c_underrun", needs_drive=True),
    CheckDef("stop_at_firing", "§5 STOP_AT (firing)", "firing stops at the STOP_AT line: STOPPED",
             "c_stop_at_firing", needs_drive=True),
]
CHECK_NAMES = [c.name for c in CHECKS]


def _after_or_eq(a: int, b: int) -> bool:
    """a >= b in sequence space."""
    return (a - b) % SEQ_MOD < SEQ_MOD // 2


class DriverSuite:
    def __init__(self, url: str, *, baudrate: int = 3_000_000, drive_url: str | None = None,
                 drive_map: str = "generic-cia402", lines_per_rev: int = 10_000, jog_rps: float = 0.05,
                 time_scale: float = 1.0, log=None):
        self.url = url
        self.link = RawDriverLink(url, baudrate)
        self.drive_url = drive_url
        self.drive_map = drive_map
        self.L = int(lines_per_rev)
        self.jog_rps = float(jog_rps)
        self.time_scale = float(time_scale)
        self.drive = None
        self.info: P.HelloReply | None = None
        self.seq = 0
        self.keepalive = True
        self._hb_task = None
        self._job = JOB_BASE
        self.tile = None
        self.tile_id = 0
        self.codec2 = False
        self.log = log or (lambda s: None)

    # ------------------------------------------------------------------ plumbing
    async def _heartbeats(self):
        t0 = time.monotonic()
        while True:
            await asyncio.sleep(0.1)
            if self.keepalive:
                self.link.send(P.Heartbeat(host_ms=int((time.monotonic() - t0) * 1000) & 0xFFFFFFFF))

    def next_job(self) -> int:
        self._job += 1
        return self._job

    def sseq(self, msg) -> int:
        """Send a sequenced frame with the next sequence number; returns that number."""
        s = self.seq
        self.link.send(msg, seq=s)
        self.seq = (s + 1) % SEQ_MOD
        return s

    async def status(self, pred=lambda s: True, timeout: float = 1.0, since: int | None = None) -> P.Status | None:
        m = self.link.mark() if since is None else since
        return await self.link.wait(lambda x: isinstance(x, P.Status) and pred(x), timeout, m)

    async def acked(self, mark: int, timeout: float = 1.5, what: str = "the frames") -> P.Status:
        """The first STATUS after ``mark`` whose ack covers everything sent so far."""
        want = self.seq
        st = await self.link.wait(lambda x: isinstance(x, P.Status) and x.ack == want, timeout, mark)
        if st is None:
            last = self.link.since(mark, P.Status)
            raise CheckFailed(f"no STATUS acked {what} (ack {want}) within {timeout} s; last ack "
                              f"{last[-1].ack if last else 'none'}")
        return st

    async def error(self, mark: int, timeout: float = 1.0, pred=lambda e: True) -> P.Error | None:
        return await self.link.wait(lambda x: isinstance(x, P.Error) and pred(x), timeout, mark)

    async def expect_error(self, mark: int, code: int, ref_type: int, ref_seq: int | None, what: str,
                           timeout: float = 1.0) -> P.Error:
        e = await self.error(mark, timeout)
        name = P.ErrorCode.NAMES.get(code, code)
        ensure(e is not None, f"{what}: no ERROR {name} within {timeout} s")
        ensure(e.code == code, f"{what}: ERROR {e.code_name} ({e.text!r}), expected {name}")
        ensure(e.ref_type == ref_type, f"{what}: ERROR ref_type 0x{e.ref_type:02x}, expected 0x{ref_type:02x}")
        if ref_seq is not None:
            ensure(e.ref_seq == ref_seq & 0xFFFF, f"{what}: ERROR ref_seq {e.ref_seq}, expected {ref_seq & 0xFFFF}")
        return e

    async def no_error(self, mark: int, what: str, timeout: float = 0.3) -> None:
        e = await self.error(mark, timeout)
        ensure(e is None, f"{what}: unexpected ERROR {e.code_name if e else ''} ({e.text if e else ''!r})")

    async def configure(self, first: int, last: int, *, job_id: int | None = None, codec: int = 1,
                        tile_id: int = 0) -> P.Status:
        job_id = self.next_job() if job_id is None else job_id
        m = self.link.mark()
        self.sseq(P.Configure(job_id=job_id, first_line=first, last_line=last, lines_per_rev=self.L,
                              nozzles=NOZZLES, bits_per_pixel=BPP, codec=codec, tile_id=tile_id))
        st = await self.acked(m, what="CONFIGURE")
        e = self.link.since(m, P.Error)
        ensure(not e, f"CONFIGURE {first}..{last} codec {codec} refused: {e[0].code_name if e else ''} "
                      f"{e[0].text if e else ''!r}")
        st = await self.status(lambda s: s.job_id == job_id and s.state == P.State.ACTIVE, 1.0, since=m)
        ensure(st is not None, f"CONFIGURE {first}..{last} (job {job_id}): no STATUS with the job ACTIVE")
        return st

    async def abort_all(self) -> P.Status | None:
        m = self.link.mark()
        self.link.send(P.Abort(job_id=0, through_seq=self.seq))
        return await self.status(lambda s: s.state in (P.State.ABORTED, P.State.IDLE), 1.0, since=m)

    def block(self, first: int, count: int, seed: int = 0) -> P.LineBlock:
        rng = np.random.default_rng(seed)
        lv = np.zeros((count, NOZZLES), np.uint8)
        lv[:, 2:12] = rng.integers(0, 4, (count, 10))
        bl = P.encode_line_blocks(first, lv, BPP, max_lines=count)
        ensure(len(bl) == 1, "test block did not fit one frame")
        return bl[0]

    async def hello(self, major=P.VERSION[0], minor=1, max_payload=P.MAX_PAYLOAD):
        nonce = random.getrandbits(32)
        m = self.link.mark()
        self.link.send(P.Hello(version_major=major, version_minor=minor, max_payload=max_payload, nonce=nonce))
        rep = await self.link.wait(lambda x: isinstance(x, P.HelloReply), 3.0, m)
        return rep, nonce, m

    # ------------------------------------------------------------------ run
    async def run(self, only: list[str] | None = None, confirm=None) -> list[Result]:
        results = [Result(c.name, c.section, c.title) for c in CHECKS]
        await self.link.open()
        self._hb_task = asyncio.get_running_loop().create_task(self._heartbeats())
        try:
            rep, nonce, _ = await self.hello()
            if rep is None:
                for r in results:
                    r.status, r.detail = "FAIL", f"no HELLO_REPLY from {self.url} within 3 s"
                return results
            self.info = rep
            self.seq = rep.next_seq
            self.codec2 = rep.version_minor >= 1 and bool(rep.codec_mask & (1 << P.CODEC_TILE))
            await self.abort_all()
            if self.drive_url and any(c.needs_drive and (not only or c.name in only) for c in CHECKS):
                if confirm is not None and not confirm():
                    self.drive_url = None
                    self.log("not confirmed: the checks that fire lines are skipped")
                else:
                    await self._drive_on()
            for c, r in zip(CHECKS, results):
                if only and c.name not in only:
                    r.status, r.detail = "N/A", "not selected (--only)"
                    continue
                if c.needs_drive and self.drive is None:
                    r.status, r.detail = "SKIP", "needs --drive URL (the encoder must move to fire lines)"
                    continue
                t0 = time.monotonic()
                self.keepalive = True
                try:
                    detail = await getattr(self, c.fn)()
                    r.status, r.detail = "PASS", detail or ""
                except CheckSkipped as e:
                    r.status, r.detail = "N/A", str(e)
                except CheckIncomplete as e:
                    r.status, r.detail = "SKIP", str(e)
                except CheckFailed as e:
                    r.status, r.detail = "FAIL", str(e)
                except (OSError, P.ProtocolError, RuntimeError) as e:
                    r.status, r.detail = "FAIL", f"{type(e).__name__}: {e}"
                r.seconds = time.monotonic() - t0
                self.log(f"{r.status:4} {c.name:15} {r.detail}")
                self.keepalive = True
                await self._recover(flush=r.status == "FAIL")
        finally:
            try:
                await self.abort_all()
            except Exception:
                pass
            await self._drive_off()
            if self._hb_task is not None:
                self._hb_task.cancel()
                try:
                    await self._hb_task
                except asyncio.CancelledError:
                    pass
            await self.link.close()
        return results

    async def _recover(self, flush: bool) -> None:
        """Between checks: after a failure flush any half frame the driver may wait for; resync seq from a
        HELLO; abort."""
        if flush:
            mp = self.info.max_payload if self.info else P.MAX_PAYLOAD
            self.link.send_raw(bytes(mp + P.OVERHEAD))
        rep, _, _ = await self.hello()
        if rep is not None:
            self.seq = rep.next_seq
        await self.abort_all()

    # ------------------------------------------------------------------ the drive (encoder)
    async def _drive_on(self) -> None:
        from ..motion import DriveClient
        self.drive = DriveClient(self.drive_url, self.drive_map, poll_hz=20, time_scale=self.time_scale)
        await self.drive.connect()
        await self.drive.fault_reset()
        await self.drive.enable()
        await self.drive.set_velocity(self.jog_rps, wait=True)

    async def _drive_off(self) -> None:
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

    async def _job_ahead(self, count: int, lead_s: float = 0.6) -> tuple[int, int]:
        """A configure-able range of ``count`` lines starting ``lead_s`` ahead of the encoder."""
        st = await self.configure(0, 0)            # any job: STATUS reports the encoder under our L
        enc = st.encoder_line
        await self.abort_all()
        first = enc + int(self.lines_per_s() * lead_s) + 50
        return first, first + count - 1

    async def _fire_job(self, codec: int) -> str:
        K = 600
        first, last = await self._job_ahead(K)
        tid = self.tile_id if codec == P.CODEC_TILE else 0
        st0 = await self.configure(first, last, codec=codec, tile_id=tid)
        m = self.link.mark()
        nbytes = 0
        if codec == P.CODEC_TILE:
            runs = [[(2, 9)] if (i // 7) % 2 else [(0, 3), (5, 16)] for i in range(K)]
            offs = np.cumsum([0] + [len(r) for r in runs])
            S = np.array([a for r in runs for a, _ in r])
            E = np.array([b for r in runs for _, b in r])
            blocks = P.encode_run_blocks(first, (offs, S, E), NOZZLES, BPP, max_lines=200)
        else:
            blocks = [self.block(first + i, 200, seed=i) for i in range(0, K, 200)]
        for b in blocks:
            self.sseq(b)
            nbytes += b.nbytes
        st = await self.acked(m, what="the job's blocks")
        ensure(st.buffered_end == last + 1, f"after the blocks buffered_end is {st.buffered_end}, expected {last + 1}")
        ensure(st.free_lines == self.info.buffer_lines - K and st.free_bytes == self.info.buffer_bytes - nbytes,
               f"credits after {K} lines / {nbytes} bytes: free {st.free_lines} / {st.free_bytes}, expected "
               f"{self.info.buffer_lines - K} / {self.info.buffer_bytes - nbytes}")
        timeout = (last - st.encoder_line) / self.lines_per_s() + 3.0
        done = await self.status(lambda s: s.state != P.State.ACTIVE, timeout, since=m)
        last_st = self.link.since(m, P.Status)[-1]
        ensure(done is not None, f"job {first}..{last} still ACTIVE after {timeout:.1f} s: last_fired "
                                 f"{last_st.last_fired}, encoder {last_st.encoder_line}")
        ensure(done.state == P.State.DONE, f"job ended in {done.state_name} (faults {done.fault_names}), last_fired "
                                           f"{done.last_fired} of {first}..{last}")
        ensure(done.last_fired == last and done.next_line == last + 1,
               f"DONE with last_fired {done.last_fired}, next_line {done.next_line}; expected {last}, {last + 1}")
        fired = (done.lines_fired - st0.lines_fired) & 0xFFFFFFFF
        ensure(fired == K, f"lines_fired grew by {fired}, the job has {K} lines (each must fire exactly once)")
        ensure(done.underruns == st0.underruns, "underruns grew during a fully buffered job")
        fin = await self.status(since=self.link.mark())
        ensure(fin.free_lines == self.info.buffer_lines and fin.free_bytes == self.info.buffer_bytes,
               f"credits did not come back after firing: free {fin.free_lines} / {fin.free_bytes}")
        return f"{K} lines in {len(blocks)} blocks fired once each at {self.lines_per_s():.0f} lines/s; credits back"

    # ------------------------------------------------------------------ the checks
    async def c_hello(self):
        rep, nonce, m = await self.hello()
        ensure(rep is not None, "no HELLO_REPLY within 3 s")
        ensure(rep.nonce == nonce, f"HELLO_REPLY nonce 0x{rep.nonce:08x}, the HELLO sent 0x{nonce:08x}")
        ensure(rep.version_major == 1, f"HELLO_REPLY version {rep.version_major}.{rep.version_minor}, expected 1.x")
        ensure(64 <= rep.max_payload <= P.MAX_PAYLOAD, f"max_payload {rep.max_payload} outside 64..{P.MAX_PAYLOAD}")
        ensure(rep.buffer_lines >= 1 and rep.buffer_bytes >= 1, "buffer_lines / buffer_bytes is 0")
        ensure(rep.bpp_mask & 0b10110 and not rep.bpp_mask & ~0b10110 & 0xFF,
               f"bpp_mask 0x{rep.bpp_mask:02x}: only bits 1, 2, 4 may be set, at least one")
        ensure(rep.bpp_mask & (1 << BPP), f"bpp_mask 0x{rep.bpp_mask:02x} lacks 2 bpp (the suite's jobs need it)")
        if rep.version_minor >= 1:
            ensure(rep.codec_mask & 0b10, f"codec_mask 0x{rep.codec_mask:02x} lacks codec 1 (every 1.x driver)")
            ts = await self.link.wait(lambda x: isinstance(x, P.TileStatus), 0.5, m)
            order = [x for x in self.link.since(m) if x is rep or x is ts]
            ensure(ts is not None and order == [rep, ts], "a 1.1 driver must send TILE_STATUS right after its "
                                                          "HELLO_REPLY to a 1.1 HELLO")
        rep2, _, _ = await self.hello()
        ensure(rep2 is not None and rep2.next_seq == rep.next_seq,
               f"a second HELLO changed next_seq {rep.next_seq} -> {rep2.next_seq if rep2 else None} (the driver "
               f"never resets expected)")
        return (f"{rep.firmware!r} {rep.version_major}.{rep.version_minor}, buffer {rep.buffer_lines} lines / "
                f"{rep.buffer_bytes} B, max_payload {rep.max_payload}, codecs {sorted(P.codecs_of(rep.codec_mask))}")

    async def c_version(self):
        rep, _, m = await self.hello(1, 0)
        ensure(rep is not None, "no HELLO_REPLY to a 1.0 HELLO")
        await asyncio.sleep(0.3)
        ts = self.link.since(m, P.TileStatus)
        ensure(not ts, "TILE_STATUS sent to a 1.0 host (it does not know the message)")
        m = self.link.mark()
        self.link.send(P.Hello(version_major=2, version_minor=0, nonce=5))
        await self.expect_error(m, P.ErrorCode.VERSION, P.Hello.TYPE, 0, "HELLO 2.0")
        return "1.0 HELLO: no TILE_STATUS; 2.0 HELLO: ERROR VERSION"

    async def c_status(self):
        m = self.link.mark()
        t0 = time.monotonic()
        await asyncio.sleep(1.0)
        sts = self.link.since(m, P.Status)
        dt = time.monotonic() - t0
        ensure(len(sts) >= 3, f"{len(sts)} STATUS in {dt:.2f} s; the driver sends one every 50 ms")
        t = [a for a, x in self.link.inbox[m:] if isinstance(x, P.Status)]
        gap = float(np.median(np.diff(t)))
        ensure(gap <= 0.1, f"STATUS every {gap * 1000:.0f} ms (median of {len(t) - 1} gaps); the driver sends one "
                           f"every 50 ms when nothing else happens")
        bad = [s.ack for s in sts if s.ack != self.seq]
        ensure(not bad, f"STATUS ack {bad[0] if bad else ''} while the driver expects {self.seq}")
        return f"{len(sts)} STATUS in {dt:.2f} s (median gap {gap * 1000:.0f} ms), ack = {self.seq}"

    async def _status_gaps(self, seconds: float) -> tuple[int, float]:
        m = self.link.mark()
        await asyncio.sleep(seconds)
        t = [a for a, x in self.link.inbox[m:] if isinstance(x, P.Status)]
        return len(t), (float(np.median(np.diff(t))) if len(t) >= 2 else float("inf"))

    async def c_idle_status(self):
        if (self.info.version_major, self.info.version_minor) < (1, 2):
            raise CheckSkipped(f"a {self.info.version_major}.{self.info.version_minor} board (the idle period is 1.2)")
        slow, lo, hi = P.IDLE_STATUS_S, 0.6 * P.IDLE_STATUS_S, 1.5 * P.IDLE_STATUS_S
        rep, _, _ = await self.hello(minor=2)
        ensure(rep is not None, "no HELLO_REPLY to a 1.2 HELLO")
        await self.abort_all()
        await asyncio.sleep(0.2)                 # the answers to HELLO and ABORT are not periodic
        n, gap = await self._status_gaps(4 * slow)
        ensure(lo <= gap <= hi, f"HELLO 1.2, no job: STATUS every {gap * 1000:.0f} ms ({n} in {4 * slow:g} s), "
                                f"expected {slow * 1000:.0f} ms (section 3, Idle STATUS period)")
        await self.configure(0, 999)
        n2, gap2 = await self._status_gaps(0.6)
        ensure(gap2 <= 0.1, f"HELLO 1.2, a job ACTIVE: STATUS every {gap2 * 1000:.0f} ms, expected 50 ms")
        await self.abort_all()
        rep, _, _ = await self.hello(minor=1)
        await asyncio.sleep(0.1)
        n3, gap3 = await self._status_gaps(0.6)
        ensure(gap3 <= 0.1, f"HELLO 1.1 after 1.2, no job: STATUS every {gap3 * 1000:.0f} ms, expected 50 ms "
                            f"(each HELLO asks anew)")
        return (f"idle {gap * 1000:.0f} ms after HELLO 1.2, {gap2 * 1000:.0f} ms with a job, "
                f"{gap3 * 1000:.0f} ms idle after HELLO 1.1")

    async def c_configure(self):
        job = self.next_job()
        st = await self.configure(1000, 1999, job_id=job)
        i = self.info
        for k, want in (("next_line", 1000), ("buffered_end", 1000), ("last_fired", 999), ("stop_line", 1999),
                        ("faults", 0), ("free_lines", i.buffer_lines), ("free_bytes", i.buffer_bytes)):
            ensure(getattr(st, k) == want, f"after CONFIGURE 1000..1999: {k} = {getattr(st, k)}, expected {want}")
        return "job, lines, faults and credits as section 5 says"

    async def c_bad_config(self):
        job = self.next_job()
        await self.configure(0, 999, job_id=job)
        base = dict(job_id=job + 1, first_line=0, last_line=99, lines_per_rev=self.L, nozzles=NOZZLES,
                    bits_per_pixel=BPP)
        bad = [("nozzles 0", dict(nozzles=0)), ("bpp 3", dict(bits_per_pixel=3)),
               ("lines_per_rev 0", dict(lines_per_rev=0)), ("last_line < first_line", dict(first_line=10, last_line=9))]
        if self.codec2:        # the 28-byte CONFIGURE is a 1.1 message (a 1.0 board: BAD_MESSAGE, section 9)
            bad += [("codec 3", dict(codec=3)), ("codec 2 with a tile it does not hold", dict(codec=2, tile_id=0x7E57AB1E))]
        if self.info.max_nozzles < 65535:
            bad.append(("nozzles > max_nozzles", dict(nozzles=self.info.max_nozzles + 1)))
        W = (self.info.max_payload - 64) * 8 // BPP + 16    # nozzles whose 2-bpp line is > max_payload - 64 bytes
        if W <= 65535:
            bad.append((f"{W} nozzles: a line larger than a frame", dict(nozzles=W)))
        for what, kw in bad:
            m = self.link.mark()
            s = self.sseq(P.Configure(**{**base, **kw}))
            await self.expect_error(m, P.ErrorCode.BAD_CONFIG, P.Configure.TYPE, s, f"CONFIGURE with {what}")
            st = await self.acked(m, what=f"the refused CONFIGURE ({what})")
            ensure(st.job_id == job and st.state == P.State.ACTIVE,
                   f"after a refused CONFIGURE ({what}) the job is {st.job_id} {st.state_name}, expected {job} ACTIVE")
        return f"{len(bad)} invalid CONFIGUREs refused, acked, the job kept"

    async def c_bad_message(self):
        job = self.next_job()
        await self.configure(0, 999, job_id=job)
        m = self.link.mark()
        self.link.send_raw(_raw_frame(0x7E, 0, 0, b""))
        await self.expect_error(m, P.ErrorCode.BAD_MESSAGE, 0x7E, 0, "a frame of unknown type 0x7e")
        m = self.link.mark()
        s = self.seq
        self.link.send_raw(_raw_frame(P.StopAt.TYPE, 1, s, b"\x01\x00"))
        self.seq = (s + 1) % SEQ_MOD
        await self.expect_error(m, P.ErrorCode.BAD_MESSAGE, P.StopAt.TYPE, s, "STOP_AT with a 2-byte payload")
        await self.acked(m, what="the bad STOP_AT (a bad message in order is acked)")
        m = self.link.mark()
        s = self.sseq(P.Configure(job_id=job + 1, first_line=0, last_line=9, lines_per_rev=self.L, nozzles=NOZZLES,
                                  bits_per_pixel=BPP, reserved=1))
        await self.expect_error(m, P.ErrorCode.BAD_MESSAGE, P.Configure.TYPE, s, "CONFIGURE with reserved byte 19 = 1")
        st = await self.acked(m, what="the CONFIGURE with a reserved byte")
        ensure(st.job_id == job, f"a CONFIGURE with a non-zero reserved byte was executed (job {st.job_id})")
        m = self.link.mark()
        s = self.seq
        self.link.send_raw(_raw_frame(P.Heartbeat.TYPE, 1, s, b"\0\0\0\0"))     # wrong flags, in order
        self.seq = (s + 1) % SEQ_MOD
        await self.expect_error(m, P.ErrorCode.BAD_MESSAGE, P.Heartbeat.TYPE, s, "HEARTBEAT with flag SEQUENCED")
        await self.acked(m, what="the HEARTBEAT with flag SEQUENCED (in order: acked)")
        return "unknown type, short payload, reserved byte, wrong flags: BAD_MESSAGE; in-order ones acked"

    async def c_bad_crc(self):
        job = self.next_job()
        await self.configure(0, 999, job_id=job)
        st0 = await self.status()
        m = self.link.mark()
        frame = bytearray(P.encode(P.StopAt(line=10), seq=self.seq))
        frame[13] ^= 0x10                                  # a payload bit: only the frame CRC can see it
        self.link.send_raw(bytes(frame))
        await asyncio.sleep(0.3)
        sts = self.link.since(m, P.Status)
        ensure(sts, "no STATUS for 0.3 s")
        ensure(all(s.ack == self.seq for s in sts), f"a frame with a bad CRC was acked (ack {sts[-1].ack})")
        ensure(all(s.stop_line == st0.stop_line for s in sts), "a frame with a bad CRC was executed (stop_line moved)")
        ensure((sts[-1].crc_errors - st0.crc_errors) & 0xFFFFFFFF >= 1,
               f"STATUS crc_errors did not grow ({st0.crc_errors} -> {sts[-1].crc_errors})")
        ensure(not self.link.since(m, P.Error), "an ERROR answered a corrupt frame (only intact frames are answered)")
        m = self.link.mark()
        self.sseq(P.StopAt(line=10))
        st = await self.acked(m, what="the intact STOP_AT after the corrupt one")
        ensure(st.stop_line == 10, f"the intact STOP_AT(10) gave stop_line {st.stop_line}")
        return f"dropped and counted (crc_errors {st0.crc_errors} -> {sts[-1].crc_errors}), then the intact copy taken"

    async def c_oversize(self):
        job = self.next_job()
        await self.configure(0, 999, job_id=job)
        st0 = await self.status()
        n = min(self.info.max_payload, P.MAX_PAYLOAD) + 1
        head = bytes([P.StopAt.TYPE, 1]) + (self.seq).to_bytes(2, "little") + b"\0\0" + n.to_bytes(2, "little")
        hdr = P.SYNC + head + (zlib.crc32(head) & 0xFFFF).to_bytes(2, "little")
        m = self.link.mark()
        self.link.send_raw(hdr + P.encode(P.StopAt(line=20), seq=self.seq))
        self.seq = (self.seq + 1) % SEQ_MOD
        st = await self.status(lambda s: s.ack == self.seq, 0.6, since=m)
        ensure(st is not None, f"a header announcing {n} bytes (more than max_payload {self.info.max_payload}) was "
                               f"not rejected at once: the intact frame right behind it was not acked in 0.6 s")
        ensure(st.stop_line == 20, f"the frame behind the oversize header gave stop_line {st.stop_line}, expected 20")
        ensure((st.crc_errors - st0.crc_errors) & 0xFFFFFFFF >= 1, "the oversize header was not counted in crc_errors")
        return f"len {n} rejected at once, the next frame taken"

    async def c_tile(self):
        if not self.codec2:
            raise CheckSkipped("the driver does not decode codec 2 (protocol 1.0 board): no tile")
        rng = np.random.default_rng(4)
        tile = rng.integers(0, 4, (4, NOZZLES)).astype(np.uint8)
        tid = P.tile_id_of(tile, BPP)
        chunk = 12
        msgs = P.tile_messages(tid, tile, BPP, max_payload=chunk + P.TILE_DATA_HEADER_LEN)
        # a bad CRC first: BAD_TILE and no tile held
        bad = [P.TileBegin(**{**_fields(msgs[0]), "crc": msgs[0].crc ^ 1})] + msgs[1:]
        m = self.link.mark()
        for x in bad:
            s = self.sseq(x)
        await self.expect_error(m, P.ErrorCode.BAD_TILE, P.TileEnd.TYPE, s, "a tile whose CRC-32 does not match")
        ts = await self.link.wait(lambda x: isinstance(x, P.TileStatus), 1.0, m)
        ensure(ts is not None and ts.tile_state == P.TileState.NONE,
               f"after a bad-CRC upload TILE_STATUS is {ts.as_dict() if ts else None}, expected state NONE")
        for what, tb in (("period 0", P.TileBegin(tile_id=tid, period=0, nozzles=NOZZLES, bits_per_pixel=BPP,
                                                   total_bytes=0, crc=0)),
                         ("tile_id 0", P.TileBegin(tile_id=0, period=4, nozzles=NOZZLES, bits_per_pixel=BPP,
                                                   total_bytes=msgs[0].total_bytes, crc=msgs[0].crc))):
            m = self.link.mark()
            s = self.sseq(tb)
            await self.expect_error(m, P.ErrorCode.BAD_TILE, P.TileBegin.TYPE, s, f"TILE_BEGIN with {what}")
        m = self.link.mark()
        for x in msgs:
            self.sseq(x)
        await self.acked(m, what="the tile upload")
        ts = await self.link.wait(lambda x: isinstance(x, P.TileStatus), 1.0, m)
        ensure(ts is not None, "no TILE_STATUS after TILE_END")
        ensure(ts.tile_state == P.TileState.READY and ts.tile_id == tid and ts.received == ts.total_bytes ==
               msgs[0].total_bytes and ts.period == 4 and ts.nozzles == NOZZLES,
               f"after a good upload TILE_STATUS is {ts.as_dict()}, expected READY tile 0x{tid:08x}")
        err = self.link.since(m, P.Error)
        ensure(not err, f"ERROR during a good upload: {err[0].code_name if err else ''} {err[0].text if err else ''}")
        self.tile, self.tile_id = tile, tid
        return f"{len(msgs) - 2} TILE_DATA chunks, READY 0x{tid:08x}; bad CRC, period 0, id 0 refused"

    async def _bad_blocks(self, codec: int):
        src = VECTORS / "bad_blocks.json"
        if not src.is_file():
            raise CheckIncomplete(f"{src} not found (the golden vectors ship with the source tree): run check-driver "
                               f"from a checkout of helixhost")
        cases = [b for b in json.loads(src.read_text())["blocks"] if b["codec"] == codec]
        n = 0
        for b in cases:
            job = self.next_job()
            if codec == P.CODEC_TILE:
                await self.configure(0, 999, job_id=job, codec=2, tile_id=self.tile_id)
            else:
                await self.configure(0, 999, job_id=job)
            payload = bytearray.fromhex(b["payload_hex"])
            if b["nozzles"] != NOZZLES:      # the pad-bits case: a job of its own width
                m = self.link.mark()
                self.sseq(P.Configure(job_id=job, first_line=0, last_line=999, lines_per_rev=self.L,
                                      nozzles=b["nozzles"], bits_per_pixel=BPP))
                await self.acked(m, what="CONFIGURE")
            m = self.link.mark()
            s = self.seq
            self.link.send_raw(_raw_frame(P.LineBlock.TYPE, 1, s, bytes(payload)))
            self.seq = (s + 1) % SEQ_MOD
            await self.expect_error(m, P.ErrorCode.BAD_BLOCK, P.LineBlock.TYPE, s, f"bad block {b['name']} "
                                                                                    f"({b['reason']})")
            st = await self.acked(m, what=f"bad block {b['name']}")
            st = await self.status(lambda x: x.faults & P.Fault.BAD_DATA, 0.5, since=m)
            ensure(st is not None, f"bad block {b['name']}: fault BAD_DATA not set")
            ensure(st.buffered_end == 0, f"bad block {b['name']}: lines were buffered (buffered_end {st.buffered_end})")
            n += 1
        return n

    async def c_bad_block_c1(self):
        n = await self._bad_blocks(P.CODEC_DRLE)
        if self.codec2:        # a codec-2 block in a codec-1 job
            job = self.next_job()
            await self.configure(0, 999, job_id=job)
            blk = P.encode_run_blocks(0, (np.array([0, 1]), np.array([0]), np.array([4])), NOZZLES, BPP)[0]
            m = self.link.mark()
            s = self.sseq(blk)
            await self.expect_error(m, P.ErrorCode.BAD_BLOCK, P.LineBlock.TYPE, s, "a codec-2 block in a codec-1 job")
            n += 1
        return f"{n} bad blocks refused with BAD_BLOCK and fault BAD_DATA"

    async def c_bad_block_c2(self):
        if not self.codec2 or self.tile is None:
            raise CheckSkipped("needs codec 2 and the test tile (check 'tile')")
        return f"{await self._bad_blocks(P.CODEC_TILE)} bad codec-2 blocks refused with BAD_BLOCK"

    async def c_lines_errors(self):
        await self.abort_all()
        m = self.link.mark()
        s = self.sseq(self.block(0, 10))
        await self.expect_error(m, P.ErrorCode.NO_JOB, P.LineBlock.TYPE, s, "LINES after ABORT (no job)")
        m = self.link.mark()
        s = self.sseq(P.StopAt(line=5))
        await self.expect_error(m, P.ErrorCode.NO_JOB, P.StopAt.TYPE, s, "STOP_AT after ABORT (no job)")
        await self.configure(0, 99)
        m = self.link.mark()
        s = self.sseq(self.block(10, 5))
        await self.expect_error(m, P.ErrorCode.OUT_OF_RANGE, P.LineBlock.TYPE, s, "LINES from 10 when 0 is next (gap)")
        m = self.link.mark()
        s = self.sseq(self.block(90, 20))
        await self.expect_error(m, P.ErrorCode.OUT_OF_RANGE, P.LineBlock.TYPE, s,
                                "LINES 90..109 in a job ending at 99")
        st = await self.acked(m, what="the refused blocks")
        ensure(st.buffered_end == 0, f"refused blocks were buffered (buffered_end {st.buffered_end})")
        return "NO_JOB, OUT_OF_RANGE (gap, past last_line), nothing buffered"

    async def c_credits(self):
        job = self.next_job()
        st0 = await self.configure(0, 60000, job_id=job)
        BL, BB = self.info.buffer_lines, self.info.buffer_bytes
        ensure(st0.free_lines == BL and st0.free_bytes == BB, f"fresh job: free {st0.free_lines} / {st0.free_bytes}, "
                                                              f"HELLO_REPLY says {BL} / {BB}")
        b1, b2, b3 = self.block(0, 100, 1), self.block(50, 100, 2), self.block(0, 100, 1)
        steps = [(b1, BL - 100, BB - b1.nbytes, 100, "block 0..99"),
                 (b2, BL - 150, BB - b1.nbytes - b2.nbytes, 150,
                  "block 50..149 (50 leading lines dropped: whole payload charged, 50 lines)"),
                 (b3, BL - 150, BB - b1.nbytes - b2.nbytes, 150, "block 0..99 again (all lines dropped: charged nothing)")]
        for b, fl, fb, be, what in steps:
            m = self.link.mark()
            self.sseq(b)
            st = await self.acked(m, what=what)
            ensure((st.free_lines, st.free_bytes, st.buffered_end) == (fl, fb, be),
                   f"after {what}: free_lines {st.free_lines}, free_bytes {st.free_bytes}, buffered_end "
                   f"{st.buffered_end}; expected {fl}, {fb}, {be}")
        n = st.free_lines + 1
        if n <= 0xFFFF:
            big = P.LineBlock(first_line=150, count=n, nozzles=NOZZLES, bits_per_pixel=BPP,
                              data=bytes([0x7F] * (n // 64) + ([0x40 + n % 64 - 1] if n % 64 else [])))
            m = self.link.mark()
            s = self.sseq(big)
            await self.expect_error(m, P.ErrorCode.OVERRUN, P.LineBlock.TYPE, s, f"a block of {n} lines with "
                                                                               f"{n - 1} free")
            st2 = await self.acked(m, what="the OVERRUN block")
            st2 = await self.status(lambda x: x.faults & P.Fault.OVERRUN, 0.5, since=m)
            ensure(st2 is not None and st2.buffered_end == 150 and st2.free_lines == st.free_lines,
                   "OVERRUN: fault not set or the block was (partly) taken")
            extra = "; OVERRUN refused"
        else:
            extra = f"; OVERRUN not checked (free_lines {n - 1} > a block's 65535)"
        return "credits per block as section 3 says" + extra

    async def c_sequence(self):
        job = self.next_job()
        await self.configure(0, 999, job_id=job)
        s = self.seq
        a, b = self.block(0, 10, 1), self.block(10, 10, 2)
        m = self.link.mark()
        self.link.send(b, seq=s + 1)                     # a (seq s) is "lost"
        st = await self.status(lambda x: x.flags & P.Status.FLAG_NAK, 1.0, since=m)
        ensure(st is not None, f"a frame after a gap (seq {s + 1} while {s} is expected): no STATUS with NAK")
        ensure(st.ack == s and st.buffered_end == 0, f"the frame after the gap was taken (ack {st.ack}, "
                                                     f"buffered_end {st.buffered_end})")
        m = self.link.mark()
        self.link.send(a, seq=s)
        self.link.send(b, seq=s + 1)                      # retransmit from ack
        self.seq = (s + 2) % SEQ_MOD
        st = await self.acked(m, what="the retransmitted frames")
        ensure(st.buffered_end == 20, f"after the retransmit buffered_end is {st.buffered_end}, expected 20")
        m = self.link.mark()
        self.link.send(a, seq=s)                          # a duplicate
        await asyncio.sleep(0.2)
        sts = self.link.since(m, P.Status)
        ensure(sts and sts[-1].ack == self.seq and sts[-1].buffered_end == 20,
               "a duplicate frame changed ack or the buffer")
        await self.no_error(m, "a duplicate frame", 0.05)
        return f"NAK on the gap, retransmit taken (ack {self.seq}), duplicate re-acked and ignored"

    async def c_abort(self):
        job = self.next_job()
        await self.configure(0, 999, job_id=job)
        m = self.link.mark()
        self.sseq(self.block(0, 50))
        await self.acked(m, what="a block")
        m = self.link.mark()
        self.link.send(P.Abort(job_id=job, through_seq=self.seq))
        st = await self.status(lambda x: x.state == P.State.ABORTED, 1.0, since=m)
        ensure(st is not None, f"ABORT of job {job}: no STATUS ABORTED")
        ensure(st.free_lines == self.info.buffer_lines and st.free_bytes == self.info.buffer_bytes,
               f"ABORT did not flush the buffer: free {st.free_lines} / {st.free_bytes}")
        # frames sent before an ABORT that overtakes them: acked, not executed
        s = self.seq
        job2 = self.next_job()
        m = self.link.mark()
        self.link.send(P.Abort(job_id=0, through_seq=s + 2))
        self.link.send(P.Configure(job_id=job2, first_line=0, last_line=99, lines_per_rev=self.L, nozzles=NOZZLES,
                                   bits_per_pixel=BPP), seq=s)
        self.link.send(P.StopAt(line=5), seq=s + 1)
        self.seq = (s + 2) % SEQ_MOD
        st = await self.acked(m, what="the frames before through_seq")
        await asyncio.sleep(0.1)
        st = self.link.since(m, P.Status)[-1]
        ensure(st.state == P.State.ABORTED and st.job_id != job2,
               f"frames with seq < through_seq were executed after the ABORT (state {st.state_name}, job {st.job_id})")
        await self.configure(0, 99, job_id=job2)      # seq = through_seq: executed
        m = self.link.mark()
        self.link.send(P.Abort(job_id=job2 + 1000, through_seq=self.seq))
        await self.expect_error(m, P.ErrorCode.NO_JOB, P.Abort.TYPE, 0, "ABORT of another job id")
        st = await self.status(since=m)
        ensure(st.state == P.State.ACTIVE and st.job_id == job2, "an ABORT of another job id aborted the job")
        return "flush; through_seq exclusive (seq < through_seq acked, not run; = through_seq run); other job NO_JOB"

    async def c_stop_at(self):
        await self.configure(1000, 1999)
        m = self.link.mark()
        self.sseq(P.StopAt(line=5000))
        st = await self.acked(m, what="STOP_AT 5000")
        ensure(st.stop_line == 1999 and st.state == P.State.ACTIVE,
               f"STOP_AT past last_line: stop_line {st.stop_line} {st.state_name}, expected 1999 ACTIVE")
        m = self.link.mark()
        self.sseq(P.StopAt(line=999))
        st = await self.acked(m, what="STOP_AT 999")
        st = await self.status(lambda x: x.state == P.State.STOPPED, 0.5, since=m)
        ensure(st is not None and st.stop_line == 999, "STOP_AT before next_line did not give STOPPED with stop_line "
                                                       "999")
        return "clamped to last_line; STOPPED at once before next_line"

    async def c_heartbeat(self):
        await self.configure(0, 999)
        m = self.link.mark()
        await asyncio.sleep(1.6)
        bad = [s for s in self.link.since(m, P.Status) if s.state != P.State.ACTIVE or s.faults & P.Fault.HOST_LOST]
        ensure(not bad, f"with only HEARTBEATs every 100 ms the driver went {bad[0].state_name if bad else ''} "
                        f"(faults {bad[0].fault_names if bad else ''})")
        return "1.6 s of heartbeats only: still ACTIVE"

    async def c_host_lost(self):
        st0 = await self.configure(0, 999)
        self.keepalive = False
        t0 = time.monotonic()
        m = self.link.mark()
        st = await self.status(lambda x: x.state == P.State.HOST_LOST, 3.0, since=m)
        dt = time.monotonic() - t0
        ensure(st is not None, "3 s without any frame: the driver did not go HOST_LOST")
        ensure(dt >= 0.8, f"HOST_LOST after {dt:.2f} s of silence, host_timeout is 1 s")
        ensure(st.faults & P.Fault.HOST_LOST, "HOST_LOST without the fault bit 0x02")
        ensure(st.last_fired == st0.last_fired, "last_fired changed while the host was lost")
        self.keepalive = True
        m = self.link.mark()
        await asyncio.sleep(0.4)
        sts = self.link.since(m, P.Status)
        ensure(sts and all(s.state == P.State.HOST_LOST for s in sts),
               "HEARTBEATs after HOST_LOST changed the state (only CONFIGURE or ABORT leave it)")
        st = await self.configure(0, 999)
        ensure(st.faults == 0, f"CONFIGURE after HOST_LOST left faults {st.fault_names}")
        return f"HOST_LOST after {dt:.2f} s; heartbeats keep it; CONFIGURE leaves it"

    async def c_fire_codec1(self):
        return await self._fire_job(P.CODEC_DRLE)

    async def c_fire_codec2(self):
        if not self.codec2 or self.tile is None:
            raise CheckSkipped("needs codec 2 and the test tile (check 'tile')")
        return await self._fire_job(P.CODEC_TILE)

    async def c_underrun(self):
        K = 600
        first, last = await self._job_ahead(K)
        st0 = await self.configure(first, last)
        m = self.link.mark()
        self.sseq(self.block(first, 200))
        await self.acked(m, what="the first block")
        timeout = (last - st0.encoder_line) / self.lines_per_s() + 3.0
        st = await self.status(lambda x: x.state != P.State.ACTIVE, timeout, since=m)
        ensure(st is not None, "the arm passed the buffered lines and the job stayed ACTIVE")
        ensure(st.state == P.State.UNDERRUN and st.faults & P.Fault.UNDERRUN,
               f"expected UNDERRUN with its fault, got {st.state_name} {st.fault_names}")
        ensure(st.last_fired == first + 199, f"UNDERRUN with last_fired {st.last_fired}, expected {first + 199} "
                                             f"(every buffered line fires)")
        ensure(st.underruns == st0.underruns + 1, "underruns did not grow by 1")
        m = self.link.mark()
        self.sseq(self.block(first + 200, 200))        # late lines: buffered, but nothing fires until CONFIGURE
        await self.acked(m, what="a late block")
        await asyncio.sleep(0.5)
        st2 = self.link.since(m, P.Status)[-1]
        ensure(st2.last_fired == first + 199 and st2.state == P.State.UNDERRUN,
               f"lines fired after UNDERRUN (last_fired {st2.last_fired})")
        return f"UNDERRUN at line {first + 200}; nothing fired after it"

    async def c_stop_at_firing(self):
        K = 600
        first, last = await self._job_ahead(K)
        await self.configure(first, last)
        m = self.link.mark()
        for i in range(0, K, 200):
            self.sseq(self.block(first + i, 200, seed=i))
        stop = first + 299
        self.sseq(P.StopAt(line=stop))
        st0 = await self.acked(m, what="the blocks and STOP_AT")
        timeout = (last - st0.encoder_line) / self.lines_per_s() + 3.0
        st = await self.status(lambda x: x.state != P.State.ACTIVE, timeout, since=m)
        ensure(st is not None and st.state == P.State.STOPPED, f"expected STOPPED, got {st.state_name if st else None}")
        await asyncio.sleep(0.3)
        st = self.link.since(m, P.Status)[-1]
        ensure(st.last_fired == stop, f"STOPPED with last_fired {st.last_fired}, expected the STOP_AT line {stop}")
        return f"fired {first}..{stop}, then STOPPED"


def _raw_frame(typ: int, flags: int, seq: int, payload: bytes) -> bytes:
    import struct
    head = struct.pack("<BBHHH", typ, flags, seq & 0xFFFF, 0, len(payload))
    body = head + struct.pack("<H", zlib.crc32(head) & 0xFFFF) + payload
    return P.SYNC + body + struct.pack("<I", zlib.crc32(body))


def _fields(m) -> dict:
    return {k: getattr(m, k) for k in m.FIELDS}


def table(results: list[Result]) -> str:
    w1 = max(len(r.name) for r in results)
    w2 = max(len(r.section) for r in results)
    lines = [f"{'check':{w1}}  {'spec':{w2}}  result  detail", "-" * (w1 + w2 + 40)]
    for r in results:
        lines.append(f"{r.name:{w1}}  {r.section:{w2}}  {r.status:6}  {r.detail}")
    n = {k: sum(r.status == k for r in results) for k in ("PASS", "FAIL", "SKIP", "N/A")}
    lines.append(f"{n['PASS']} passed, {n['FAIL']} failed, {n['SKIP']} skipped (incomplete), {n['N/A']} not applicable")
    return "\n".join(lines)


def exit_code(results: list[Result]) -> int:
    """0 every check passed; 1 a check failed; 2 none failed but some were skipped (incomplete)."""
    if any(r.status == "FAIL" for r in results):
        return 1
    if any(r.status == "SKIP" for r in results):
        return 2
    return 0
