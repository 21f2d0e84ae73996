"""The inkjet-driver link: pyserial transport + the reliability and flow control of PROTOCOL.md.

``InkjetLink(url, baudrate=3_000_000)`` where url is anything ``serial.serial_for_url`` opens:
``/dev/ttyUSB0``, a pty path, ``socket://127.0.0.1:PORT``, ``loop://``.

asyncio-friendly: the port is read by a reader thread and written by a writer thread; the protocol
(window, acks, retransmission, credits, heartbeats) runs on the event loop in short callbacks, so the
loop is never blocked by the port.

* Sequenced frames (CONFIGURE, LINES, STOP_AT) get 16-bit sequence numbers; at most ``window_frames``
  frames / ``window_bytes`` bytes are unacked. Every unacked frame is retransmitted on a NAK status (the
  driver's duplicate ack after a gap, or after a heartbeat whose header ack = our next seq shows it lost
  the last frame: tail-loss probe), when the driver reports a damaged frame, or when the retransmission
  timer expires (RFC 6298: restarted on every ack of new data, RTO from RTT samples without queueing and
  wire time, Karn's rule, exponential backoff, floor 250 ms; see PROTOCOL.md section 3).
* Credits: a LINES frame is sent only when ``status.free_lines`` / ``status.free_bytes`` minus the
  lines/bytes of every unacked LINES frame leaves room for it: the driver's buffer is never overrun.
* Protocol 1.1: ``upload_tile`` sends the machine's drop tile (chunked TILE_DATA over the same window,
  checked by CRC on the driver, skipped when the driver already reports that tile) and
  ``configure(..., codec=2, tile_id=...)`` starts a job whose LINES blocks carry only coverage runs
  (``protocol.encode_run_blocks``). Codec 1 stays the default and is byte-identical to protocol 1.0.
* Heartbeat every ``heartbeat_s``; no frame from the driver for ``driver_timeout_s`` -> event
  ``driver_lost`` (pending sends raise :class:`DriverLostError`); the port is reopened when it fails.
"""
from __future__ import annotations

import asyncio
import collections
import inspect
import logging
import os
import queue
import random
import select
import threading
import time

import serial
from serial.urlhandler.protocol_socket import Serial as _SocketSerial

from .. import wire as P
from .serialreopen import ReopenMixin

log = logging.getLogger("helixhost.link")
SEQ_MOD = 1 << 16


class LinkError(RuntimeError):
    """The inkjet link failed; the message says what happened and what to do."""


class LinkTimeout(LinkError):
    """No answer from the driver in time."""


class DriverLostError(LinkError):
    """The driver went quiet (no frame for driver_timeout_s) or the port failed."""


class DriverRefusedError(LinkError):
    """The driver answered a frame with an Error message."""


class LinkAbortedError(LinkError):
    """The operation was cancelled by abort()."""


class LinkClosedError(LinkError):
    """The link is closed (or was never opened)."""


class VersionError(LinkError):
    """The driver speaks another protocol major version."""


def _before(a: int, b: int) -> bool:
    """seq a comes before seq b (mod 2**16, within half the space)."""
    return 0 < (b - a) % SEQ_MOD < SEQ_MOD // 2


class _Tx:
    __slots__ = ("msg", "frame", "seq", "t_sent", "retx", "lines", "nbytes", "fut", "acked_fut")

    def __init__(self, msg, fut, acked_fut):
        self.msg, self.fut, self.acked_fut = msg, fut, acked_fut
        self.frame = b""
        self.seq = -1
        self.t_sent = 0.0
        self.retx = 0
        self.lines = msg.count if isinstance(msg, P.LineBlock) else 0
        self.nbytes = msg.nbytes if isinstance(msg, P.LineBlock) else 0


