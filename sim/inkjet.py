"""The simulated inkjet driver board: the device side of ``firmware_protocol/PROTOCOL.md``, as firmware would do it.

``InkjetSim(clock, encoder, record_dir=None, buffer_lines=16384, buffer_bytes=8 MiB, baudrate=3_000_000)``

The board by concern: its transport (one host connection over TCP or a pty, the link's byte rate, link
faults) in :mod:`helixsim.inkjet_port`; the receiver half of the link's reliability (sequence numbers, NAK,
ABORT's discard) in :mod:`helixsim.inkjet_seq`; its session (HELLO, CONFIGURE, LINES, STOP_AT, ABORT,
STATUS) and firing here; the drop tile in :mod:`helixsim.inkjet_tile`; the witness of what it fired in
:mod:`helixsim.inkjet_record`.

* One host connection at a time, over TCP (``await serve_tcp(host, port) -> port``; a new connection
  replaces the old one, as a USB re-plug would) or a pseudo-terminal (``open_pty() -> slave path``).
* The link's byte rate is modelled in *simulated* seconds: received bytes are taken from the socket/pty
  at ``baudrate / 10`` bytes per simulated second (8N1) and no faster, so the host sees real back-pressure.
* Line buffer: ``buffer_lines`` lines and ``buffer_bytes`` bytes of compressed line data (the credits the
  status reports). Defaults: 16384 lines = 1.6 s at 10 kHz (the host may stall that long without an
  underrun) and 8 MiB = a typical SDRAM on a driver board; 8 MiB holds ~5,400 uncompressed helix-ref lines.
* Firing: every ``poll_s`` (1 ms wall) the encoder is read; ``A = floor(turns * L)``; every buffered line
  crossed since the last poll moving forward fires (in numpy batches), exactly once. Lines before the
  buffer head, or crossed moving backwards, fire nothing. A crossing of the next job line while it is not
  buffered is an UNDERRUN (fault latched; nothing fires until CONFIGURE).
* Host-quiet watchdog in *wall* seconds (``host_timeout_s``): state HOST_LOST, nothing fires, last_fired
  keeps being reported so a restarted host can resume at last_fired + 1.
* Record: every fired line (``fired_ranges()``, ``fired_levels()``) and, with ``record_dir``,
  ``printed/rev_NNNNN.png`` per completed revolution (or at job end/abort/re-configure for a partial one):
  x = line k, y = N-1-j (outermost nozzle on top), level 0 white .. max level black, mode "L".
  The record is kept per job id, as firmware logging would: a re-CONFIGURE of the same job id (resume after a
  pause, recovery after a host crash) continues the job's record, so a revolution written partially and fired
  on later is *merged* into its PNG (the columns fired since are written over the file on disk, the others are
  kept); a new job id (or the same id with another geometry) starts a fresh record. A line fired a second time
  in the same job is a fault the record makes visible: ``status()["lines_fired_twice"]`` counts such lines
  (the PNG holds the levels of the last firing); a correct host keeps it 0.
  ``status()["record"]`` is the current job's record, as a test judges a print by it: ``job_id``, ``codec``
  (of its CONFIGURE), ``lines`` (distinct lines fired), ``firings`` (line firings, a line fired twice counts
  twice), ``fired_twice`` (of this job), ``ranges`` (the fired lines as sorted, merged [first, last] ranges;
  the first 64) and ``ranges_count``. With ``record_dir``, ``close()`` writes ``status()`` to ``record_dir/driver.json``;
  ``status()["pngs_pending"]`` counts revolution PNGs not yet on disk (written in a thread; 0 = all there).
* Protocol 1.1 (``version=(1, 1)``, the default): holds one drop tile (TILE_BEGIN/DATA/END, checked by size and
  CRC-32, up to ``tile_capacity`` packed bytes), reports it in TILE_STATUS after HELLO_REPLY and TILE_END, and
  decodes codec-2 blocks into ``tile[A mod P]`` on the covered nozzles, exactly as ``FiringPlanner`` does.
  ``version=(1, 0)`` behaves as 1.0 firmware: tile messages and extended CONFIGUREs are BAD_MESSAGE.
* Faults: ``inject("drop_link")``, ``inject("corrupt", bytes=N, direction="rx"|"tx")``,
  ``inject("stall", duration_s=...)``, ``inject("mute", duration_s=...)``; ``clear()``.
* Reboot (``reboot()``, control ``{"op": "reboot"}``): a last STATUS, then the buffer, tile, job, sequence and
  uptime are lost and the board takes a new ``boot_id``; the record goes on, a section per boot (``record.boots``).
* Reset (``reset()``, control ``{"op": "reset"}``): the board as at power-on (a reboot without notice, the
  injected faults cleared) and a fresh record, for the next test on a shared rig; ``status()["since_start"]``
  (tile uploads, resets, connections since the simulator started) survives it.
"""
from __future__ import annotations

