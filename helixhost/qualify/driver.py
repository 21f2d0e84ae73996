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

Here: the table of checks and the runner. The session with the board (sequence numbers, heartbeats, waits) is
:mod:`~helixhost.qualify.driver_session`; the checks are functions of it, by concern: the link
(``driver_link_checks``), a job (``driver_job_checks``) and the firing with the encoder turning
(``driver_fire_checks``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Awaitable, Callable

from .. import wire as P
from .driver_fire_checks import JogDrive, c_fire_codec1, c_fire_codec2, c_stop_at_firing, c_underrun
from .driver_job_checks import (c_abort, c_bad_block_c1, c_bad_block_c2, c_bad_config, c_configure, c_credits,
                                c_lines_errors, c_stop_at, c_tile)
from .driver_link_checks import (c_bad_crc, c_bad_message, c_heartbeat, c_hello, c_host_lost, c_idle_status,
                                 c_oversize, c_sequence, c_status, c_version)
from .driver_session import (BPP, JOB_BASE, NOZZLES, SEQ_MOD, VECTORS, CheckFailed,  # noqa: F401 (public here)
                             CheckIncomplete, CheckSkipped, DriverSession, ensure)
from .verdict import counts, exit_code as verdict_exit_code

__all__ = ["CHECKS", "CHECK_NAMES", "CheckDef", "Result", "DriverSuite", "DriverSession", "table", "exit_code",
           "CheckFailed", "CheckSkipped", "CheckIncomplete", "ensure", "VECTORS", "SEQ_MOD", "NOZZLES", "BPP", "JOB_BASE"]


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
    fn: Callable[[DriverSession], Awaitable[str | None]]   # the check, a function of the session
    needs_drive: bool = False


CHECKS = [
    CheckDef("hello", "§4 HELLO_REPLY", "HELLO: nonce echo, version 1.x, limits, next_seq kept, TILE_STATUS", c_hello),
    CheckDef("version", "§9 Versions", "HELLO 1.0 gets no TILE_STATUS; HELLO 2.0 gets ERROR VERSION", c_version),
    CheckDef("status", "§3 Ack", "STATUS every 50 ms with ack = expected", c_status),
    CheckDef("idle_status", "§3 Idle STATUS period (1.2)", "HELLO 1.2: STATUS every 500 ms with no job, 50 ms with "
             "one; HELLO 1.1: 50 ms", c_idle_status),
    CheckDef("configure", "§5 CONFIGURE", "CONFIGURE sets job, lines, credits, state ACTIVE", c_configure),
    CheckDef("bad_config", "§5 CONFIGURE invalid", "invalid CONFIGUREs get ERROR BAD_CONFIG, the job stays",
             c_bad_config),
    CheckDef("bad_message", "§2 Receiver", "unknown type, short payload, reserved bits: ERROR BAD_MESSAGE, acked",
             c_bad_message),
    CheckDef("bad_crc", "§2 Frame crc", "a frame with a bad CRC is dropped, not acked, counted; the next is taken",
             c_bad_crc),
    CheckDef("oversize", "§2 Frame len", "a header announcing more than max_payload is rejected at once, counted",
             c_oversize),
    CheckDef("tile", "§4 TILE_BEGIN/DATA/END", "tile upload READY with its CRC; bad CRC / period 0 / id 0: BAD_TILE",
             c_tile),
    CheckDef("bad_block_c1", "§6 Codec 1", "every codec-1 block of bad_blocks.json: ERROR BAD_BLOCK, fault BAD_DATA",
             c_bad_block_c1),
    CheckDef("bad_block_c2", "§6b Codec 2", "every codec-2 block of bad_blocks.json: ERROR BAD_BLOCK", c_bad_block_c2),
    CheckDef("lines_errors", "§5 LINES", "LINES/STOP_AT without a job: NO_JOB; a gap or past last_line: OUT_OF_RANGE",
             c_lines_errors),
    CheckDef("credits", "§3 Credits", "free_lines/free_bytes per block (dropped leading lines), OVERRUN", c_credits),
    CheckDef("sequence", "§3 Sequenced", "a dropped frame: NAK, nothing taken after the gap; retransmit; duplicates",
             c_sequence),
    CheckDef("abort", "§4 ABORT", "ABORT flushes; through_seq discards frames sent before it; other job: NO_JOB",
             c_abort),
    CheckDef("stop_at", "§5 STOP_AT", "STOP_AT clamps to last_line; before next_line: STOPPED", c_stop_at),
    CheckDef("heartbeat", "§3 Heartbeats", "heartbeats alone keep an ACTIVE job from HOST_LOST", c_heartbeat),
    CheckDef("host_lost", "§3 Heartbeats (HOST_LOST)", "1 s of silence: HOST_LOST; a heartbeat does not leave it, "
             "CONFIGURE does", c_host_lost),
    CheckDef("fire_codec1", "§5 Firing / §6 Codec 1", "codec-1 blocks fire each line once as the encoder moves; "
             "credits return; DONE", c_fire_codec1, needs_drive=True),
    CheckDef("fire_codec2", "§5 Firing / §6b Codec 2", "codec-2 blocks on the tile fire each line once; DONE",
             c_fire_codec2, needs_drive=True),
    CheckDef("underrun", "§5 UNDERRUN", "a due line not buffered: UNDERRUN, fault, nothing fires after",
             c_underrun, needs_drive=True),
    CheckDef("stop_at_firing", "§5 STOP_AT (firing)", "firing stops at the STOP_AT line: STOPPED",
             c_stop_at_firing, needs_drive=True),
]
CHECK_NAMES = [c.name for c in CHECKS]


class DriverSuite:
    """The conformance suite: the checks of ``CHECKS`` in order on one :class:`DriverSession`, with the drive
    (``drive_url``) turning as their encoder for the checks that fire lines; ``await run()`` -> results."""

    def __init__(self, url: str, *, baudrate: int = 3_000_000, drive_url: str | None = None,
                 drive_map: str = "generic-cia402", lines_per_rev: int = 10_000, jog_rps: float = 0.05,
                 time_scale: float = 1.0, log=None):
        self.url = url
        self.session = DriverSession(url, baudrate, lines_per_rev, log)
        self.drive_url = drive_url
        self.jog = JogDrive(drive_url, drive_map, lines_per_rev, jog_rps, time_scale) if drive_url else None
        self.log = self.session.log

    async def run(self, only: list[str] | None = None, confirm=None) -> list[Result]:
        ds = self.session
        results = [Result(c.name, c.section, c.title) for c in CHECKS]
        await ds.open()
        try:
            rep, nonce, _ = await ds.hello()
            if rep is None:
                for r in results:
                    r.status, r.detail = "FAIL", f"no HELLO_REPLY from {self.url} within 3 s"
                return results
            ds.info = rep
            ds.seq = rep.next_seq
            ds.codec2 = rep.version_minor >= 1 and bool(rep.codec_mask & (1 << P.CODEC_TILE))
            await ds.abort_all()
            if self.jog is not None and any(c.needs_drive and (not only or c.name in only) for c in CHECKS):
                if confirm is not None and not confirm():
                    self.log("not confirmed: the checks that fire lines are skipped")
                else:
                    await self.jog.on()
                    ds.encoder = self.jog
            for c, r in zip(CHECKS, results):
                if only and c.name not in only:
                    r.status, r.detail = "N/A", "not selected (--only)"
                    continue
                if c.needs_drive and ds.encoder is None:
                    r.status, r.detail = "SKIP", "needs --drive URL (the encoder must move to fire lines)"
                    continue
                await self._one(c, r)
        finally:
            try:
                await ds.abort_all()
            except Exception:
                pass
            ds.encoder = None
            if self.jog is not None:
                await self.jog.off()
            await ds.close()
        return results

    async def _one(self, c: CheckDef, r: Result) -> None:
        """Run one check into its result; then bring the board back to a known state for the next."""
        ds = self.session
        t0 = time.monotonic()
        ds.keepalive = True
        try:
            detail = await c.fn(ds)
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
        ds.keepalive = True
        await ds.recover(flush=r.status == "FAIL")


def table(results: list[Result]) -> str:
    w1 = max(len(r.name) for r in results)
    w2 = max(len(r.section) for r in results)
    lines = [f"{'check':{w1}}  {'spec':{w2}}  result  detail", "-" * (w1 + w2 + 40)]
    for r in results:
        lines.append(f"{r.name:{w1}}  {r.section:{w2}}  {r.status:6}  {r.detail}")
    n = counts((r.status for r in results), ("PASS", "FAIL", "SKIP", "N/A"))
    lines.append(f"{n['PASS']} passed, {n['FAIL']} failed, {n['SKIP']} skipped (incomplete), {n['N/A']} not applicable")
    return "\n".join(lines)


def exit_code(results: list[Result]) -> int:
    """0 every check passed; 1 a check failed; 2 none failed but some were skipped (incomplete)."""
    return verdict_exit_code(r.status for r in results)
