"""A simulated RS-485 line for Modbus RTU between two pseudo-terminals.

A pty pair has no baud rate and no line: bytes written to one end appear at the other at memory speed.
:class:`RtuPtyLine` opens two pty pairs and relays between their master ends, as the wire between the
host's USB-RS485 adapter and the drive would:

* the *drive* end (``drive_path``) is opened by the simulated drive's pymodbus ``ModbusSerialServer``,
  the *host* end (``host_path``) by the host (``rtu:///dev/pts/M?baudrate=115200``) or ``mbpoll -m rtu``;
* half duplex, one bus: a frame occupies the line for ``len * char_s`` wall seconds
  (``char_s = (1 start + data bits + parity + stop bits) / baudrate``), frames are delivered whole when
  their last character has arrived, and consecutive frames are at least 3.5 character times apart (the
  Modbus over serial line spec, 2.5.1.1: t3.5 silence between frames; with baud > 19200 the spec fixes
  t3.5 at 1.750 ms, which is what ``t35_s`` uses);
* every frame is timed (``frames``, ``min_gap_chars``: the smallest silence seen between two frames, in
  character times, for tests of the inter-frame timing).

Line faults (``inject``), each for the next ``count`` frames:

* ``crc_error``: the drive's reply arrives with its last CRC byte inverted (a noise hit);
* ``silent``: the request never reaches the drive (a silent slave: no reply at all);
* ``gap``: the reply stops after its first half for ``gap_s`` wall seconds, then the rest follows
  (a timing gap inside a frame; spec t1.5 is violated);
* ``late_reply``: the drive's reply comes ``delay_s`` wall seconds late (after the host's response timeout),
  whole, and the line carries it before anything sent to the drive since: RTU has no transaction id, so a
  host that sent a new request meanwhile gets this stale reply as the answer to it unless it waited for
  the line to go quiet and flushed its input after the timeout.

The line's timing is wall time (as a real bus's is), not the simulator's time scale.
"""
from __future__ import annotations

import asyncio
import logging
import os
import time

log = logging.getLogger("helixsim.rtu")

FAULTS = ("crc_error", "silent", "gap", "late_reply")


def char_time_s(baudrate: int, bytesize: int = 8, parity: str = "N", stopbits: int = 1) -> float:
    """Seconds one character occupies the line: start bit, data bits, parity bit (if any), stop bits."""
    return (1 + bytesize + (0 if parity.upper() == "N" else 1) + stopbits) / float(baudrate)


def t35_s(baudrate: int, bytesize: int = 8, parity: str = "N", stopbits: int = 1) -> float:
    """The inter-frame silence t3.5 (Modbus serial line spec 2.5.1.1): 3.5 characters, 1.750 ms above 19200 baud."""
    if baudrate > 19200:
        return 0.00175
    return 3.5 * char_time_s(baudrate, bytesize, parity, stopbits)


