"""The simulated inkjet driver board: the device side of ``firmware_protocol/PROTOCOL.md``, as firmware would do it.

``InkjetSim(clock, encoder, record_dir=None, buffer_lines=16384, buffer_bytes=8 MiB, baudrate=3_000_000)``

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
"""
from __future__ import annotations

import asyncio
import bisect
import logging
import math
import os
import random
import threading
import time
import zlib
from collections import deque
from pathlib import Path

import numpy as np

from helixhost import wire as P

log = logging.getLogger("helixsim.inkjet")

FAULTS = ("drop_link", "corrupt", "stall", "mute")
FIRMWARE = "helixsim-inkjet 1.2"
SEQ_MOD = 1 << 16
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


class _TcpConn(asyncio.Protocol):
    def __init__(self, sim):
        self.sim = sim
        self.transport = None
        self.paused = False

    def connection_made(self, transport):
        self.transport = transport
        self.sim._attach(self)

    def data_received(self, data):
        self.sim._rx_raw(self, data)

    def connection_lost(self, exc):
        self.sim._detach(self)

    def write(self, data: bytes):
        if self.transport is not None and not self.transport.is_closing():
            self.transport.write(data)

    def pause(self):
        if not self.paused and self.transport is not None:
            self.paused = True
            self.transport.pause_reading()

    def resume(self):
        if self.paused and self.transport is not None and not self.transport.is_closing():
            self.paused = False
            self.transport.resume_reading()

    def close(self):
        if self.transport is not None:
            self.transport.close()


class _PtyConn:
    def __init__(self, sim, master: int, loop):
        self.sim, self.fd, self.loop = sim, master, loop
        self.paused = True
        self._txq = bytearray()
        self.resume()

    def _readable(self):
        try:
            data = os.read(self.fd, 65536)
        except BlockingIOError:
            return
        except OSError:          # EIO: no process has the slave open right now
            return
        if data:
            self.sim._rx_raw(self, data)

    def write(self, data: bytes):
        self._txq += data
        self._flush()

    def _flush(self):
        while self._txq:
            try:
                n = os.write(self.fd, self._txq)
            except (BlockingIOError, OSError):
                return           # nobody reads the slave: drop nothing, retry on the next write
            del self._txq[:n]
        if len(self._txq) > 1 << 20:      # no reader for a long time: a UART would have lost these
            self._txq.clear()

    def pause(self):
        if not self.paused:
            self.paused = True
            self.loop.remove_reader(self.fd)

    def resume(self):
        if self.paused:
            self.paused = False
            self.loop.add_reader(self.fd, self._readable)

    def close(self):
        self._txq.clear()