class InkjetLink(ReopenMixin):
    """Host side of the inkjet link (see module docstring). All coroutines run on one event loop."""

    TICK_LATE_S = 0.05      # the 10 ms ticker ran this much later than due: the host itself was starved
    TICK_S = 0.01           # ticker period while frames are in flight or a job runs (slower when idle)
    READ_TIMEOUT_S = 0.1    # the reader thread's port timeout (a read returns as soon as a byte arrives)
    STALE_ABORT_S = 10.0    # a desync this soon after an ABORT sends a fresh one (the old may poison the new boot)
    PROBE_S = 0.02          # heartbeat this soon after the last frame while frames are unacked (tail-loss probe)

    def __init__(self, url: str, baudrate: int = 3_000_000, *, open_timeout_s: float = 3.0,
                 heartbeat_s: float = 0.1, driver_timeout_s: float = 1.0, window_frames: int = 32,
                 window_bytes: int = 48 * 1024, rto_initial_s: float = 1.0, rto_min_s: float = 0.25,
                 rto_max_s: float = 2.0, reconnect: bool = True, max_payload: int = P.MAX_PAYLOAD):
        if not (1 <= window_frames <= SEQ_MOD // 4):
            raise ValueError(f"window_frames must be 1..{SEQ_MOD // 4}, got {window_frames}")
        self.url = str(url)
        self.baudrate = int(baudrate)
        self.open_timeout_s = float(open_timeout_s)
        self.heartbeat_s = float(heartbeat_s)
        self.driver_timeout_s = float(driver_timeout_s)
        self.window_frames = int(window_frames)
        self.window_bytes = int(window_bytes)
        self.rto_min_s, self.rto_max_s = float(rto_min_s), float(rto_max_s)
        self.rto = float(rto_initial_s)
        self.srtt = None
        self.rttvar = None
        self.reconnect = bool(reconnect)
        self.max_payload = int(max_payload)
        self.info: dict | None = None
        self._ser = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._dec = P.FrameDecoder()
        self._txq: queue.Queue = queue.Queue()
        self._threads: list[threading.Thread] = []
        self._closing = threading.Event()
        self._port_lock = threading.Lock()
        self._tick_task = None
        self._tick_waiter: asyncio.Future | None = None
        self._listeners: list = []
        self._status: P.Status | None = None
        self._tile: P.TileStatus | None = None
        self._tile_waiters: list = []
        self._seq = 0
        self._seq_reset = False          # a desync moved _seq to the driver's (it restarted): serialreopen
        self._abort_t = float("-inf")    # when we last sent an ABORT (a desync soon after re-sends it)
        self._unacked: collections.OrderedDict[int, _Tx] = collections.OrderedDict()
        self._pending: collections.deque[_Tx] = collections.deque()
        self._hello_waiter = None
        self._status_waiters: list = []
        self._last_rx = 0.0
        self._last_tx = 0.0
        self._last_retx = 0.0
        # retransmission timer (RFC 6298 5.1/5.3): started when a frame goes out into an empty window,
        # restarted on every ack of new data and on every retransmission; _tick_t: when the ticker last ran
        self._timer_t0 = 0.0
        self._last_status_t = 0.0
        self._tick_t = 0.0
        self._tick_skipped = False
        self._wire_s_per_byte = 10.0 / max(1, self.baudrate)       # 8N1
        self._peer_errors: int | None = None
        self._retx_log: collections.deque = collections.deque(maxlen=20)    # why the last retransmits happened
        self._connected = False
        self._opened = False
        self._port_ok = False
        self._stats = {"retransmits": 0, "retransmit_events": 0, "naks": 0, "frames_tx": 0, "frames_rx": 0,
                       "bytes_tx": 0, "bytes_rx": 0, "lines_tx": 0, "line_bytes_tx": 0, "driver_errors": 0,
                       "reconnects": 0, "port_errors": 0, "credit_waits": 0,
                       "error_retransmits": 0, "late_ticks": 0, "ticks": 0, "rx_reads": 0}

    # ------------------------------------------------------------------ public API
    async def open(self) -> dict:
        """Open the port and shake hands; returns the driver's info (HelloReply as a dict)."""
        if self._opened:
            return self.info
        self._loop = asyncio.get_running_loop()
        self._closing.clear()
        try:
            self._ser = await asyncio.to_thread(self._open_port)
        except Exception as e:
            raise LinkError(f"cannot open the inkjet driver port {self.url}: {e}; check the URL (a device path, "
                            f"a pty path or socket://127.0.0.1:PORT), that the device exists and that you may "
                            f"open it") from None
        self._port_ok = True
        self._opened = True
        for name, fn in (("inkjet-rx", self._reader), ("inkjet-tx", self._writer)):
            t = threading.Thread(target=fn, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        try:
            rep = await self._handshake(self.open_timeout_s)
        except BaseException:
            await self.close()
            raise
        self._tick_task = self._loop.create_task(self._ticker(), name="inkjet-link-tick")
        return self.info

    async def hello(self, timeout_s: float = 5.0) -> dict:
        """Shake hands again on the open link (after a driver reboot, PROTOCOL.md 3: its limits, next_seq and
        TILE_STATUS afresh); returns the driver's info. Nothing may be in flight (a desync cleared it)."""
        self._check_open()
        await self._handshake(timeout_s)
        return self.info

    async def configure(self, job_id: int, nozzles: int, bits_per_pixel: int, lines_per_rev: int,
                        start_line: int, end_line: int, codec: int = P.CODEC_DRLE, tile_id: int | None = None) -> None:
        """Configure a job (absolute lines start_line..end_line inclusive); flushes the driver's buffer.
        Returns when the driver has taken it (acked); raises DriverRefusedError if it refuses.

        codec 1 (default): LINES carry drop levels (``encode_line_blocks``), the 1.0 message.
        codec 2 (protocol 1.1): LINES carry coverage runs (``encode_run_blocks``); the driver must hold the
        tile ``tile_id`` (``await upload_tile(...)`` first)."""
        codec = int(codec)
        if codec not in (P.CODEC_DRLE, P.CODEC_TILE):
            raise LinkError(f"codec {codec} unknown: use 1 (drop levels) or 2 (coverage runs on the driver's tile)")
        if codec == P.CODEC_TILE:
            self._need_codec2("configure(codec=2)")
            if not tile_id:
                raise LinkError("configure(codec=2) needs the tile: await link.upload_tile(tile_id, planner.tile, "
                                "bpp) first and pass tile_id=")
        elif tile_id:
            raise LinkError("tile_id is only used with codec=2; pass codec=2 or leave tile_id out")
        msg = P.Configure(job_id=int(job_id) & 0xFFFFFFFF, first_line=int(start_line), last_line=int(end_line),
                          lines_per_rev=int(lines_per_rev), nozzles=int(nozzles),
                          bits_per_pixel=int(bits_per_pixel), codec=codec, tile_id=int(tile_id or 0))
        await self._reliable(msg, wait_ack=True)
        # the status that acked it reports the new job (buffer flushed, fresh credits)

    @property
    def tile(self) -> dict | None:
        """The tile the driver reports holding (TILE_STATUS as a dict), None before 1.1 or before a report."""
        return self._tile.as_dict() if self._tile is not None else None

    def _need_codec2(self, what: str) -> None:
        self._check_open()
        info = self.info or {}
        if (info.get("version_major"), info.get("version_minor", 0)) < (1, 1) or \
                P.CODEC_TILE not in P.codecs_of(info.get("codec_mask", 0)):
            raise LinkError(f"{what}: the inkjet driver at {self.url} speaks protocol "
                            f"{info.get('version_major')}.{info.get('version_minor')} without codec 2 (needs 1.1): "
                            f"update the driver firmware, or print with codec 1")

    async def upload_tile(self, tile_id: int, tile, bits_per_pixel: int, timeout_s: float | None = None) -> dict:
        """Make the driver hold drop tile ``tile`` (uint8 (P, N), e.g. ``FiringPlanner.tile``) as ``tile_id``.

        Skipped when the driver already reports that tile READY with the same shape. Otherwise TILE_BEGIN,
        TILE_DATA chunks (reliable, in the send window) and TILE_END, then waits for the driver's TILE_STATUS
        confirming it (size and CRC checked there). Returns {"uploaded", "bytes", "seconds", "tile"}.
        Raises LinkError (driver without codec 2, bad tile), DriverRefusedError (the driver's reason),
        LinkTimeout (no confirmation within timeout_s, default: twice the link time of the tile + 5 s).
        """
        self._need_codec2("upload_tile")
        try:
            t = P._check_tile(tile, bits_per_pixel)
        except P.ProtocolError as e:
            raise LinkError(f"upload_tile: {e}") from None
        tid = int(tile_id)
        if not 1 <= tid <= 0xFFFFFFFF:
            raise LinkError(f"upload_tile: tile_id must be 1..2**32-1 (0 means no tile), got {tile_id!r}; "
                            f"protocol.tile_id_of(tile, bpp) gives a content hash")
        Pn, N = t.shape
        cur = self._tile
        if cur is not None and cur.ready and cur.tile_id == tid and cur.period == Pn and cur.nozzles == N \
                and cur.bits_per_pixel == int(bits_per_pixel):
            return {"uploaded": False, "bytes": 0, "seconds": 0.0, "tile": cur.as_dict()}
        total = Pn * P.line_bytes(N, int(bits_per_pixel))
        cap = cur.capacity if cur is not None else 0
        if cap and total > cap:
            raise LinkError(f"tile of {total} bytes ({Pn} x {N} at {bits_per_pixel} bpp) does not fit the driver's "
                            f"{cap} bytes: use a shorter period_lines")
        msgs = P.tile_messages(tid, t, int(bits_per_pixel), self.max_payload)
        if timeout_s is None:
            timeout_s = 2.0 * total / (self.baudrate / 10) + 5.0
        t0 = time.monotonic()
        self._tile = None
        fut = self._loop.create_future()
        w = (tid, fut)
        self._tile_waiters.append(w)
        sent = 0
        try:
            await self._reliable(msgs[0], wait_ack=True)
            for m in msgs[1:-1]:
                await self._reliable(m, wait_ack=False)
                sent += P.frame_len(m)
            await self._reliable(msgs[-1], wait_ack=True)
            try:
                st = await asyncio.wait_for(fut, max(0.5, timeout_s - (time.monotonic() - t0)))
            except asyncio.TimeoutError:
                raise LinkTimeout(f"inkjet driver at {self.url} did not confirm tile {tid:#010x} within "
                                  f"{timeout_s:.0f} s") from None
        finally:
            self._tile_waiters.remove(w)
        if not (st.ready and st.tile_id == tid):
            raise DriverRefusedError(f"inkjet driver at {self.url} does not hold tile {tid:#010x} after the upload "
                                     f"(reports {st.as_dict()}): upload it again")
        return {"uploaded": True, "bytes": sum(P.frame_len(m) for m in msgs), "seconds": time.monotonic() - t0,
                "tile": st.as_dict()}

    async def send_block(self, block: P.LineBlock) -> None:
        """Queue a LineBlock; returns once it is on the wire (within window and credit)."""
        if not isinstance(block, P.LineBlock):
            raise TypeError(f"send_block takes a protocol.LineBlock, got {type(block).__name__}")
        if P.OVERHEAD + block.nbytes > self.max_payload + P.OVERHEAD:
            raise LinkError(f"line block at line {block.first_line} is {block.nbytes} bytes, more than the driver's "
                            f"frame limit {self.max_payload}; encode with max_payload <= {self.max_payload}")
        if self.info and (block.count > self.info["buffer_lines"] or block.nbytes > self.info["buffer_bytes"]):
            raise LinkError(f"line block at line {block.first_line} holds {block.count} lines / {block.nbytes} bytes, "
                            f"more than the driver's whole buffer ({self.info['buffer_lines']} lines / "
                            f"{self.info['buffer_bytes']} bytes): encode with max_lines <= "
                            f"{self.info['buffer_lines'] // 4}")
        await self._reliable(block, wait_ack=False)

    async def stop_at(self, abs_line: int) -> None:
        """Fire up to and including abs_line, then nothing (pause). Returns when acked."""
        await self._reliable(P.StopAt(line=int(abs_line)), wait_ack=True)

    async def abort(self, job_id: int = 0, timeout_s: float = 2.0) -> None:
        """Stop firing now and flush; frames not yet taken by the driver are discarded by it."""
        self._check_open()
        exc = LinkAbortedError("cancelled by abort()")
        while self._pending:
            tx = self._pending.popleft()
            for f in (tx.fut, tx.acked_fut):
                if f is not None and not f.done():
                    f.set_exception(exc)
                    f.exception()
        t_end = time.monotonic() + timeout_s
        while True:
            # through_seq afresh each time: a driver that rebooted meanwhile (a desync moved our seq to its
            # 0) would otherwise take the old boot's number and discard our next frames unrun (finding A)
            msg = P.Abort(job_id=int(job_id) & 0xFFFFFFFF, through_seq=self._seq)
            self._abort_t = time.monotonic()
            self._send_raw(P.encode(msg))
            try:
                st = await self._wait_status(lambda s: s.state in (P.State.ABORTED, P.State.IDLE), 0.2)
                if st is not None:
                    return
            except LinkTimeout:
                pass
            if time.monotonic() > t_end:
                raise LinkTimeout(f"inkjet driver at {self.url} did not confirm the abort within {timeout_s} s: "
                                  f"cut the head power / e-stop if the heads may still fire")

    @property
    def status(self) -> dict | None:
        """Latest driver report as a dict (state name, faults as names, last_fired, buffered, free...)."""
        s = self._status
        if s is None:
            return None
        d = s.as_dict()
        d["free"] = s.free_lines
        d["connected"] = self._connected
        return d

    @property
    def status_message(self) -> P.Status | None:
        return self._status

    @property
    def stats(self) -> dict:
        d = dict(self._stats)
        d.update(crc_errors=self._dec.errors, decoder=dict(self._dec.stats), rtt_s=self.srtt, rto_s=self.rto,
                 unacked=len(self._unacked), pending=len(self._pending), connected=self._connected,
                 driver_crc_errors=self._status.crc_errors if self._status else 0,
                 retransmit_log=list(self._retx_log))
        d.update(self.reopen_stats())
        return d

    @property
    def connected(self) -> bool:
        return self._connected

    def add_listener(self, callback) -> None:
        """callback(event: dict) on the event loop; event["type"] in: state, underrun, fault, host_lost,
        driver_lost, driver_back, driver_error, desync, port_error, reconnected."""
        self._listeners.append(callback)

    def remove_listener(self, callback) -> None:
        if callback in self._listeners:
            self._listeners.remove(callback)

    async def wait_status(self, predicate, timeout_s: float = 5.0) -> P.Status:
        """Wait for a driver status for which predicate(Status) is true."""
        st = await self._wait_status(predicate, timeout_s)
        return st

    async def drain(self, timeout_s: float = 10.0) -> None:
        """Wait until every queued frame is acked."""
        t_end = time.monotonic() + timeout_s
        while self._pending or self._unacked:
            if time.monotonic() > t_end:
                raise LinkTimeout(f"{len(self._pending) + len(self._unacked)} frames still not acked by the "
                                  f"inkjet driver at {self.url} after {timeout_s} s")
            await asyncio.sleep(0.005)

    async def close(self) -> None:
        self._closing.set()
        if self._rehello_task is not None:
            self._rehello_task.cancel()
        if self._tick_task is not None:
            self._tick_task.cancel()
            try:
                await self._tick_task
            except (asyncio.CancelledError, Exception):
                pass
            self._tick_task = None
        exc = LinkClosedError(f"inkjet link to {self.url} closed")
        for tx in list(self._pending) + list(self._unacked.values()):
            for f in (tx.fut, tx.acked_fut):
                if f is not None and not f.done():
                    f.set_exception(exc)
                    f.exception()
        self._pending.clear()
        self._unacked.clear()
        self._txq.put(None)
        with self._port_lock:
            ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception:
                pass
        for t in self._threads:
            await asyncio.to_thread(t.join, 2.0)
        self._threads.clear()
        self._opened = False
        self._connected = False

    # ------------------------------------------------------------------ port threads
    def _open_port(self):
        import serial
        ser = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=self.READ_TIMEOUT_S, write_timeout=None,
                                    do_not_open=True)
        ser.open()
        return ser

    def _reader(self):
        loop = self._loop
        while not self._closing.is_set():
            ser = self._ser
            if ser is None or not self._port_ok:
                if not self.reconnect:
                    time.sleep(0.05)
                    continue
                try:
                    new = self._open_port()
                except Exception as e:
                    self._reopen_failed(e)           # backoff (serialreopen), the reason kept for port_problem
                    continue
                with self._port_lock:
                    if self._closing.is_set():
                        new.close()
                        return
                    self._ser = new
                    self._port_ok = True
                    self._reopen_reset()
                loop.call_soon_threadsafe(self._on_reconnected)
                continue
            try:
                data = self._read_some(ser)
            except Exception as e:
                if self._closing.is_set():
                    return
                self._port_failed(ser, e)
                continue
            if data:
                loop.call_soon_threadsafe(self._on_bytes, data)

    def _read_some(self, ser) -> bytes:
        """What the port holds, waiting up to its timeout for a first byte. A ``socket://`` port's ``in_waiting``
        is only 0 or 1 (readable or not), so pyserial reads it byte by byte: every status frame cost ~50 loop
        wake-ups. Its socket is non-blocking: wait until it is readable, then take what has arrived at once."""
        if not isinstance(ser, _SocketSerial):
            n = ser.in_waiting
            return ser.read(n if n > 0 else 1)
        if not select.select([ser], [], [], self.READ_TIMEOUT_S)[0]:
            return b""
        try:
            data = os.read(ser.fileno(), 65536)
        except (BlockingIOError, InterruptedError):
            return b""
        if not data:
            raise serial.SerialException("socket disconnected")
        return data

    def _writer(self):
        while True:
            data = self._txq.get()
            if data is None or self._closing.is_set():
                return
            ser = self._ser
            if ser is None or not self._port_ok:
                continue                     # dropped: retransmission covers sequenced frames
            try:
                ser.write(data)
            except Exception as e:
                if self._closing.is_set():
                    return
                self._port_failed(ser, e)

    def _port_failed(self, ser, e):
        with self._port_lock:
            if self._ser is ser and self._port_ok:
                self._port_ok = False
                try:
                    ser.close()
                except Exception:
                    pass
                self._ser = None
                try:
                    self._loop.call_soon_threadsafe(self._emit, {"type": "port_error",
                                                                 "message": self._port_failed_text(e)})
                    self._loop.call_soon_threadsafe(self._stats.__setitem__, "port_errors",
                                                    self._stats["port_errors"] + 1)
                except RuntimeError:
                    pass

    # ------------------------------------------------------------------ loop side
    def _check_open(self):
        if not self._opened:
            raise LinkClosedError(f"inkjet link to {self.url} is not open: call await open() first")

    def _send_raw(self, frame: bytes):
        self._stats["frames_tx"] += 1
        self._stats["bytes_tx"] += len(frame)
        self._last_tx = time.monotonic()
        self._txq.put(frame)

    def _emit(self, ev: dict):
        for cb in list(self._listeners):
            try:
                r = cb(ev)
                if inspect.isawaitable(r):
                    asyncio.ensure_future(r)
            except Exception:
                log.exception("inkjet link listener failed on %s", ev.get("type"))

    async def _handshake(self, timeout_s: float) -> P.HelloReply:
        nonce = random.getrandbits(32)
        fut = self._loop.create_future()
        self._hello_waiter = (nonce, fut)
        t_end = time.monotonic() + timeout_s
        try:
            while True:
                self._send_raw(P.encode(P.Hello(max_payload=self.max_payload, nonce=nonce)))
                try:
                    rep = await asyncio.wait_for(asyncio.shield(fut), min(0.25, max(0.01, t_end - time.monotonic())))
                    break
                except asyncio.TimeoutError:
                    if time.monotonic() >= t_end:
                        raise LinkTimeout(f"no answer from inkjet driver at {self.url} after {timeout_s:g} s: is it "
                                          f"powered and is the URL right?") from None
        finally:
            self._hello_waiter = None
        if rep.version_major != P.VERSION[0]:
            raise VersionError(f"inkjet driver at {self.url} speaks protocol {rep.version_major}.{rep.version_minor}, "
                               f"this host speaks {P.VERSION[0]}.{P.VERSION[1]}: update the driver firmware or the host")
        self.max_payload = min(self.max_payload, rep.max_payload)
        self._seq = rep.next_seq
        self._seq_reset = False
        self.info = {f: getattr(rep, f) for f in rep.FIELDS if f != "reserved"}
        self.info["codecs"] = sorted(P.codecs_of(rep.codec_mask)) if rep.version_minor >= 1 else [P.CODEC_DRLE]
        self.info["firmware"] = rep.firmware
        self.info["url"] = self.url
        self._connected = True
        self._last_rx = time.monotonic()
        # wait for a first status so credits are known
        if self._status is None:
            try:
                await self._wait_status(lambda s: True, max(0.5, t_end - time.monotonic()))
            except LinkTimeout:
                raise LinkTimeout(f"inkjet driver at {self.url} answered the handshake but sends no status: "
                                  f"check its firmware") from None
        return rep

    async def _reliable(self, msg, wait_ack: bool):
        self._check_open()
        if not self._connected:
            raise DriverLostError(f"inkjet driver at {self.url} is not answering: check its power and cable, "
                                  f"then restart the print from the last fired line")
        fut = self._loop.create_future()
        acked = self._loop.create_future() if wait_ack else None
        tx = _Tx(msg, fut, acked)
        self._pending.append(tx)
        self._wake_ticker()            # back to the fast tick: the RTO, the tail-loss probe, credit
        self._pump()
        await fut
        if acked is not None:
            await acked

    def _credit(self) -> tuple[int, int]:
        s = self._status
        if s is None:
            return 0, 0
        lines = s.free_lines - sum(t.lines for t in self._unacked.values())
        nbytes = s.free_bytes - sum(t.nbytes for t in self._unacked.values())
        return lines, nbytes

    def _pump(self):
        """Send pending frames while the window and the credits allow."""
        if not self._connected or not self._port_ok or self._rehello_task is not None:
            return
        while self._pending:
            tx = self._pending[0]
            if len(self._unacked) >= self.window_frames:
                return
            inflight = sum(len(t.frame) for t in self._unacked.values())
            flen = P.frame_len(tx.msg)
            if self._unacked and inflight + flen > self.window_bytes:
                return
            if tx.lines:
                fl, fb = self._credit()
                if tx.lines > fl or tx.nbytes > fb:
                    self._stats["credit_waits"] += 1
                    return
            self._pending.popleft()
            tx.seq = self._seq
            self._seq = (self._seq + 1) % SEQ_MOD
            tx.frame = P.encode(tx.msg, seq=tx.seq)
            tx.t_sent = time.monotonic()
            if not self._unacked:
                self._timer_t0 = tx.t_sent
            self._unacked[tx.seq] = tx
            if tx.lines:
                self._stats["lines_tx"] += tx.lines
                self._stats["line_bytes_tx"] += tx.nbytes
            self._send_raw(tx.frame)
            if not tx.fut.done():
                tx.fut.set_result(None)

    def _retransmit(self, why: str):
        now = time.monotonic()
        self._retx_log.append({"why": why, "frames": len(self._unacked), "waited_s": round(now - self._timer_t0, 4),
                               "rto_s": round(self.rto, 4), "srtt_s": self.srtt and round(self.srtt, 4)})
        self._last_retx = now
        self._timer_t0 = now
        self._stats["retransmit_events"] += 1
        for tx in self._unacked.values():
            tx.retx += 1
            tx.t_sent = now
            self._stats["retransmits"] += 1
            self._send_raw(tx.frame)
        log.debug("retransmitted %d frames (%s), rto %.3f", len(self._unacked), why, self.rto)

    def _wire_s(self, tx: _Tx) -> float:
        """Nominal time the frame takes on the wire at the link's baud rate."""
        return len(tx.frame) * self._wire_s_per_byte

    def _rtt_sample(self, r: float):
        if self.srtt is None:
            self.srtt, self.rttvar = r, r / 2
        else:
            self.rttvar = 0.75 * self.rttvar + 0.25 * abs(self.srtt - r)
            self.srtt = 0.875 * self.srtt + 0.125 * r
        self.rto = min(self.rto_max_s, max(self.rto_min_s, self.srtt + max(0.001, 4 * self.rttvar)))

    def _on_bytes(self, data: bytes):
        self._stats["rx_reads"] += 1
        self._stats["bytes_rx"] += len(data)
        for m in self._dec.feed(data):
            self._on_message(m)

    def _on_reconnected(self):
        self._stats["reconnects"] += 1
        if self.info is not None:            # a device that came back: who is there now? (serialreopen)
            self._start_rehello()
            return
        self._emit({"type": "reconnected", "message": f"inkjet port {self.url} reopened"})
        if self._unacked:
            self._retransmit("port reopened")
        self._pump()

    def _on_message(self, m):
        self._stats["frames_rx"] += 1
        now = time.monotonic()
        self._last_rx = now
        if not self._connected and self._opened and self.info is not None:
            self._connected = True
            self._emit({"type": "driver_back", "message": f"inkjet driver at {self.url} answers again"})
        if isinstance(m, P.HelloReply):
            w = self._hello_waiter
            if w is not None and w[0] == m.nonce and not w[1].done():
                w[1].set_result(m)
            return
        if isinstance(m, P.Status):
            self._last_status_t = now
            self._on_status(m, now)
            return
        if isinstance(m, P.TileStatus):
            self._tile = m
            for tid, fut in list(self._tile_waiters):
                if not fut.done() and (m.tile_id == tid or m.tile_state == P.TileState.NONE):
                    fut.set_result(m)
            return
        if isinstance(m, P.Error):
            self._stats["driver_errors"] += 1
            text = f"inkjet driver refused {m.code_name}: {m.text}"
            tx = self._unacked.get(m.ref_seq)
            if tx is not None and type(tx.msg).TYPE == m.ref_type:
                for f in (tx.acked_fut,):
                    if f is not None and not f.done():
                        f.set_exception(DriverRefusedError(text))
            self._emit({"type": "driver_error", "code": m.code_name, "message": text})
            return
        # host-bound only; anything else (our own frames on loop://, BadMessage) is ignored

    def _on_status(self, s: P.Status, now: float):
        old = self._status
        ack = s.ack
        # the ack must be within [oldest unacked, next seq]
        lo = next(iter(self._unacked)) if self._unacked else self._seq
        if (ack - lo) % SEQ_MOD > (self._seq - lo) % SEQ_MOD:
            self._emit({"type": "desync", "message": f"inkjet driver at {self.url} acks seq {ack}, outside the "
                                                     f"window {lo}..{self._seq}: it restarted; the job must be "
                                                     f"configured again"})
            exc = DriverLostError(f"inkjet driver at {self.url} restarted (sequence reset)")
            for tx in self._unacked.values():
                if tx.acked_fut is not None and not tx.acked_fut.done():
                    tx.acked_fut.set_exception(exc)
            self._unacked.clear()
            self._seq = ack
            self._seq_reset = True           # a later re-HELLO must not call this driver "the same"
            if now - self._abort_t < self.STALE_ABORT_S:
                # an ABORT we sent lately may have reached the rebooted driver after its reset, carrying the
                # old boot's through_seq: it would ack and discard our next frames unrun (the recovery's
                # tile upload never confirmed, finding A). A fresh one, through our new seq, cancels that.
                self._send_raw(P.encode(P.Abort(job_id=0, through_seq=self._seq)))
            self._status = s
            self._pump()
            return
        acked_any = False
        newest = None
        while self._unacked:
            seq, tx = next(iter(self._unacked.items()))
            if not _before(seq, ack):
                break
            self._unacked.popitem(last=False)
            acked_any = True
            newest = tx
            if tx.acked_fut is not None and not tx.acked_fut.done():
                tx.acked_fut.set_result(None)
        if newest is not None:
            # one RTT sample per ack of new data (Karn: none when that frame was retransmitted), measured as the
            # timer measures it: from when the frame could first be answered (sent, or the previous ack if it
            # queued behind earlier frames) less its own wire time, which the timer adds back per frame
            if newest.retx == 0:
                self._rtt_sample(max(0.0, now - max(newest.t_sent, self._timer_t0) - self._wire_s(newest)))
            self._timer_t0 = now
        self._status = s
        errs, self._peer_errors = self._peer_errors, s.crc_errors
        if s.flags & P.Status.FLAG_NAK and self._unacked:
            self._stats["naks"] += 1
            if now - self._last_retx > (self.srtt or self.rto) * 0.5:
                self._retransmit("nak")
        elif errs is not None and s.crc_errors != errs and self._unacked:
            # the driver threw away a damaged frame since its last report: if it was the last one we sent,
            # no later frame reveals the gap (no NAK), so resend now instead of waiting for the RTO
            self._stats["error_retransmits"] += 1
            if now - self._last_retx > (self.srtt or self.rto) * 0.5:
                self._retransmit("driver frame error")
        if acked_any:
            self.rto = min(self.rto, self.rto_max_s)
        self._events(old, s)
        for w in list(self._status_waiters):
            pred, fut = w
            if not fut.done():
                try:
                    ok = pred(s)
                except Exception as e:
                    fut.set_exception(e)
                    continue
                if ok:
                    fut.set_result(s)
        self._pump()

    def _events(self, old: P.Status | None, s: P.Status):
        if old is None:
            return
        if s.underruns > old.underruns:
            self._emit({"type": "underrun", "message": f"inkjet driver underrun: line {s.buffered_end} was due and "
                                                       f"not buffered (last fired {s.last_fired})",
                        "last_fired": s.last_fired})
        if s.state != old.state:
            if s.state == P.State.HOST_LOST:
                self._emit({"type": "host_lost", "message": f"inkjet driver stopped firing: it heard nothing from "
                                                            f"the host (last fired {s.last_fired})",
                            "last_fired": s.last_fired})
            else:
                self._emit({"type": "state", "state": s.state_name, "message": f"inkjet driver {s.state_name}",
                            "last_fired": s.last_fired})
        new_faults = s.faults & ~old.faults & ~(P.Fault.UNDERRUN | P.Fault.HOST_LOST)
        if new_faults:
            self._emit({"type": "fault", "faults": P.Fault.names(new_faults),
                        "message": f"inkjet driver fault {', '.join(P.Fault.names(new_faults))}"})

    async def _wait_status(self, predicate, timeout_s: float):
        fut = self._loop.create_future()
        w = (predicate, fut)
        self._status_waiters.append(w)
        try:
            return await asyncio.wait_for(fut, timeout_s)
        except asyncio.TimeoutError:
            raise LinkTimeout(f"no matching status from inkjet driver at {self.url} within {timeout_s:g} s") from None
        finally:
            self._status_waiters.remove(w)

    def _idle_slow(self) -> bool:
        """Protocol 1.2 idle STATUS period (PROTOCOL.md 3): the driver said 1.2 (our HELLO asked for it), its last
        report holds no job that can fire or resume, and nothing of ours is unacked or waiting. Then it reports
        every ``IDLE_STATUS_S``, we heartbeat as often and call it lost after ``IDLE_LOST_S``."""
        st, info = self._status, self.info
        return (st is not None and info is not None and st.state in P.IDLE_STATUS_STATES
                and (info.get("version_major"), info.get("version_minor", 0)) >= (1, 2)
                and not self._unacked and not self._pending)

    def _periods(self) -> tuple[float, float]:
        """(heartbeat period, driver-lost timeout) now: the spec's 100 ms / 1 s, or the 1.2 idle ones."""
        if self._idle_slow():
            return max(self.heartbeat_s, P.IDLE_STATUS_S), max(self.driver_timeout_s, P.IDLE_LOST_S)
        return self.heartbeat_s, self.driver_timeout_s

    def _tick_delay(self, now: float) -> float:
        """How long the ticker may sleep: TICK_S while frames are unacked or waiting (RTO, tail-loss probe,
        credit) or the driver holds a running or stopped job; otherwise until the next heartbeat or the
        driver-lost check is due (idle: ~10 wake-ups a second instead of 100). A frame to send wakes it at once."""
        st = self._status
        if self._unacked or self._pending or (st is not None and st.state in (P.State.ACTIVE, P.State.STOPPED)):
            return self.TICK_S
        hb, lost = self._periods()
        due = self._last_tx + hb
        if self._connected:
            due = min(due, self._last_rx + lost)
        return min(hb, max(self.TICK_S, due - now + 0.001))

    async def _tick_sleep(self, delay: float) -> float:
        """Sleep ``delay`` s (cut short by :meth:`_wake_ticker`); returns when the tick was due."""
        t0 = time.monotonic()
        if delay <= self.TICK_S:
            await asyncio.sleep(delay)
            return t0 + delay
        fut = self._loop.create_future()
        h = self._loop.call_later(delay, lambda: fut.done() or fut.set_result(False))
        self._tick_waiter = fut
        try:
            early = await fut
        finally:
            h.cancel()
            self._tick_waiter = None
        return time.monotonic() if early else t0 + delay

    def _wake_ticker(self) -> None:
        w = self._tick_waiter
        if w is not None and not w.done():
            w.set_result(True)

    async def _ticker(self):
        while True:
            due = await self._tick_sleep(self._tick_delay(time.monotonic()))
            now = time.monotonic()
            # a tick that comes late means this process did not run (CPU busy): acks may be waiting unread in
            # the port, so the timer is judged on the next tick, after they were taken
            late = now - due > self.TICK_LATE_S - self.TICK_S and not self._tick_skipped
            self._tick_t, self._tick_skipped = now, late
            self._stats["ticks"] += 1
            if late:
                self._stats["late_ticks"] += 1
            hb, lost = self._periods()
            if now - self._last_tx >= (self.PROBE_S if self._unacked else hb):
                # header ack = our next sequence number: a driver that has not seen every frame before it
                # NAKs. With frames unacked it goes out PROBE_S after the last one (tail-loss probe: the last
                # frame of a burst lost is found in ~PROBE_S + RTT, not after an RTO)
                self._send_raw(P.encode(P.Heartbeat(host_ms=int(now * 1000) & 0xFFFFFFFF), ack=self._seq))
            if self._unacked and self._port_ok and not late:
                oldest = next(iter(self._unacked.values()))
                # and only once the driver has spoken since the frame could have reached it: a driver that
                # says nothing is busy or gone (driver_lost), and its next report acks what it has taken
                if now - self._timer_t0 > self.rto + self._wire_s(oldest) and \
                        self._last_status_t > self._timer_t0 + self._wire_s(oldest):
                    self.rto = min(self.rto_max_s, self.rto * 2)
                    self._retransmit("rto")
            if self._connected and now - self._last_rx > lost:
                self._connected = False
                msg = (f"inkjet driver at {self.url} lost: no frame for {now - self._last_rx:.1f} s: stop the "
                       f"machine; check its power and cable")
                exc = DriverLostError(msg)
                while self._pending:
                    tx = self._pending.popleft()
                    for f in (tx.fut, tx.acked_fut):
                        if f is not None and not f.done():
                            f.set_exception(exc)
                            f.exception()
                for tx in self._unacked.values():
                    if tx.acked_fut is not None and not tx.acked_fut.done():
                        tx.acked_fut.set_exception(exc)
                        tx.acked_fut.exception()
                self._emit({"type": "driver_lost", "message": msg})
            if self._pending:
                self._pump()