class RtuPtyLine:
    """Two pty pairs and a paced relay between them (see the module docstring)."""

    def __init__(self, baudrate: int = 115200, bytesize: int = 8, parity: str = "N", stopbits: int = 1):
        if not 300 <= int(baudrate) <= 4_000_000:
            raise ValueError(f"RTU baud rate must be 300..4000000, got {baudrate}")
        self.baudrate = int(baudrate)
        self.char_s = char_time_s(self.baudrate, bytesize, parity, stopbits)
        self.t35_s = t35_s(self.baudrate, bytesize, parity, stopbits)
        self.drive_path: str | None = None
        self.host_path: str | None = None
        self._fds: list[int] = []
        self._q: asyncio.Queue | None = None
        self._task: asyncio.Task | None = None
        self._free_at = 0.0                  # wall time the line is silent again
        self.frames = {"to_drive": 0, "to_host": 0}
        self.bytes = {"to_drive": 0, "to_host": 0}
        self.min_gap_chars: float | None = None
        self.pending = {f: 0 for f in FAULTS}
        self.injected = {f: 0 for f in FAULTS}
        self.gap_s = 0.0
        self.late_s = 0.0

    # -- open / close -------------------------------------------------------------------------
    def open(self) -> tuple[str, str]:
        """Open both pty pairs and start relaying; returns (drive_path, host_path)."""
        import termios
        import tty
        loop = asyncio.get_running_loop()
        self._q = asyncio.Queue()
        paths = []
        masters = []
        for _ in range(2):
            m, s = os.openpty()
            tty.setraw(s, termios.TCSANOW)
            os.set_blocking(m, False)
            self._fds += [m, s]        # the slave stays open here too: the master never sees EIO
            masters.append(m)
            paths.append(os.ttyname(s))
        self._drive_m, self._host_m = masters
        self.drive_path, self.host_path = paths
        loop.add_reader(self._host_m, self._readable, self._host_m, "to_drive")
        loop.add_reader(self._drive_m, self._readable, self._drive_m, "to_host")
        self._task = loop.create_task(self._pace(), name="rtu-line")
        return self.drive_path, self.host_path

    async def close(self) -> None:
        loop = asyncio.get_running_loop()
        for m in (getattr(self, "_drive_m", None), getattr(self, "_host_m", None)):
            if m is not None:
                try:
                    loop.remove_reader(m)
                except (ValueError, OSError):
                    pass
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):
                pass
            self._task = None
        for fd in self._fds:
            try:
                os.close(fd)
            except OSError:
                pass
        self._fds.clear()

    # -- relay --------------------------------------------------------------------------------
    def _readable(self, fd: int, direction: str) -> None:
        try:
            data = os.read(fd, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:                # no one on the other side of this pty (yet)
            return
        if data:
            self._q.put_nowait((direction, data, time.monotonic()))

    async def _pace(self) -> None:
        while True:
            direction, data, t_ready = await self._q.get()
            now = time.monotonic()
            start = max(now, t_ready, self._free_at + self.t35_s)
            if self._free_at > 0:
                gap = (start - self._free_at) / self.char_s
                self.min_gap_chars = gap if self.min_gap_chars is None else min(self.min_gap_chars, gap)
            end = start + len(data) * self.char_s
            self.frames[direction] += 1
            self.bytes[direction] += len(data)
            if direction == "to_drive" and self._take("silent"):
                # the request is on the wire but the slave does not hear it: the line stays busy, no reply
                await self._sleep_until(end)
                self._free_at = end
                continue
            if direction == "to_host" and self._take("crc_error"):
                data = data[:-1] + bytes([data[-1] ^ 0xFF])
            target = self._drive_m if direction == "to_drive" else self._host_m
            if direction == "to_host" and len(data) > 1 and self._take("gap"):
                half = len(data) // 2
                await self._sleep_until(start + half * self.char_s)
                self._write(target, data[:half])
                end += self.gap_s
                await self._sleep_until(end)
                self._write(target, data[half:])
            elif direction == "to_host" and self._take("late_reply"):
                end += self.late_s             # the slave answers late; what the host sent since waits behind it
                await self._sleep_until(end)
                self._write(target, data)
            else:
                await self._sleep_until(end)
                self._write(target, data)
            self._free_at = end

    def _take(self, fault: str) -> bool:
        if self.pending[fault] > 0:
            self.pending[fault] -= 1
            self.injected[fault] += 1
            return True
        return False

    @staticmethod
    async def _sleep_until(t: float) -> None:
        d = t - time.monotonic()
        if d > 0:
            await asyncio.sleep(d)

    @staticmethod
    def _write(fd: int, data: bytes) -> None:
        view = memoryview(data)
        deadline = time.monotonic() + 1.0
        while view:
            try:
                n = os.write(fd, view)
                view = view[n:]
            except BlockingIOError:
                if time.monotonic() > deadline:   # nobody reads this end: the bytes are lost on the wire
                    return
                time.sleep(0.0005)
            except OSError:
                return

    # -- faults -------------------------------------------------------------------------------
    def inject(self, fault: str, count: int = 1, gap_s: float = 0.2, delay_s: float = 0.3) -> dict:
        if fault not in FAULTS:
            raise ValueError(f"unknown RTU line fault {fault!r}; known: {', '.join(FAULTS)}")
        if not (isinstance(count, int) and 1 <= count <= 100_000):
            raise ValueError(f"{fault}: count must be an integer 1..100000, got {count!r}")
        if fault == "gap":
            if not 0 < float(gap_s) <= 30:
                raise ValueError(f"gap: gap_s must be > 0 and <= 30 wall seconds, got {gap_s!r}")
            self.gap_s = float(gap_s)
        if fault == "late_reply":
            if not 0 < float(delay_s) <= 30:
                raise ValueError(f"late_reply: delay_s must be > 0 and <= 30 wall seconds, got {delay_s!r}")
            self.late_s = float(delay_s)
        self.pending[fault] += count
        return {"fault": fault, "count": count, "wall": time.time()}

    def clear(self) -> None:
        self.pending = {f: 0 for f in FAULTS}

    def status(self) -> dict:
        return {"baudrate": self.baudrate, "char_s": self.char_s, "t35_s": self.t35_s,
                "drive_path": self.drive_path, "host_path": self.host_path, "frames": dict(self.frames),
                "bytes": dict(self.bytes), "min_gap_chars": self.min_gap_chars,
                "injected": dict(self.injected), "pending": dict(self.pending)}
