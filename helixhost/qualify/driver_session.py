"""The conformance suite's session with one driver board: sequence numbers, heartbeats, the waits on its
answers and the small jobs it configures (``helixhost check-driver``, :mod:`helixhost.qualify.driver`).

Every check of the suite is a function of a :class:`DriverSession` (``helixhost.qualify.driver_link_checks``,
``driver_job_checks``, ``driver_fire_checks``); the session talks to the board frame by frame through
:class:`~helixhost.qualify.rawlink.RawDriverLink` and judges it only by what it sends back.
"""
from __future__ import annotations

import asyncio
import random
import struct
import time
import zlib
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


def raw_frame(typ: int, flags: int, seq: int, payload: bytes) -> bytes:
    """A frame built by hand (any type, flags and payload, a correct CRC): what ``P.encode`` refuses to make."""
    head = struct.pack("<BBHHH", typ, flags, seq & 0xFFFF, 0, len(payload))
    body = head + struct.pack("<H", zlib.crc32(head) & 0xFFFF) + payload
    return P.SYNC + body + struct.pack("<I", zlib.crc32(body))


def fields_of(m) -> dict:
    return {k: getattr(m, k) for k in m.FIELDS}


class DriverSession:
    """One board, as the suite sees it: ``link`` (open/close), ``info`` (its HELLO_REPLY), ``seq`` (the next
    sequence number), ``keepalive`` (heartbeats every 100 ms while True), the test tile once uploaded
    (``tile``, ``tile_id``), ``codec2`` (the board decodes codec 2) and ``encoder`` (a
    :class:`~helixhost.qualify.driver_fire_checks.JogDrive` turning the lead screw, or None: no firing)."""

    def __init__(self, url: str, baudrate: int = 3_000_000, lines_per_rev: int = 10_000, log=None):
        self.url = url
        self.link = RawDriverLink(url, baudrate)
        self.L = int(lines_per_rev)
        self.info: P.HelloReply | None = None
        self.seq = 0
        self.keepalive = True
        self._hb_task = None
        self._job = JOB_BASE
        self.tile = None
        self.tile_id = 0
        self.codec2 = False
        self.encoder = None
        self.log = log or (lambda s: None)

    async def open(self) -> None:
        await self.link.open()
        self._hb_task = asyncio.get_running_loop().create_task(self._heartbeats())

    async def close(self) -> None:
        if self._hb_task is not None:
            self._hb_task.cancel()
            try:
                await self._hb_task
            except asyncio.CancelledError:
                pass
        await self.link.close()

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

    async def status_gaps(self, seconds: float) -> tuple[int, float]:
        m = self.link.mark()
        await asyncio.sleep(seconds)
        t = [a for a, x in self.link.inbox[m:] if isinstance(x, P.Status)]
        return len(t), (float(np.median(np.diff(t))) if len(t) >= 2 else float("inf"))

    async def recover(self, flush: bool) -> None:
        """Between checks: after a failure flush any half frame the driver may wait for; resync seq from a
        HELLO; abort."""
        if flush:
            mp = self.info.max_payload if self.info else P.MAX_PAYLOAD
            self.link.send_raw(bytes(mp + P.OVERHEAD))
        rep, _, _ = await self.hello()
        if rep is not None:
            self.seq = rep.next_seq
        await self.abort_all()