class InkjetSim:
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
        self.buffer_lines, self.buffer_bytes = int(buffer_lines), int(buffer_bytes)
        self.baudrate = int(baudrate)
        self.max_nozzles = int(max_nozzles)
        self.host_timeout_s = float(host_timeout_s)
        self.status_interval_s = float(status_interval_s)
        self.poll_s = float(poll_s)
        self.max_payload = int(max_payload)
        self.version = (int(version[0]), int(version[1]))
        self.tile_capacity = int(tile_capacity)
        # drop tile (1.1): the one held (READY) and the one being uploaded
        self.tile: np.ndarray | None = None          # uint8 (P, N) levels, READY
        self.tile_info: P.TileBegin | None = None    # its TILE_BEGIN
        self._tile_load: dict | None = None          # {"begin": TileBegin, "buf": bytearray, "received": int}
        self.tiles_loaded = 0
        self.keep_levels = (self.record_dir is not None) if keep_levels is None else bool(keep_levels)
        self._t_boot = time.monotonic()
        self._dec = P.FrameDecoder(max_payload=self._dec_max)
        self._conn = None
        self._server = None
        self._task = None
        self._pty = None
        self._rx = bytearray()
        self._rx_allow = 0.0
        self._last_sim = None
        self._tx_pending_status = False
        self._last_status_wall = 0.0
        self._last_host_wall = None
        self._expected = 0                 # PROTOCOL.md 3: 0 at power-up, never reset
        self._idle_slow = False            # 1.2: the last HELLO asked for the idle STATUS period (not at power-up)
        self._host_max_payload = P.MAX_PAYLOAD   # the last HELLO's max_payload: no frame we send is longer
        self._discard_before = None
        self._nak = False
        # faults
        self._corrupt = {"rx": 0, "tx": 0}
        self._stall_until = 0.0
        self._mute_until = 0.0
        self._pty_drop_until = 0.0
        # job
        self.job = None                    # Configure message
        self.state = P.State.IDLE
        self.faults = 0
        self.next_line = P.NO_LINE
        self.buffered_end = P.NO_LINE
        self.stop_line = P.NO_LINE
        self.last_fired = P.NO_LINE
        self.enc_line = 0
        self._segs: deque = deque()        # [first_line, levels (count, N), nbytes]
        self._buf_lines = 0
        self._buf_bytes = 0
        self._rep_lines = self._rep_bytes = 0
        # counters
        self.underruns = 0
        self.lines_fired = 0
        self.bytes_rx = 0
        self.bytes_tx = 0
        self.frames_rx = 0
        self.errors_sent = []
        self.connections = 0
        # record
        self._fired = []                   # [first_line, last_line] ranges in firing order (merged)
        self._fired_levels = []            # (first_line, levels view) when keep_levels
        self._rev_parts: dict[int, list] = {}
        self._rec_key = None               # (job_id, nozzles, lines_per_rev, bpp) the record belongs to
        self._rec_ranges: list[list[int]] = []   # lines fired in this job: sorted, disjoint [first, last]
        self._revs_on_disk: set[int] = set()     # revolutions of this job with a PNG written (merge into it)
        self._rev_last_write: dict[int, tuple] = {}  # rev -> (threading.Event, [ok]) of its latest PNG write
        self.lines_fired_twice = 0         # lines fired again in the same job (a host fault; must stay 0)
        self._rec_firings = 0              # line firings in this job's record (repeats counted)
        self._rec_twice = 0                # of them, lines fired again in this job
        self.pngs_written = []
        self._png_tasks = set()
        # reboots (``reboot()``): a new boot id each power-up; the record says which boot fired what
        self.boot_id = random.getrandbits(32)
        self.reboots = 0
        self._boot_sections: list[dict] = []     # one per reboot: the boot that ended, what it fired of the job
        self._boot_firings0 = 0                  # _rec_firings when this boot began

    # ------------------------------------------------------------------ transports
    async def serve_tcp(self, host: str = "127.0.0.1", port: int = 0) -> int:
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(lambda: _TcpConn(self), host, port)
        self._start()
        return self._server.sockets[0].getsockname()[1]

    def open_pty(self) -> str:
        import termios
        import tty
        master, slave = os.openpty()
        tty.setraw(slave, termios.TCSANOW)
        os.set_blocking(master, False)
        self._pty = (master, slave)
        loop = asyncio.get_running_loop()
        self._conn = _PtyConn(self, master, loop)
        self._start()
        return os.ttyname(slave)

    def _start(self):
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._run(), name="inkjet-sim")

    def _attach(self, conn):
        old = self._conn
        self._conn = conn
        self.connections += 1
        self._rx.clear()
        self._dec = P.FrameDecoder(max_payload=self._dec_max)
        if old is not None and old is not conn:
            old.close()

    def _detach(self, conn):
        if self._conn is conn:
            self._conn = None

    def _rx_raw(self, conn, data: bytes):
        if conn is not self._conn:
            return
        if isinstance(conn, _PtyConn) and time.monotonic() < self._pty_drop_until:
            return
        self._rx += data
        if len(self._rx) > 256 * 1024:
            conn.pause()

    def _send(self, msg):
        if self._conn is None:
            return
        frame = bytearray(P.encode(msg, ack=self._expected))
        n = self._corrupt["tx"]
        if n:
            k = min(n, len(frame))
            for i in range(k):
                frame[i] ^= 1 << random.randrange(8)
            self._corrupt["tx"] = n - k
        self.bytes_tx += len(frame)
        self._conn.write(bytes(frame))

    async def close(self):
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):
                pass
            self._task = None
        self._finish_record()
        if self._png_tasks:
            await asyncio.gather(*self._png_tasks, return_exceptions=True)
        self._write_status_file()
        if self._conn is not None:
            self._conn.close()
            if isinstance(self._conn, _PtyConn):
                self._conn.pause()
            self._conn = None
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None
        if self._pty is not None:
            for fd in self._pty:
                try:
                    os.close(fd)
                except OSError:
                    pass
            self._pty = None

    # ------------------------------------------------------------------ faults
    def inject(self, fault: str, **kw) -> dict:
        now = time.monotonic()
        if fault == "drop_link":
            if isinstance(self._conn, _TcpConn):
                self._conn.close()
            elif isinstance(self._conn, _PtyConn):
                self._pty_drop_until = now + float(kw.get("duration_s", 0.5))
                self._rx.clear()
        elif fault == "corrupt":
            d = kw.get("direction", "rx")
            if d not in ("rx", "tx"):
                raise ValueError(f"corrupt: direction must be 'rx' or 'tx', got {d!r}")
            self._corrupt[d] += int(kw.get("bytes", 1))
        elif fault == "stall":
            self._stall_until = now + float(kw.get("duration_s", 0.5))
        elif fault == "mute":
            d = kw.get("duration_s")
            self._mute_until = math.inf if d is None else now + float(d)
        else:
            raise ValueError(f"unknown inkjet fault {fault!r}; known: {', '.join(FAULTS)}")
        return {"fault": fault, **kw}

    def clear(self) -> None:
        self._corrupt = {"rx": 0, "tx": 0}
        self._stall_until = self._mute_until = self._pty_drop_until = 0.0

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
        self._finish_record()
        old, fired = self.boot_id, self._rec_firings - self._boot_firings0
        self._boot_sections.append({"key": self._rec_key, "boot_id": old, "firings": int(fired),
                                    "last_fired": None if self.last_fired == P.NO_LINE else int(self.last_fired)})
        self._boot_firings0 = self._rec_firings
        self.boot_id = random.getrandbits(32)
        while self.boot_id == old:
            self.boot_id = random.getrandbits(32)
        self.reboots += 1
        self.job = None
        self.state = P.State.IDLE
        self.faults = 0
        self.next_line = self.buffered_end = self.stop_line = self.last_fired = P.NO_LINE
        self._segs.clear()
        self._buf_lines = self._buf_bytes = 0
        self.tile = self.tile_info = self._tile_load = None
        self._expected = 0
        self._idle_slow = False
        self._discard_before = None
        self._nak = False
        self._t_boot = time.monotonic()
        self.underruns = self.lines_fired = 0
        self._last_host_wall = None
        self._host_max_payload = P.MAX_PAYLOAD
        self._rx.clear()
        self._dec = P.FrameDecoder(max_payload=self._dec_max)
        if isinstance(self._conn, _TcpConn):
            conn, t = self._conn, self._conn.transport
            self._conn = None                    # the board is gone from this connection
            if notice and t is not None and not t.is_closing() and t.can_write_eof():
                # end it after the notice (FIN), close later: a close with the host's bytes still unread
                # would reset the connection and the host would lose the notice
                t.write_eof()
                asyncio.get_running_loop().call_later(0.2, conn.close)
            else:
                conn.close()
        log.warning("inkjet driver rebooted: boot id %#010x -> %#010x (buffer, tile and job lost)", old, self.boot_id)
        return {"rebooted": True, "boot_id": self.boot_id, "previous_boot_id": old, "reboots": self.reboots}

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

    def _pty_baud(self, now_w: float) -> int:
        """The baud rate the host set on the pty (termios, as a UART would be clocked), re-read every 50 ms;
        the configured ``baudrate`` when the speed is not a standard termios one (or nobody set it yet)."""
        if now_w < getattr(self, "_pty_baud_at", 0.0):
            return self._pty_baud_v
        from .ptybaud import termios_baud
        self._pty_baud_at = now_w + 0.05
        self._pty_baud_v = termios_baud(self._pty[1]) or self.baudrate
        return self._pty_baud_v

    def _step(self):
        now_w = time.monotonic()
        now_s = self.clock.now()
        rate = (self._pty_baud(now_w) if self._pty is not None else self.baudrate) / 10.0
        if self._last_sim is None:
            self._last_sim = now_s
        self._rx_allow = min(self._rx_allow + (now_s - self._last_sim) * rate,
                             rate * self.clock.time_scale * 0.01 + 4096)
        self._last_sim = now_s
        got_seq = False
        if now_w >= self._stall_until and self._rx and self._rx_allow >= 1:
            n = int(min(len(self._rx), self._rx_allow))
            chunk = bytearray(self._rx[:n])
            del self._rx[:n]
            self._rx_allow -= n
            c = self._corrupt["rx"]
            if c:
                k = min(c, n)
                for i in range(k):
                    chunk[i] ^= 1 << random.randrange(8)
                self._corrupt["rx"] = c - k
            self.bytes_rx += n
            for msg in self._dec.feed(bytes(chunk)):
                got_seq |= self._handle(msg, now_w)
            if self._conn is not None and self._conn.paused and len(self._rx) < 64 * 1024:
                self._conn.resume()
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
            self._nak = False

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
            d = (msg.seq - self._expected) % SEQ_MOD
            if d != 0:
                if d > SEQ_MOD // 2:
                    return True                     # duplicate of a frame already taken: ack again
                self._nak = "nak" not in self.breaks   # a gap: something was lost; NAK = this duplicate ack
                return True
            self._expected = (self._expected + 1) % SEQ_MOD
            if self._discard_before is not None:
                if 0 < (self._discard_before - msg.seq) % SEQ_MOD < SEQ_MOD // 2:
                    if self._expected == self._discard_before:
                        self._discard_before = None
                    return True                     # sent before an ABORT: acked, not executed
                self._discard_before = None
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
                                    nonce=msg.nonce ^ ("hello_nonce" in self.breaks), next_seq=self._expected,
                                    firmware=_cut_utf8(FIRMWARE if v11 else "helixsim-inkjet 1.0",
                                                       msg.max_payload - P.HelloReply.FMT.size)))
            if v11 and msg.version_minor >= 1 and msg.version_major == self.version[0]:
                self._send(self._tile_status())
            if msg.version_major != P.VERSION[0] and "version" not in self.breaks:
                self._error(P.ErrorCode.VERSION, msg, f"protocol {msg.version_major}.{msg.version_minor} not "
                                                      f"supported; this driver speaks {P.VERSION[0]}.x")
            self._tx_pending_status = True
            return False
        if isinstance(msg, P.Heartbeat):
            # 1.1: its header ack is the host's next sequence number; after expected = frames were lost
            # after the last one that arrived (nothing later revealed the gap): NAK now. 0 = no probe
            # (what hosts without it send; a host whose next seq is 0 loses just that one probe)
            d = (msg.ack - self._expected) % SEQ_MOD
            if self.version >= (1, 1) and msg.ack != 0 and 0 < d < SEQ_MOD // 2:
                self._nak = True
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
        self._finish_record()
        self._flush()
        if self.job is not None:
            self.state = P.State.ABORTED
        # frames sent before the abort and not yet taken (seq in [expected, through_seq)) are acked, not run
        pending = (msg.through_seq - self._expected) % SEQ_MOD
        self._discard_before = msg.through_seq if 0 < pending < SEQ_MOD // 2 else None
        if "abort_discard" in self.breaks:
            self._discard_before = None
        self._tx_pending_status = True

    def _flush(self):
        self._segs.clear()
        self._buf_lines = self._buf_bytes = 0
        if self.next_line != P.NO_LINE:
            self.buffered_end = self.next_line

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
            t = self.tile_info
            if self.tile is None or t is None:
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
        self._finish_record()
        key = (c.job_id, c.nozzles, c.lines_per_rev, c.bits_per_pixel)
        if key != self._rec_key:           # a new job: a fresh record (same job id = the same job, resumed)
            self._rec_key = key
            self._rec_ranges = []
            self._revs_on_disk = set()
            self._rec_firings = self._rec_twice = 0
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

    def _lines(self, b: P.LineBlock):
        job = self.job
        if job is None or self.state in (P.State.ABORTED, P.State.IDLE):
            self._error(P.ErrorCode.NO_JOB, b, f"LINES {b.first_line}..{b.last_line} with no job configured")
            return
        try:
            if b.codec == P.CODEC_TILE and job.codec != P.CODEC_TILE:
                raise P.ProtocolError(f"line block at line {b.first_line} is codec 2, the job was configured for "
                                      f"codec {job.codec} (CONFIGURE with codec 2 and the tile id)")
            if b.codec == P.CODEC_TILE and "codec2" in self.breaks:
                raise P.ProtocolError("codec 2 broken by --break codec2")
            lv = P.decode_block(b.payload, job.nozzles, job.bits_per_pixel,
                                self.tile if job.codec == P.CODEC_TILE else None)
        except P.ProtocolError as e:
            if "bad_block" in self.breaks:
                return
            self.faults |= P.Fault.BAD_DATA
            self._error(P.ErrorCode.BAD_BLOCK, b, str(e))
            return
        if b.first_line > self.buffered_end:
            self.faults |= P.Fault.BAD_DATA
            self._error(P.ErrorCode.OUT_OF_RANGE, b, f"block starts at line {b.first_line}, after a gap: "
                                                     f"lines from {self.buffered_end} are not buffered")
            return
        if b.last_line > job.last_line:
            self.faults |= P.Fault.BAD_DATA
            self._error(P.ErrorCode.OUT_OF_RANGE, b, f"block ends at line {b.last_line}, after the job's "
                                                     f"last line {job.last_line}")
            return
        skip = self.buffered_end - b.first_line
        if skip >= b.count:
            return                                  # all lines already buffered or fired: a duplicate
        lv = lv[skip:]
        if lv.shape[0] > self.buffer_lines - self._buf_lines or b.nbytes > self.buffer_bytes - self._buf_bytes:
            self.faults |= P.Fault.OVERRUN
            self._error(P.ErrorCode.OVERRUN, b, f"block of {lv.shape[0]} lines / {b.nbytes} bytes does not fit "
                                                f"the free {self.buffer_lines - self._buf_lines} lines / "
                                                f"{self.buffer_bytes - self._buf_bytes} bytes")
            return
        charge = b.nbytes
        if skip > 0 and "credits" in self.breaks:
            charge = b.nbytes * lv.shape[0] // b.count
        self._segs.append([self.buffered_end, lv, charge])
        self._buf_lines += lv.shape[0]
        self._buf_bytes += charge
        self.buffered_end += lv.shape[0]

    # ------------------------------------------------------------------ drop tile (1.1)
    def _tile_status(self) -> P.TileStatus:
        ld = self._tile_load
        if ld is not None:
            b = ld["begin"]
            return P.TileStatus(tile_id=b.tile_id, period=b.period, nozzles=b.nozzles,
                                bits_per_pixel=b.bits_per_pixel, tile_state=P.TileState.LOADING,
                                received=ld["received"], total_bytes=b.total_bytes, capacity=self.tile_capacity)
        t = self.tile_info
        if t is None or self.tile is None:
            return P.TileStatus(capacity=self.tile_capacity)
        return P.TileStatus(tile_id=t.tile_id, period=t.period, nozzles=t.nozzles, bits_per_pixel=t.bits_per_pixel,
                            tile_state=P.TileState.READY, received=t.total_bytes, total_bytes=t.total_bytes,
                            capacity=self.tile_capacity)

    def _tile_msg(self, m):
        if isinstance(m, P.TileBegin):
            job = self.job
            if job is not None and job.codec == P.CODEC_TILE and self.state in (P.State.ACTIVE, P.State.STOPPED):
                self._error(P.ErrorCode.BAD_TILE, m, f"tile {m.tile_id:#010x}: a codec-2 job is {P.State.NAMES[self.state]} "
                                                     f"on the current tile: abort or finish it first")
                return
            why = None
            W = P.line_bytes(m.nozzles, m.bits_per_pixel) if m.bits_per_pixel in (1, 2, 4) else 0
            if m.tile_id == 0:
                why = "tile_id 0 is reserved (no tile)"
            elif not W or not 1 <= m.nozzles <= self.max_nozzles:
                why = f"{m.nozzles} nozzles at {m.bits_per_pixel} bpp not supported"
            elif m.period < 1 or m.total_bytes != m.period * W:
                why = (f"total_bytes {m.total_bytes} is not period {m.period} x {W} bytes per line "
                       f"({m.nozzles} nozzles at {m.bits_per_pixel} bpp)")
            elif m.total_bytes > self.tile_capacity:
                why = (f"tile of {m.total_bytes} bytes does not fit this driver's {self.tile_capacity} bytes: use a "
                       f"shorter period_lines")
            if why:
                self._error(P.ErrorCode.BAD_TILE, m, f"tile {m.tile_id:#010x}: {why}")
                return
            self.tile = self.tile_info = None            # the old tile is gone once a new upload starts
            self._tile_load = {"begin": m, "buf": bytearray(m.total_bytes), "received": 0}
            return
        ld = self._tile_load
        if ld is None or ld["begin"].tile_id != m.tile_id:
            self._error(P.ErrorCode.BAD_TILE, m, f"{type(m).__name__} for tile {m.tile_id:#010x} without its "
                                                 f"TILE_BEGIN: start the upload again")
            return
        b = ld["begin"]
        if isinstance(m, P.TileData):
            n = len(m.data)
            if m.offset != ld["received"] or m.offset + n > b.total_bytes:
                self._error(P.ErrorCode.BAD_TILE, m, f"tile {m.tile_id:#010x}: data at {m.offset}..{m.offset + n - 1}, "
                                                     f"expected offset {ld['received']} of {b.total_bytes}")
                return
            ld["buf"][m.offset:m.offset + n] = m.data
            ld["received"] += n
            return
        # TileEnd
        self._tile_load = None
        why = None
        if ld["received"] != b.total_bytes:
            why = f"{ld['received']} of {b.total_bytes} bytes received"
        elif zlib.crc32(ld["buf"]) != b.crc and "tile_crc" not in self.breaks:
            why = f"CRC-32 {zlib.crc32(ld['buf']):#010x} does not match TILE_BEGIN's {b.crc:#010x}"
        else:
            try:
                tile = P.unpack_tile(ld["buf"], b.period, b.nozzles, b.bits_per_pixel)
            except P.ProtocolError as e:
                why = str(e)
        if why:
            self._error(P.ErrorCode.BAD_TILE, m, f"tile {m.tile_id:#010x} not taken: {why}; upload it again")
        else:
            tile.setflags(write=False)
            self.tile, self.tile_info = tile, b
            self.tiles_loaded += 1
        self._send(self._tile_status())

    # ------------------------------------------------------------------ firing
    def _fire(self, now_s: float):
        job = self.job
        if job is None:
            return
        A = math.floor(self.encoder.turns_at(now_s) * job.lines_per_rev)
        prev = self.enc_line
        self.enc_line = A
        if A <= prev or self.state != P.State.ACTIVE:
            return
        lo, hi = prev + 1, A
        nl = self.next_line
        if not (lo <= nl <= hi):
            return                                  # the head line was not crossed (behind us, or ahead)
        limit = min(hi, self.stop_line, job.last_line - ("firing" in self.breaks))
        upto = min(limit, self.buffered_end - 1)
        if upto >= nl:
            self._emit(nl, upto)
            # credits grew a lot since the last report: tell the host now (fewer credit stalls)
            if self._buf_lines <= self._rep_lines - self.buffer_lines // 8 or \
                    self._buf_bytes <= self._rep_bytes - self.buffer_bytes // 8:
                self._tx_pending_status = True
        if self.next_line > job.last_line:
            self.state = P.State.DONE
            self._finish_record()
        elif self.next_line > self.stop_line:
            self.state = P.State.STOPPED
        elif upto < limit:
            self.state = P.State.UNDERRUN
            self.faults |= P.Fault.UNDERRUN
            self.underruns += 1
            log.warning("underrun: line %d due, buffered up to %d", self.buffered_end, self.buffered_end - 1)
        self._tx_pending_status = self._tx_pending_status or self.state != P.State.ACTIVE

    def _emit(self, a: int, b: int):
        """Fire lines a..b (all buffered, a == next_line): pop them off the buffer, record them."""
        while a <= b:
            seg = self._segs[0]
            first, lv, nbytes = seg
            take = min(b, first + lv.shape[0] - 1) - a + 1
            part = lv[:take]
            self._record(a, part)
            if take == lv.shape[0]:
                self._segs.popleft()
                self._buf_bytes -= nbytes
            else:
                seg[0] = first + take
                seg[1] = lv[take:]
            self._buf_lines -= take
            self.lines_fired += take
            a += take
        self.last_fired = b
        self.next_line = b + 1

    def _mark_fired(self, a: int, b: int) -> int:
        """Add lines a..b to the job's fired ranges; returns how many of them had fired before in this job."""
        R = self._rec_ranges
        if not R or R[-1][1] < a - 1:
            R.append([a, b])                        # the usual case: firing moves forward
            return 0
        i = max(bisect.bisect_right(R, a, key=lambda r: r[0]) - 1, 0)
        j, lo, hi, again = i, a, b, 0
        while j < len(R) and R[j][0] <= b + 1:
            s, e = R[j]
            if e >= a - 1:
                again += max(0, min(e, b) - max(s, a) + 1)
                lo, hi = min(lo, s), max(hi, e)
                j += 1
            elif j == i:
                i = j = j + 1                       # R[i] ends before a: not touched
            else:
                break
        R[i:j] = [[lo, hi]]
        return again

    def _record(self, a: int, lv: np.ndarray):
        last = a + lv.shape[0] - 1
        again = self._mark_fired(a, last)
        self._rec_firings += lv.shape[0]
        if again:
            self.lines_fired_twice += again
            self._rec_twice += again
            log.error("job %s: %d of lines %d..%d had fired before in this job (fired twice; the host resumed "
                      "before last_fired + 1)", self.job.job_id if self.job else None, again, a, last)
        if self._fired and self._fired[-1][1] == a - 1:
            self._fired[-1][1] = last
        else:
            self._fired.append([a, last])
        if self.keep_levels:
            self._fired_levels.append((a, lv))
        if self.record_dir is not None:
            L = self.job.lines_per_rev
            a0 = a
            while a <= last:
                n = a // L
                e = min(last, (n + 1) * L - 1)
                self._rev_parts.setdefault(n, []).append((a - n * L, lv[a - a0:e - a0 + 1]))
                if e == (n + 1) * L - 1:
                    self._write_rev(n)
                a = e + 1

    def _finish_record(self):
        for n in sorted(self._rev_parts):
            self._write_rev(n)

    def _write_rev(self, n: int):
        parts = self._rev_parts.pop(n, None)
        if not parts or self.job is None:
            return
        job = self.job
        path = self.record_dir / "printed" / f"rev_{n:05d}.png"
        maxlev = (1 << job.bits_per_pixel) - 1
        merge = n in self._revs_on_disk             # written before in this job: merge into that file
        self._revs_on_disk.add(n)
        prev = self._rev_last_write.get(n)          # writes of one revolution run in order, each after the last
        done, ok = threading.Event(), [False]
        self._rev_last_write[n] = (done, ok)

        def work():
            from PIL import Image
            try:
                img = None
                if prev is not None:
                    prev[0].wait()                  # submitted earlier to the same FIFO pool: running or done
                if merge and (prev is None or prev[1][0]):
                    try:
                        old = np.asarray(Image.open(path))
                        if old.shape == (job.nozzles, job.lines_per_rev):
                            img = old.copy()
                        else:
                            log.error("%s is %s, not %s: the earlier part of this revolution is lost", path,
                                      old.shape, (job.nozzles, job.lines_per_rev))
                    except OSError as e:
                        log.error("cannot read %s to merge into it (%s): the earlier part of this revolution "
                                  "is lost", path, e)
                if img is None:
                    img = np.full((job.nozzles, job.lines_per_rev), 255, np.uint8)
                for k0, lv in parts:
                    grey = (255 - (lv.astype(np.uint16) * 255) // maxlev).astype(np.uint8)
                    img[:, k0:k0 + lv.shape[0]] = grey.T[::-1]
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(".tmp.png")
                Image.fromarray(img, mode="L").save(tmp)
                os.replace(tmp, path)
                ok[0] = True
                return str(path)
            finally:
                done.set()

        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            self.pngs_written.append(work())
            return
        fut = asyncio.ensure_future(loop.run_in_executor(None, work))
        self._png_tasks.add(fut)
        fut.add_done_callback(lambda f: (self._png_tasks.discard(f),
                                         self.pngs_written.append(f.result()) if not f.exception() else
                                         log.error("cannot write %s: %s", path, f.exception())))

    # ------------------------------------------------------------------ reports
    def _status_msg(self) -> P.Status:
        self._rep_lines, self._rep_bytes = self._buf_lines, self._buf_bytes
        return P.Status(state=self.state, flags=P.Status.FLAG_NAK if self._nak else 0, faults=self.faults,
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
        st.update(ack=self._expected, job=self.job.job_id if self.job else None, buffered=self._buf_lines,
                  bytes_rx=self.bytes_rx, bytes_tx=self.bytes_tx, frames_rx=self.frames_rx,
                  decoder=dict(self._dec.stats), connected=self._conn is not None,
                  connections=self.connections, errors=[list(e) for e in self.errors_sent[-10:]],
                  expected_seq=self._expected, pngs_written=len(self.pngs_written),
                  pngs_pending=len(self._png_tasks) + len(self._rev_parts),
                  lines_fired_twice=self.lines_fired_twice, record=self.record_summary(),
                  tile=self._tile_status().as_dict(), version=f"{self.version[0]}.{self.version[1]}",
                  boot_id=self.boot_id, reboots=self.reboots)
        st["tiles_loaded"] = self.tiles_loaded          # uploads this board took (TILE_END accepted)
        return st

    def record_summary(self, max_ranges: int = 64) -> dict:
        """The current job's record (see the module docstring): what this driver fired, each line once or not."""
        R = self._rec_ranges
        job = self.job if self.job is not None and self._rec_key and self.job.job_id == self._rec_key[0] else None
        return {"job_id": self._rec_key[0] if self._rec_key else None,
                "codec": int(job.codec) if job is not None else None,
                "lines": int(sum(b - a + 1 for a, b in R)), "firings": int(self._rec_firings),
                "fired_twice": int(self._rec_twice), "ranges": [[int(a), int(b)] for a, b in R[:max_ranges]],
                "ranges_count": len(R), "boot_id": self.boot_id,
                "boots": [{k: v for k, v in b.items() if k != "key"} for b in self._boot_sections
                          if b["key"] == self._rec_key and self._rec_key is not None]
                + [{"boot_id": self.boot_id, "firings": int(self._rec_firings - self._boot_firings0),
                    "last_fired": None if self.last_fired == P.NO_LINE else int(self.last_fired)}]}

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
        return [tuple(r) for r in self._fired]

    def fired_lines(self) -> np.ndarray:
        """Every fired absolute line, in firing order (int64)."""
        if not self._fired:
            return np.zeros(0, np.int64)
        return np.concatenate([np.arange(a, b + 1, dtype=np.int64) for a, b in self._fired])

    def fired_levels(self) -> tuple[np.ndarray, np.ndarray]:
        """(lines int64 (K,), levels uint8 (K, N)) of every fired line (needs keep_levels=True)."""
        if not self._fired_levels:
            return np.zeros(0, np.int64), np.zeros((0, self.job.nozzles if self.job else 0), np.uint8)
        lines = np.concatenate([np.arange(a, a + lv.shape[0]) for a, lv in self._fired_levels])
        return lines, np.concatenate([lv for _, lv in self._fired_levels])
