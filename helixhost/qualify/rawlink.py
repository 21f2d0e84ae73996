"""A raw, deliberately unreliable client of the inkjet driver link for conformance checks.

Unlike :class:`helixhost.link.InkjetLink` it does no retransmission, windowing or credit accounting: the
conformance suite numbers sequenced frames itself, drops, corrupts and repeats frames on purpose, and reads
every frame the driver sends (with its arrival time) so that it judges the driver by what is on the wire.

The port is opened with pyserial's ``serial_for_url`` (``socket://host:port``, ``/dev/ttyACM0``, a pty path,
``rfc2217://`` ...); a thread reads it and hands bytes to the event loop.
"""
from __future__ import annotations

import asyncio
import threading
import time

from .. import wire as P


class RawLinkError(RuntimeError):
    pass


class RawDriverLink:
    def __init__(self, url: str, baudrate: int = 3_000_000):
        self.url = str(url)
        self.baudrate = int(baudrate)
        self.inbox: list[tuple[float, object]] = []     # (monotonic arrival, message) in arrival order
        self.bytes_rx = 0
        self.bytes_tx = 0
        self._dec = P.FrameDecoder()
        self._ser = None
        self._thread = None
        self._closing = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._new = None

    async def open(self) -> None:
        import serial
        self._loop = asyncio.get_running_loop()
        self._new = asyncio.Event()
        try:
            self._ser = await asyncio.to_thread(serial.serial_for_url, self.url, baudrate=self.baudrate,
                                                timeout=0.02, write_timeout=5)
        except (serial.SerialException, OSError, ValueError) as e:
            raise RawLinkError(f"cannot open the inkjet driver port {self.url}: {e}; give socket://HOST:PORT or a "
                               f"serial device path (/dev/ttyACM0, /dev/pts/N) that exists and that you may open")
        self._thread = threading.Thread(target=self._reader, name="check-driver-rx", daemon=True)
        self._thread.start()

    def _reader(self) -> None:
        ser = self._ser
        while not self._closing.is_set():
            try:
                data = ser.read(max(1, min(65536, getattr(ser, "in_waiting", 0) or 1)))
            except Exception:           # port gone: the checks see silence and say so
                if self._closing.is_set():
                    return
                time.sleep(0.05)
                continue
            if data:
                try:
                    self._loop.call_soon_threadsafe(self._on_bytes, bytes(data), time.monotonic())
                except RuntimeError:    # loop closed
                    return

    def _on_bytes(self, data: bytes, t: float) -> None:
        self.bytes_rx += len(data)
        for m in self._dec.feed(data):
            self.inbox.append((t, m))
        self._new.set()

    @property
    def decoder_stats(self) -> dict:
        return dict(self._dec.stats)

    def send_raw(self, data: bytes) -> None:
        if self._ser is None:
            raise RawLinkError("the port is not open")
        self._ser.write(bytes(data))
        self.bytes_tx += len(data)

    def send(self, msg: P.Message, seq: int | None = None) -> bytes:
        frame = P.encode(msg, seq=(seq & 0xFFFF) if seq is not None else None, ack=0)
        self.send_raw(frame)
        return frame

    def mark(self) -> int:
        return len(self.inbox)

    def since(self, mark: int, kind=None) -> list:
        out = [m for _, m in self.inbox[mark:]]
        return [m for m in out if kind is None or isinstance(m, kind)]

    async def wait(self, pred, timeout: float, since: int = 0):
        """The first message from index ``since`` on with ``pred(m)`` true, or None after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        i = since
        while True:
            while i < len(self.inbox):
                m = self.inbox[i][1]
                i += 1
                if pred(m):
                    return m
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._new.clear()
            try:
                await asyncio.wait_for(self._new.wait(), left)
            except asyncio.TimeoutError:
                pass

    async def close(self) -> None:
        self._closing.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 1.0)
        if self._ser is not None:
            try:
                self._ser.close()
            except Exception:
                pass
            self._ser = None