import asyncio
import logging
import math
import os
import random
import time
from collections import deque
from pathlib import Path

import numpy as np

from helixhost import wire as P

from .inkjet_fire import LineBufferMixin
from .inkjet_port import SimPortMixin, _PtyConn, _TcpConn  # noqa: F401  (cable.py and tests reach the conns here)
from .inkjet_record import FiringRecord
from .inkjet_seq import DISCARD, DUPLICATE, GAP, RxSeq
from .inkjet_tile import TileStore

log = logging.getLogger("helixsim.inkjet")

FAULTS = ("drop_link", "corrupt", "stall", "mute")
FIRMWARE = "helixsim-inkjet 1.2"
#: test switches (``--break NAME``): each breaks ONE behaviour of the spec, so that the conformance suite
#: (``helixhost check-driver``) can be shown to catch it and to name the right section
BREAKS = {
    "hello_nonce": "HELLO_REPLY echoes a wrong nonce (section 4)",
    "version": "no ERROR VERSION for another major version (section 9)",
    "status_period": "STATUS every 200 ms instead of 50 ms (section 3, Ack)",
    "idle_status": "ignores a 1.2 HELLO's ask for the idle STATUS period: 50 ms always (section 3, 1.2)",
    "bad_crc_count": "frames with a bad CRC are not counted in STATUS crc_errors (section 2)",
    "oversize": "a header with len > max_payload is not rejected: the receiver waits for the frame (section 2)",
    "bad_block": "undecodable LINES are dropped silently: no ERROR BAD_BLOCK, no fault (section 6)",
    "bad_config": "CONFIGURE with lines_per_rev 0 is taken (section 5)",
    "tile_crc": "TILE_END does not check the CRC-32 (section 4)",
    "credits": "a block with dropped leading lines is charged only its kept share of bytes (section 3, Credits)",
    "nak": "a frame after a gap gives no NAK flag (section 3)",
    "abort_discard": "ABORT ignores through_seq: frames sent before it are executed (section 4)",
    "stop_at": "STOP_AT is not clamped to last_line (section 5)",
    "heartbeat": "HEARTBEAT does not count as host activity (section 3)",
    "host_lost": "no host-quiet watchdog: never HOST_LOST (section 3)",
    "firing": "the last line of a job never fires, so the job never gets DONE (section 5)",
    "codec2": "every codec-2 block is refused with BAD_BLOCK (section 6b)",
}
MIN_HOST_PAYLOAD = 64              # PROTOCOL.md 4: a host must take at least a STATUS (52 bytes)


def _cut_utf8(text: str, nbytes: int) -> str:
    """``text`` cut to at most ``nbytes`` UTF-8 bytes at a character boundary."""
    b = text.encode("utf-8", "replace")
    if len(b) <= nbytes:
        return text
    return b[:max(0, nbytes)].decode("utf-8", "ignore")


