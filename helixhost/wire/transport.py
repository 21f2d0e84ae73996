"""The inkjet link's transport: one pyserial URL opened, read, written and reopened, apart from what the
bytes mean (:mod:`helixhost.wire.frames`) and from the stream's reliability (:mod:`helixhost.wire.reliable`).

``SerialTransport(url, baudrate)`` opens anything ``serial.serial_for_url`` opens (``/dev/ttyUSB0``, a pty
path, ``socket://127.0.0.1:PORT``, ``loop://``), as Klipper's ``serialhdl`` keeps its port apart from
``msgproto``. A reader thread waits on the port and hands each read to the event loop (``on_bytes(data)``);
a writer thread writes what :meth:`write` queues, so the loop never blocks on the port. When a read or
write fails (a USB cable pulled, a pty master closed, a socket reset) the port is closed, the loop hears
``on_failed(text)`` (which device, how, what to do), and with ``reconnect`` the reader reopens the URL with a
bounded exponential backoff (``REOPEN_FIRST_S`` doubling to ``REOPEN_MAX_S``) and says ``on_reopened()``;
meanwhile :meth:`problem` says which device failed, how, the last reopen error and when the next attempt is.
Frames written while the port is down are dropped (retransmission covers the sequenced ones).
"""
from __future__ import annotations

import asyncio
import os
import queue
import select
import threading
import time

import serial
from serial.urlhandler.protocol_socket import Serial as _SocketSerial


class SerialTransport:
    """One port, its two threads and its reopen (see the module docstring)."""

    READ_TIMEOUT_S = 0.1    # the reader thread's port timeout (a read returns as soon as a byte arrives)
    REOPEN_FIRST_S = 0.1
    REOPEN_MAX_S = 2.0

    def __init__(self, url: str, baudrate: int = 3_000_000, *, reconnect: bool = True):
        self.url = str(url)
        self.baudrate = int(baudrate)
        self.reconnect = bool(reconnect)
        self.ok = False                   # the port is open and working
        self._ser = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._on_bytes = self._on_failed = self._on_reopened = None
        self._txq: queue.Queue = queue.Queue()
        self._threads: list[threading.Thread] = []
        self._closing = threading.Event()
        self._lock = threading.Lock()
        self.reopen_attempts = 0
        self._reopen_delay = None
        self.port_why: str | None = None
        self.reopen_error: str | None = None
        self.next_reopen_t: float | None = None
        self.down_since: float | None = None

    # ------------------------------------------------------------------ the loop's side
    async def open(self, on_bytes, on_failed, on_reopened) -> None:
        """Open the port (in a thread) and start reading; the callbacks run on the running loop. Raises what
        pyserial raises when the port cannot be opened."""
        self._loop = asyncio.get_running_loop()
        self._on_bytes, self._on_failed, self._on_reopened = on_bytes, on_failed, on_reopened
        self._closing.clear()
        self._ser = await asyncio.to_thread(self._open_port)
        self.ok = True
        for name, fn in (("inkjet-rx", self._reader), ("inkjet-tx", self._writer)):
            t = threading.Thread(target=fn, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def write(self, data: bytes) -> None:
        """Queue bytes for the writer thread (never blocks)."""
        self._txq.put(data)

    @property
    def closing(self) -> bool:
        return self._closing.is_set()

    async def close(self) -> None:
        """Stop both threads and close the port; once it returns nothing more is written. The port is closed and
        the threads joined on a worker thread: pyserial's ``socket://`` close sleeps 0.3 s, a real tty's close
        may wait for its output to drain, and a reader thread closing a failed port holds ``_lock`` meanwhile."""
        self._closing.set()               # the writer writes nothing from here on
        self._txq.put(None)
        await asyncio.to_thread(self._shut)
        self.ok = False

    def _shut(self) -> None:
        with self._lock:
            ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception:
                pass
        for t in self._threads:
            t.join(2.0)
        self._threads.clear()

    def device_name(self) -> str:
        """The configured URL, with the device it resolves to when that differs (a symlink)."""
        url = self.url
        if "://" in url:
            return url
        try:
            real = os.path.realpath(url)
        except OSError:
            return url
        return url if real == url else f"{url} (-> {real})"

    def problem(self) -> str | None:
        """While the port is down: which device failed, how, and what to do (None while it works)."""
        if self.ok:
            return None
        since = self.down_since
        out = [f"inkjet serial device {self.device_name()} failed"
               + (f" {time.monotonic() - since:.1f} s ago" if since is not None else "")
               + (f" ({self.port_why})" if self.port_why else "")]
        if self.reopen_error:
            out.append(f"reopening it fails: {self.reopen_error} (attempt {self.reopen_attempts})")
        if self.next_reopen_t is not None:
            out.append(f"next attempt in {max(0.0, self.next_reopen_t - time.monotonic()):.1f} s")
        out.append(f"reconnect the driver board's cable (and check its power); the host reopens {self.url} by "
                   f"itself, then resume the job")
        return "; ".join(out)

    # ------------------------------------------------------------------ the threads
    def _open_port(self):
        ser = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=self.READ_TIMEOUT_S,
                                    write_timeout=None, do_not_open=True)
        ser.open()
        return ser

    def _reader(self):
        loop = self._loop
        while not self._closing.is_set():
            ser = self._ser
            if ser is None or not self.ok:
                if not self.reconnect:
                    time.sleep(0.05)
                    continue
                try:
                    new = self._open_port()
                except Exception as e:
                    self._reopen_failed(e)           # backoff, the reason kept for problem()
                    continue
                with self._lock:
                    if self._closing.is_set():
                        new.close()
                        return
                    self._ser = new
                    self.ok = True
                    self._reopen_delay = self.next_reopen_t = self.down_since = None
                loop.call_soon_threadsafe(self._on_reopened)
                continue
            try:
                data = self._read_some(ser)
            except Exception as e:
                if self._closing.is_set():
                    return
                self._failed(ser, e)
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
            if ser is None or not self.ok:
                continue                     # dropped: retransmission covers sequenced frames
            try:
                ser.write(data)
            except Exception as e:
                if self._closing.is_set():
                    return
                self._failed(ser, e)

    def _failed(self, ser, e):
        with self._lock:
            if self._ser is ser and self.ok:
                self.ok = False
                try:
                    ser.close()
                except Exception:
                    pass
                self._ser = None
                try:
                    self._loop.call_soon_threadsafe(self._on_failed, self._failed_text(e))
                except RuntimeError:
                    pass

    def _failed_text(self, e) -> str:
        why = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        self.port_why = why
        self.down_since = time.monotonic()
        self.reopen_error = None
        return (f"inkjet serial device {self.device_name()} failed ({why}): the device vanished or errors "
                f"(cable, USB, the driver board's power?); reconnect it: the host reopens {self.url} by itself "
                f"(every {self.REOPEN_MAX_S:g} s at most) and shakes hands again")

    def _reopen_failed(self, e) -> None:
        """One failed reopen (reader thread): remember why, wait the next backoff step (or until closed)."""
        d = self.REOPEN_FIRST_S if self._reopen_delay is None else min(self.REOPEN_MAX_S, self._reopen_delay * 2)
        self._reopen_delay = d
        self.reopen_attempts += 1
        self.reopen_error = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        self.next_reopen_t = time.monotonic() + d
        self._closing.wait(d)
