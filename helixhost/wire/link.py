"""The inkjet-driver link: the session of PROTOCOL.md over its reliability and its transport.

``InkjetLink(url, baudrate=3_000_000)`` where url is anything ``serial.serial_for_url`` opens:
``/dev/ttyUSB0``, a pty path, ``socket://127.0.0.1:PORT``, ``loop://``.

By concern, as Klipper keeps ``serialhdl`` (the port) apart from ``msgproto`` (the format):

* transport, :class:`helixhost.wire.transport.SerialTransport`: the port opened, read by a reader thread,
  written by a writer thread, reopened with backoff when it fails, so the event loop never blocks on it;
* reliability, :class:`helixhost.wire.reliable.SendWindow`: sequence numbers, the window of
  ``window_frames`` frames / ``window_bytes`` bytes unacked, credits (a LINES frame is sent only when
  ``status.free_lines`` / ``free_bytes`` minus what is unacked leaves room: the driver's buffer is never
  overrun), acks, retransmission on NAK, on a driver frame error and on the RFC 6298 timer (PROTOCOL.md 3);
  :mod:`helixhost.wire.keepalive`: the ticker (heartbeat every ``heartbeat_s``, the tail-loss probe, the
  timer's tick, the 1.2 idle periods); no frame from the driver for ``driver_timeout_s`` -> event
  ``driver_lost`` (pending sends raise :class:`DriverLostError`);
* session, here: HELLO (``open``, ``hello``; again after a reopen, :mod:`helixhost.wire.serialreopen`),
  ``configure``, ``upload_tile`` (:mod:`helixhost.wire.tileupload`), ``send_block``, ``stop_at``, ``abort``, the driver's reports and events.

Protocol 1.1: ``upload_tile`` sends the machine's drop tile (chunked TILE_DATA over the same window, checked
by CRC on the driver, skipped when the driver already reports that tile) and ``configure(..., codec=2,
tile_id=...)`` starts a job whose LINES blocks carry only coverage runs (``protocol.encode_run_blocks``).
Codec 1 stays the default and is byte-identical to protocol 1.0. All coroutines run on one event loop.
"""
from __future__ import annotations

import asyncio
import inspect
import logging
import random
import time

from .. import wire as P
from .errors import (DriverLostError, DriverRefusedError, LinkAbortedError, LinkClosedError, LinkError,  # noqa: F401
    LinkTimeout, VersionError)
from .keepalive import KeepaliveMixin
from .reliable import SEQ_MOD, SendWindow, Tx as _Tx, before as _before  # noqa: F401  (old names, kept)
from .serialreopen import ReopenMixin
from .tileupload import TileUploadMixin
from .transport import SerialTransport

log = logging.getLogger("helixhost.link")