class InkjetSim(SimPortMixin, LineBufferMixin):
    """The simulated driver board (see the module docstring)."""

    def __init__(self, clock, encoder, record_dir=None, buffer_lines: int = 16384,
                 buffer_bytes: int = 8 << 20, baudrate: int = 3_000_000, max_nozzles: int = 65535,
                 host_timeout_s: float = 1.0, status_interval_s: float = 0.05, poll_s: float = 0.001,
                 keep_levels: bool | None = None, max_payload: int = P.MAX_PAYLOAD,
                 version: tuple[int, int] = P.VERSION, tile_capacity: int = 32 << 20, breaks=()):
        if buffer_lines < 1 or buffer_bytes < P.MAX_PAYLOAD:
            raise ValueError(f"buffer_lines must be >= 1 and buffer_bytes >= {P.MAX_PAYLOAD} (one frame), "
                             f"got {buffer_lines}, {buffer_bytes}")
        if baudrate <= 0:
            raise ValueError(f"baudrate must be > 0, got {baudrate}")
        unknown = set(breaks) - set(BREAKS)
        if unknown:
            raise ValueError(f"unknown --break {', '.join(sorted(unknown))}; known: {', '.join(BREAKS)}")
        self.breaks = frozenset(breaks)
        if "status_period" in self.breaks:
            status_interval_s = 0.2
        self._dec_max = 0xFFFF if "oversize" in self.breaks else int(max_payload)   # broken: never too_long
        self.clock, self.encoder = clock, encoder
        self.record_dir = Path(record_dir) if record_dir else None
        self.keep_levels = keep_levels
        self.buffer_lines, self.buffer_bytes = int(buffer_lines), int(buffer_bytes)
        self.baudrate = int(baudrate)
        self.max_nozzles = int(max_nozzles)
        self.host_timeout_s = float(host_timeout_s)
        self.status_interval_s = float(status_interval_s)
        self.poll_s = float(poll_s)
        self.max_payload = int(max_payload)
        self.version = (int(version[0]), int(version[1]))
        self.tiles = TileStore(tile_capacity, self.max_nozzles, check_crc="tile_crc" not in self.breaks)
        self.seq = RxSeq(nak_on_gap="nak" not in self.breaks, honour_abort="abort_discard" not in self.breaks)
        self.rec = FiringRecord(record_dir, keep_levels)
        self._init_port()
        self._task = None
        self._mute_until = 0.0
        self.errors_sent = []
        self.frames_rx = 0
        self.resets = 0
        self.boot_id = random.getrandbits(32)     # a new boot id each power-up; the record says which boot fired what
        self.reboots = 0
        self._retired_pngs: set = set()           # PNG writes of records a reset retired, still in flight
        self._tx_pending_status = False
        self._last_status_wall = 0.0
        self.enc_line = 0
        self._rep_lines = self._rep_bytes = 0
        self._power_on()

    def _power_on(self) -> None:
        """What the board holds at power-up (and loses in a reboot): job, buffer, sequence, uptime."""
        self._t_boot = time.monotonic()
        self._dec = self._new_decoder()
        self._last_host_wall = None
        self._idle_slow = False            # 1.2: the last HELLO asked for the idle STATUS period (not at power-up)
        self._host_max_payload = P.MAX_PAYLOAD   # the last HELLO's max_payload: no frame we send is longer
        self.seq.power_on()                # PROTOCOL.md 3: expected 0 at power-up, never reset otherwise
        self.tiles.lose()
        self.job = None                    # Configure message
        self.state = P.State.IDLE
        self.faults = 0
        self.next_line = self.buffered_end = self.stop_line = self.last_fired = P.NO_LINE
        self._segs: deque = deque()        # [first_line, levels (count, N), nbytes]
        self._buf_lines = self._buf_bytes = 0
        self.underruns = self.lines_fired = 0

    def _new_decoder(self) -> P.FrameDecoder:
        return P.FrameDecoder(max_payload=self._dec_max)

    # the parts' state where tests and the pty cable have always found it
    _expected = property(lambda self: self.seq.expected, lambda self, v: setattr(self.seq, "expected", int(v)))
    tile = property(lambda self: self.tiles.tile)
    tile_info = property(lambda self: self.tiles.info)
    tile_capacity = property(lambda self: self.tiles.capacity)
    tiles_loaded = property(lambda self: self.tiles.loaded)
    lines_fired_twice = property(lambda self: self.rec.lines_fired_twice)
    pngs_written = property(lambda self: self.rec.pngs_written)

    def _start(self):
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._run(), name="inkjet-sim")

    async def close(self):
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):
                pass
            self._task = None
        self.rec.finish(self.job)
        await self.rec.settle()
        if self._retired_pngs:
            await asyncio.gather(*self._retired_pngs, return_exceptions=True)
        self._write_status_file()
        await self._close_port()

    # ------------------------------------------------------------------ faults, reboot, reset
    def inject(self, fault: str, **kw) -> dict:
        now = time.monotonic()
        if self._port_fault(fault, now, kw):
            pass
        elif fault == "mute":
            d = kw.get("duration_s")
            self._mute_until = math.inf if d is None else now + float(d)
        else:
            raise ValueError(f"unknown inkjet fault {fault!r}; known: {', '.join(FAULTS)}")
        return {"fault": fault, **kw}

    def clear(self) -> None:
        self._port_clear()
        self._mute_until = 0.0

    def reboot(self, notice: bool = True) -> dict:
        """The board resets (PROTOCOL.md 3, Reboot): with ``notice`` it first sends one STATUS (its last word
        on what it fired, as a watchdog or brown-out handler does), then loses its line buffer, its tile and
        its job, counts uptime and sequence numbers from 0 again and takes a new boot id; a TCP host
        connection is closed (a USB board re-enumerates). The record (the simulator's witness, not the
        board's memory) goes on, a section per boot: ``status()["record"]["boots"]``."""
        if notice:                               # the reset notice: flags bit1 RESET, its final last_fired
            import dataclasses
            st = self._status_msg()
            self._send(dataclasses.replace(st, flags=st.flags | P.Status.FLAG_RESET))
        self.rec.finish(self.job)
        old = self.boot_id
        self.rec.boot_ended(old, self.last_fired)
        self.boot_id = random.getrandbits(32)
        while self.boot_id == old:
            self.boot_id = random.getrandbits(32)
        self.reboots += 1
        self._power_on()
        self._hang_up(notice)
        log.warning("inkjet driver rebooted: boot id %#010x -> %#010x (buffer, tile and job lost)", old, self.boot_id)
        return {"rebooted": True, "boot_id": self.boot_id, "previous_boot_id": old, "reboots": self.reboots}

    def reset(self) -> dict:
        """Back to the power-on state between tests of a shared rig: injected faults cleared, a reboot without
        notice (job, buffer, tile and sequence lost, a new boot id, a TCP host connection closed) and a fresh
        record (fired lines, PNG bookkeeping, boot sections; ``reboots`` and ``tiles_loaded`` 0 again). Kept:
        ``status()["since_start"]`` (tile uploads, resets, connections since the simulator started)."""
        self.clear()
        self.reboot(notice=False)
        self._retired_pngs = {t for t in self._retired_pngs | self.rec.png_tasks if not t.done()}
        self.rec = FiringRecord(self.record_dir, self.keep_levels)
        self.reboots = 0
        self.tiles.loaded = 0
        self.errors_sent.clear()
        self.resets += 1
        log.warning("inkjet driver reset to its power-on state (reset %d since start)", self.resets)
        return {"reset": True, "boot_id": self.boot_id, "since_start": self.since_start()}

    def since_start(self) -> dict:
        """What a reset keeps: counts since the simulator started."""
        return {"tile_uploads": self.tiles.uploads, "tile_uploads_started": self.tiles.uploads_started,
                "resets": self.resets, "connections": self.connections}

    # ------------------------------------------------------------------ main loop
    async def _run(self):
        try:
            while True:
                self._step()
                await asyncio.sleep(self.poll_s)
        except asyncio.CancelledError:
            raise
        except Exception:                       # a sim bug must be visible, not a silent hang
            log.exception("inkjet sim loop crashed")
            raise

    def _step(self):
        now_w = time.monotonic()
        now_s = self.clock.now()
        got_seq = False
        chunk = self._rx_take(now_w, now_s)
        if chunk:
            for msg in self._dec.feed(chunk):
                got_seq |= self._handle(msg, now_w)
            self._rx_resume()
        self._fire(now_s)
        if ("host_lost" not in self.breaks and self._last_host_wall is not None
                and now_w - self._last_host_wall > self.host_timeout_s
                and self.state in (P.State.ACTIVE, P.State.STOPPED)):
            self.state = P.State.HOST_LOST
            self.faults |= P.Fault.HOST_LOST
            self._tx_pending_status = True
            log.warning("host quiet for %.2f s: stopped firing at line %s", now_w - self._last_host_wall,
                        self.last_fired)
        period = self.status_interval_s
        if self._idle_slow and self.state in P.IDLE_STATUS_STATES and "idle_status" not in self.breaks:
            period = max(period, P.IDLE_STATUS_S)     # 1.2: no job that can fire or resume: the idle period
        if now_w >= self._mute_until and (got_seq or self._tx_pending_status
                                          or now_w - self._last_status_wall >= period):
            self._send(self._status_msg())
            self._last_status_wall = now_w
            self._tx_pending_status = False
            self.seq.nak = False

    # ------------------------------------------------------------------ protocol
    def _error(self, code: int, msg, text: str):
        seq = getattr(msg, "seq", 0)
        typ = getattr(msg, "TYPE", getattr(msg, "type_id", 0))
        self.errors_sent.append((P.ErrorCode.NAMES.get(code, code), text))
        log.info("error %s: %s", P.ErrorCode.NAMES.get(code, code), text)
        room = max(0, min(200, self._host_max_payload - P.Error.FMT.size))
        self._send(P.Error(code=code, ref_seq=seq & 0xFFFF, ref_type=typ & 0xFF, text=_cut_utf8(text, room)))

    def _handle(self, msg, now_w: float) -> bool:
        """One decoded frame; returns True when it was sequenced (an ack is due now)."""
        if not (isinstance(msg, P.Heartbeat) and "heartbeat" in self.breaks):
            self._last_host_wall = now_w
        self.frames_rx += 1
        sequenced = (isinstance(msg, P.BadMessage) and msg.flags & P.FLAG_SEQUENCED) or \
                    (isinstance(msg, P.Message) and msg.SEQUENCED)
        if sequenced:
            took = self.seq.take(msg.seq)
            if took in (DUPLICATE, GAP, DISCARD):
                return True                         # ack again / NAK (a gap) / sent before an ABORT: not run
        if isinstance(msg, P.BadMessage):
            self._error(P.ErrorCode.BAD_MESSAGE, msg, msg.reason)
            return bool(sequenced)
        if isinstance(msg, P.Hello):
            if msg.max_payload < MIN_HOST_PAYLOAD:
                self._error(P.ErrorCode.BAD_MESSAGE, msg, f"Hello: max_payload {msg.max_payload} is less than "
                                                          f"{MIN_HOST_PAYLOAD} (a STATUS must fit)")
                return False
            self._host_max_payload = msg.max_payload
            self._idle_slow = (self.version >= (1, 2) and msg.version_major == self.version[0]
                               and msg.version_minor >= 2)          # 1.2: each HELLO asks anew (1.1: 50 ms)
            v11 = self.version >= (1, 1)
            self._send(P.HelloReply(version_major=self.version[0], version_minor=self.version[1],
                                    max_payload=self.max_payload, buffer_lines=self.buffer_lines,
                                    buffer_bytes=self.buffer_bytes, max_nozzles=self.max_nozzles,
                                    codec_mask=0b110 if v11 else 0,
                                    nonce=msg.nonce ^ ("hello_nonce" in self.breaks), next_seq=self.seq.expected,
                                    firmware=_cut_utf8(FIRMWARE if v11 else "helixsim-inkjet 1.0",
                                                       msg.max_payload - P.HelloReply.FMT.size)))
            if v11 and msg.version_minor >= 1 and msg.version_major == self.version[0]:
                self._send(self.tiles.status())
            if msg.version_major != P.VERSION[0] and "version" not in self.breaks:
                self._error(P.ErrorCode.VERSION, msg, f"protocol {msg.version_major}.{msg.version_minor} not "
                                                      f"supported; this driver speaks {P.VERSION[0]}.x")
            self._tx_pending_status = True
            return False
        if isinstance(msg, P.Heartbeat):
            # 1.1: its header ack is the host's next sequence number; after expected = frames were lost
            # after the last one that arrived (nothing later revealed the gap): NAK now. 0 = no probe
            # (what hosts without it send; a host whose next seq is 0 loses just that one probe)
            if self.version >= (1, 1) and self.seq.probe(msg.ack):
                self._tx_pending_status = True
            return False
        if isinstance(msg, P.Abort):
            self._abort(msg)
            return False
        if self.version < (1, 1) and (isinstance(msg, (P.TileBegin, P.TileData, P.TileEnd))
                                      or (isinstance(msg, P.Configure) and msg.extended)):
            why = (f"unknown message type 0x{msg.TYPE:02x}" if not isinstance(msg, P.Configure) else
                   f"Configure: payload is {len(msg._pack())} bytes, must be {P.Configure.FMT.size}")
            self._error(P.ErrorCode.BAD_MESSAGE, msg, why)       # what 1.0 firmware answers
            return bool(sequenced)
        if isinstance(msg, P.Configure):
            self._configure(msg)
        elif isinstance(msg, (P.TileBegin, P.TileData, P.TileEnd)):
            self._tile_msg(msg)
        elif isinstance(msg, P.LineBlock):
            self._lines(msg)
        elif isinstance(msg, P.StopAt):
            if self.job is None or self.state == P.State.ABORTED:
                self._error(P.ErrorCode.NO_JOB, msg, "STOP_AT with no job configured")
            else:
                self.stop_line = int(msg.line) if "stop_at" in self.breaks else min(int(msg.line), self.job.last_line)
                if self.next_line > self.stop_line and self.state == P.State.ACTIVE:
                    self.state = P.State.STOPPED
        elif isinstance(msg, P.Message):
            self._error(P.ErrorCode.BAD_MESSAGE, msg, f"{type(msg).__name__} is not a host-to-driver message")
        return bool(sequenced)

    def _abort(self, msg):
        if msg.job_id and (self.job is None or msg.job_id != self.job.job_id):
            # PROTOCOL.md 4: an ABORT naming another job (a late copy) changes nothing
            self._error(P.ErrorCode.NO_JOB, msg, f"ABORT of job {msg.job_id}, but the configured job is "
                                                 f"{self.job.job_id if self.job else 'none'}: nothing aborted")
            return
        self.rec.finish(self.job)
        self._flush()
        if self.job is not None:
            self.state = P.State.ABORTED
        self.seq.abort(msg.through_seq)     # frames sent before it and not yet taken: acked, not run
        self._tx_pending_status = True

    def _configure(self, c: P.Configure):
        why = None
        if not (1 <= c.nozzles <= self.max_nozzles):
            why = f"nozzles {c.nozzles} out of range 1..{self.max_nozzles}"
        elif c.bits_per_pixel not in (1, 2, 4):
            why = f"bits_per_pixel {c.bits_per_pixel} not 1, 2 or 4"
        elif c.lines_per_rev < 1 and "bad_config" not in self.breaks:
            why = "lines_per_rev must be >= 1"
        elif c.last_line < c.first_line:
            why = f"last_line {c.last_line} < first_line {c.first_line}"
        elif P.line_bytes(c.nozzles, c.bits_per_pixel) + 64 > self.max_payload:
            why = f"a line of {c.nozzles} nozzles at {c.bits_per_pixel} bpp does not fit one frame"
        elif c.codec not in (P.CODEC_DRLE, P.CODEC_TILE):
            why = f"codec {c.codec} not supported (this driver decodes codecs 1 and 2)"
        elif c.codec == P.CODEC_TILE:
            t = self.tiles.info
            if self.tiles.tile is None or t is None:
                why = (f"codec 2 needs a drop tile and this driver holds none: upload tile {c.tile_id:#010x} "
                       f"(TILE_BEGIN/DATA/END) before CONFIGURE")
            elif t.tile_id != c.tile_id:
                why = (f"codec 2 with tile {c.tile_id:#010x}, but this driver holds tile {t.tile_id:#010x}: "
                       f"upload the machine's tile first")
            elif t.nozzles != c.nozzles or t.bits_per_pixel != c.bits_per_pixel:
                why = (f"tile {t.tile_id:#010x} is {t.nozzles} nozzles at {t.bits_per_pixel} bpp, the job "
                       f"{c.nozzles} at {c.bits_per_pixel}: upload the tile of this machine profile")
        if why:
            self._error(P.ErrorCode.BAD_CONFIG, c, why)
            return
        self.rec.finish(self.job)
        # a new job: a fresh record (same job id and geometry = the same job, resumed)
        self.rec.start_job((c.job_id, c.nozzles, c.lines_per_rev, c.bits_per_pixel))
        self.job = c
        self._segs.clear()
        self._buf_lines = self._buf_bytes = 0
        self.next_line = self.buffered_end = c.first_line
        self.stop_line = c.last_line
        self.last_fired = c.first_line - 1
        self.faults = 0
        self.state = P.State.ACTIVE
        self.enc_line = math.floor(self.encoder.turns_at(self.clock.now()) * c.lines_per_rev)
        self._tx_pending_status = True

    # ------------------------------------------------------------------ drop tile (1.1)
    def _tile_msg(self, m):
        job = self.job
        busy = (P.State.NAMES[self.state] if job is not None and job.codec == P.CODEC_TILE
                and self.state in (P.State.ACTIVE, P.State.STOPPED) and isinstance(m, P.TileBegin) else None)
        why, report = self.tiles.take(m, busy)
        if why:
            self._error(P.ErrorCode.BAD_TILE, m, why)
        if report:
            self._send(self.tiles.status())

    def _tile_status(self) -> P.TileStatus:
        return self.tiles.status()

    # ------------------------------------------------------------------ reports
    def _status_msg(self) -> P.Status:
        self._rep_lines, self._rep_bytes = self._buf_lines, self._buf_bytes
        return P.Status(state=self.state, flags=P.Status.FLAG_NAK if self.seq.nak else 0, faults=self.faults,
                        job_id=self.job.job_id if self.job else 0, last_fired=self.last_fired,
                        next_line=self.next_line, buffered_end=self.buffered_end, stop_line=self.stop_line,
                        encoder_line=max(min(self.enc_line, 2 ** 31 - 1), -2 ** 31),
                        free_lines=self.buffer_lines - self._buf_lines,
                        free_bytes=self.buffer_bytes - self._buf_bytes, underruns=self.underruns & 0xFFFFFFFF,
                        lines_fired=self.lines_fired & 0xFFFFFFFF, crc_errors=self._crc_errors() & 0xFFFFFFFF,
                        uptime_ms=int((time.monotonic() - self._t_boot) * 1000) & 0xFFFFFFFF)

    def _crc_errors(self) -> int:
        if "bad_crc_count" in self.breaks:
            return self._dec.stats["header_errors"] + self._dec.stats["too_long"]
        return self._dec.errors

    def status(self) -> dict:
        """JSON-able snapshot of the board."""
        st = self._status_msg().as_dict()
        st.update(ack=self.seq.expected, job=self.job.job_id if self.job else None, buffered=self._buf_lines,
                  bytes_rx=self.bytes_rx, bytes_tx=self.bytes_tx, frames_rx=self.frames_rx,
                  decoder=dict(self._dec.stats), connected=self._conn is not None,
                  connections=self.connections, errors=[list(e) for e in self.errors_sent[-10:]],
                  expected_seq=self.seq.expected, pngs_written=len(self.pngs_written),
                  pngs_pending=self.rec.pngs_pending,
                  lines_fired_twice=self.rec.lines_fired_twice, record=self.record_summary(),
                  tile=self.tiles.status().as_dict(), version=f"{self.version[0]}.{self.version[1]}",
                  boot_id=self.boot_id, reboots=self.reboots)
        st["tiles_loaded"] = self.tiles.loaded          # uploads this board took since power-on (TILE_END accepted)
        st["since_start"] = self.since_start()          # ... and what a reset keeps (tile uploads, resets)
        return st

    def record_summary(self, max_ranges: int = 64) -> dict:
        """The current job's record (see the module docstring): what this driver fired, each line once or not."""
        return self.rec.summary(self.job, self.boot_id, self.last_fired, max_ranges)

    def _write_status_file(self) -> None:
        if self.record_dir is None:
            return
        import json
        path = self.record_dir / "driver.json"
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(self.status(), indent=1, default=str))
            os.replace(tmp, path)
        except OSError as e:
            log.error("cannot write %s: %s", path, e)

    def fired_ranges(self) -> list[tuple[int, int]]:
        """Fired absolute lines as merged [first, last] ranges, in firing order."""
        return self.rec.fired_ranges()

    def fired_lines(self) -> np.ndarray:
        """Every fired absolute line, in firing order (int64)."""
        return self.rec.fired_lines()

    def fired_levels(self) -> tuple[np.ndarray, np.ndarray]:
        """(lines int64 (K,), levels uint8 (K, N)) of every fired line (needs keep_levels=True)."""
        return self.rec.fired_levels(self.job.nozzles if self.job else 0)