class InkjetLink(ReopenMixin, KeepaliveMixin, TileUploadMixin):
    """Host side of the inkjet link (see the module docstring). All coroutines run on one event loop."""

    STALE_ABORT_S = 10.0    # a desync this soon after an ABORT sends a fresh one (the old may poison the new boot)

    def __init__(self, url: str, baudrate: int = 3_000_000, *, open_timeout_s: float = 3.0,
                 heartbeat_s: float = 0.1, driver_timeout_s: float = 1.0, window_frames: int = 32,
                 window_bytes: int = 48 * 1024, rto_initial_s: float = 1.0, rto_min_s: float = 0.25,
                 rto_max_s: float = 2.0, reconnect: bool = True, max_payload: int = P.MAX_PAYLOAD):
        self.url = str(url)
        self.baudrate = int(baudrate)
        self.open_timeout_s = float(open_timeout_s)
        self.heartbeat_s = float(heartbeat_s)
        self.driver_timeout_s = float(driver_timeout_s)
        self.reconnect = bool(reconnect)
        self.max_payload = int(max_payload)
        self._stats = {"retransmits": 0, "retransmit_events": 0, "naks": 0, "frames_tx": 0, "frames_rx": 0,
                       "bytes_tx": 0, "bytes_rx": 0, "lines_tx": 0, "line_bytes_tx": 0, "driver_errors": 0,
                       "reconnects": 0, "port_errors": 0, "credit_waits": 0,
                       "error_retransmits": 0, "late_ticks": 0, "ticks": 0, "rx_reads": 0,
                       "bad_messages": 0, "bad_messages_unlogged": 0}
        self._bad_logged_t = -1e9        # when a bad driver message was last logged (once per BAD_LOG_S)
        self.window = SendWindow(self._send_raw, window_frames=window_frames, window_bytes=window_bytes,
                                 rto_initial_s=rto_initial_s, rto_min_s=rto_min_s, rto_max_s=rto_max_s,
                                 baudrate=self.baudrate, stats=self._stats)
        self.port = SerialTransport(self.url, self.baudrate, reconnect=self.reconnect)
        self.info: dict | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._dec = P.FrameDecoder()
        self._listeners: list = []
        self._status: P.Status | None = None
        self._tile: P.TileStatus | None = None
        self._tile_waiters: list = []
        self._seq_reset = False          # a desync moved the seq to the driver's (it restarted): serialreopen
        self._abort_t = float("-inf")    # when we last sent an ABORT (a desync soon after re-sends it)
        self._hello_waiter = None
        self._status_waiters: list = []
        self._last_rx = 0.0
        self._last_tx = 0.0
        self._last_status_t = 0.0
        self._init_ticker()
        self._connected = False
        self._opened = False

    # the window's numbers where callers and tests have always read them
    _seq = property(lambda self: self.window.seq, lambda self, v: setattr(self.window, "seq", int(v)))
    _unacked = property(lambda self: self.window.unacked)
    _pending = property(lambda self: self.window.pending)
    _port_ok = property(lambda self: self.port.ok)
    rto = property(lambda self: self.window.rto)
    srtt = property(lambda self: self.window.srtt)
    window_frames = property(lambda self: self.window.window_frames)
    window_bytes = property(lambda self: self.window.window_bytes)

    # ------------------------------------------------------------------ public API
    async def open(self) -> dict:
        """Open the port and shake hands; returns the driver's info (HelloReply as a dict)."""
        if self._opened:
            return self.info
        self._loop = asyncio.get_running_loop()
        try:
            await self.port.open(self._on_bytes, self._on_port_failed, lambda: self._on_reconnected())
        except Exception as e:
            raise LinkError(f"cannot open the inkjet driver port {self.url}: {e}; check the URL (a device path, "
                            f"a pty path or socket://127.0.0.1:PORT), that the device exists and that you may "
                            f"open it") from None
        self._opened = True
        try:
            await self._handshake(self.open_timeout_s)
        except BaseException:
            await self.close()
            raise
        self._start_ticker()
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
        self.window.fail_pending(LinkAbortedError("cancelled by abort()"))
        t_end = time.monotonic() + timeout_s
        while True:
            # through_seq afresh each time: a driver that rebooted meanwhile (a desync moved our seq to its
            # 0) would otherwise take the old boot's number and discard our next frames unrun (finding A)
            msg = P.Abort(job_id=int(job_id) & 0xFFFFFFFF, through_seq=self.window.seq)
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
        d.update(crc_errors=self._dec.errors, decoder=dict(self._dec.stats), rtt_s=self.window.srtt,
                 rto_s=self.window.rto, unacked=len(self.window.unacked), pending=len(self.window.pending),
                 connected=self._connected,
                 driver_crc_errors=self._status.crc_errors if self._status else 0,
                 retransmit_log=list(self.window.retx_log))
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
        while self.window.busy:
            if time.monotonic() > t_end:
                raise LinkTimeout(f"{len(self.window.pending) + len(self.window.unacked)} frames still not acked by the "
                                  f"inkjet driver at {self.url} after {timeout_s} s")
            await asyncio.sleep(0.005)

    async def close(self) -> None:
        self.port._closing.set()          # first: the reader thread reopens nothing from here
        # closed for callers from here, before the awaits below (the port closes on a worker thread): a frame
        # queued meanwhile would never be sent nor failed (fail_* below already ran), its caller waiting for good
        self._opened = False
        if self._rehello_task is not None:
            self._rehello_task.cancel()
        await self._stop_ticker()
        exc = LinkClosedError(f"inkjet link to {self.url} closed")
        self.window.fail_pending(exc)
        self.window.fail_unacked(exc, keep=False)
        await self.port.close()
        self._connected = False

    # ------------------------------------------------------------------ loop side
    def _check_open(self):
        if not self._opened:
            raise LinkClosedError(f"inkjet link to {self.url} is not open: call await open() first")

    def _send_raw(self, frame: bytes):
        self._stats["frames_tx"] += 1
        self._stats["bytes_tx"] += len(frame)
        self._last_tx = time.monotonic()
        self.port.write(frame)

    def _on_port_failed(self, text: str) -> None:
        self._emit({"type": "port_error", "message": text})
        self._stats["port_errors"] += 1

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
        self.window.seq = rep.next_seq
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
        self.window.queue(tx)
        self._wake_ticker()            # back to the fast tick: the RTO, the tail-loss probe, credit
        self._pump()
        try:
            await fut
        except asyncio.CancelledError:
            # a caller that gave up before its frame went out takes it back: left queued, a line block waiting
            # for credit went out later, ahead of the next segment's CONFIGURE (chaos finding 7)
            self.window.withdraw(tx)
            raise
        if acked is not None:
            await acked

    def _credit(self) -> tuple[int, int]:
        return self.window.credit(self._status)

    def _pump(self):
        """Send pending frames while the window and the credits allow (and the driver and port are there)."""
        if not self._connected or not self.port.ok or self._rehello_task is not None:
            return
        self.window.pump(self._status)

    def _retransmit(self, why: str):
        self.window.retransmit(why)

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
        if self.window.unacked:
            self.window.retransmit("port reopened")
        self._pump()

    def _on_message(self, m):
        self._stats["frames_rx"] += 1
        now = time.monotonic()
        self._last_rx = now
        if not self._connected and self._opened and self.info is not None:
            self._connected = True
            self._emit({"type": "driver_back", "message": f"inkjet driver at {self.url} answers again"})
        if isinstance(m, P.BadMessage):
            self._on_bad_message(m, now)
            return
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
            self._on_tile_status(m)
            return
        if isinstance(m, P.Error):
            self._stats["driver_errors"] += 1
            text = f"inkjet driver refused {m.code_name}: {m.text}"
            tx = self.window.unacked.get(m.ref_seq)
            if tx is not None and type(tx.msg).TYPE == m.ref_type:
                for f in (tx.acked_fut,):
                    if f is not None and not f.done():
                        f.set_exception(DriverRefusedError(text))
            self._emit({"type": "driver_error", "code": m.code_name, "message": text})
            return

    BAD_LOG_S = 10.0         # a driver that keeps sending bad messages is logged at most this often

    def _on_bad_message(self, m, now: float) -> None:
        """An intact frame from the driver that is no valid message (unknown type, wrong length or flags): the
        host ignores it (PROTOCOL.md section 2) but says so, with what was wrong, once per BAD_LOG_S."""
        self._stats["bad_messages"] += 1
        quiet = self._stats["bad_messages_unlogged"]
        if now - self._bad_logged_t >= self.BAD_LOG_S:
            self._bad_logged_t = now
            self._stats["bad_messages_unlogged"] = 0
            log.warning("inkjet driver at %s sent a bad message (ignored): type 0x%02x seq %d flags 0x%02x: %s%s; "
                        "a driver of another protocol version, or a firmware bug: check its version (helixhost "
                        "check-driver)", self.url, m.type_id, m.seq, m.flags, m.reason,
                        f" ({quiet} more since the last report)" if quiet else "")
        else:
            self._stats["bad_messages_unlogged"] = quiet + 1

    def _on_status(self, s: P.Status, now: float):
        old = self._status
        w = self.window
        if s.flags & P.Status.FLAG_RESET:
            # the board's reset notice (PROTOCOL.md 3, Reboot): whoever answers the next HELLO is a new boot, even
            # when its next_seq 0 falls in our window (a second reboot before the new boot acked a frame of ours)
            self._seq_reset = True
        if not w.ack_in_window(s.ack):
            self._emit({"type": "desync", "message": f"inkjet driver at {self.url} acks seq {s.ack}, outside the "
                                                     f"window {w.window_text()}: it restarted; the job must be "
                                                     f"configured again"})
            w.restart_at(s.ack, DriverLostError(f"inkjet driver at {self.url} restarted (sequence reset)"))
            self._seq_reset = True           # a later re-HELLO must not call this driver "the same"
            if now - self._abort_t < self.STALE_ABORT_S:
                # an ABORT we sent lately may have reached the rebooted driver after its reset, carrying the
                # old boot's through_seq: it would ack and discard our next frames unrun (the recovery's
                # tile upload never confirmed, finding A). A fresh one, through our new seq, cancels that.
                self._send_raw(P.encode(P.Abort(job_id=0, through_seq=w.seq)))
            self._status = s
            self._pump()
            return
        w.take_status(s, now)
        self._status = s
        self._events(old, s)
        for waiter in list(self._status_waiters):
            pred, fut = waiter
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
