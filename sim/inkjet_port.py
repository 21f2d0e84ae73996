"""The simulated inkjet driver's transport: its one host connection (TCP or a pty), the link's byte rate,
and the link faults that live on the wire (a dropped link, corrupted bytes), apart from what the board does
with the frames (:mod:`helixsim.inkjet`).

* One host connection at a time, over TCP (``await serve_tcp(host, port) -> port``; a new connection replaces
  the old one, as a USB re-plug would) or a pseudo-terminal (``open_pty() -> slave path``).
* The link's byte rate in *simulated* seconds: received bytes are taken at ``baudrate / 10`` bytes per
  simulated second (8N1; on a pty the rate the host set by termios), so the host sees real back-pressure.
  A wire that was busy (bytes waiting) at the last step kept delivering while this process did not run (a
  UART receives into its FIFO whatever the firmware does): the whole interval counts, up to what waits. A
  wire that was idle banks nothing (at most a 10 ms burst): when the new bytes came during the gap is not
  known. Capped always, a simulator starved of CPU for 300 ms lost 290 ms of link capacity it would have had,
  and underran where a real driver would not (the demo under CI's load).
* ``corrupt`` flips bits of the next N received or sent bytes; ``drop_link`` closes the TCP connection or
  drops what the pty carries for a while; ``stall`` stops taking bytes.

:class:`SimPortMixin` keeps its state on the board (``_conn``, ``_pty``, ``connections``), where the pty cable
(:mod:`helixsim.cable`) and the tests reach it.
"""
from __future__ import annotations

import asyncio
import os
import random
import time

from helixhost import wire as P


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


class SimPortMixin:
    """The board's end of the link (see the module docstring); the board supplies ``_start()`` (its loop),
    ``_new_decoder()``, ``_expected`` (the ack every frame carries), ``clock`` and ``baudrate``."""

    def _init_port(self) -> None:
        self._conn = None
        self._server = None
        self._pty = None
        self._rx = bytearray()
        self._rx_allow = 0.0
        self._rx_busy = False            # bytes were waiting after the last step: the wire is busy
        self._last_sim = None
        self._corrupt = {"rx": 0, "tx": 0}
        self._stall_until = 0.0
        self._pty_drop_until = 0.0
        self.bytes_rx = 0
        self.bytes_tx = 0
        self.connections = 0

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

    def _attach(self, conn):
        old = self._conn
        self._conn = conn
        self.connections += 1
        self._rx.clear()
        self._rx_busy = False
        self._dec = self._new_decoder()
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

    def _rx_take(self, now_w: float, now_s: float) -> bytes:
        """The received bytes the link's byte rate lets through since the last step (corrupted as injected)."""
        rate = (self._pty_baud(now_w) if self._pty is not None else self.baudrate) / 10.0
        if self._last_sim is None:
            self._last_sim = now_s
        cap = rate * self.clock.time_scale * 0.01 + 4096
        if self._rx_busy:                # the wire delivered all along: the whole interval, up to what waits
            cap = max(cap, len(self._rx))
        self._rx_allow = min(self._rx_allow + (now_s - self._last_sim) * rate, cap)
        self._last_sim = now_s
        stalled = now_w < self._stall_until
        self._rx_busy = bool(self._rx) and not stalled
        if stalled or not (self._rx and self._rx_allow >= 1):
            return b""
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
        self._rx_busy = bool(self._rx)
        return bytes(chunk)

    def _rx_resume(self) -> None:
        if self._conn is not None and self._conn.paused and len(self._rx) < 64 * 1024:
            self._conn.resume()

    def _pty_baud(self, now_w: float) -> int:
        """The baud rate the host set on the pty (termios, as a UART would be clocked), re-read every 50 ms;
        the configured ``baudrate`` when the speed is not a standard termios one (or nobody set it yet)."""
        if now_w < getattr(self, "_pty_baud_at", 0.0):
            return self._pty_baud_v
        from .ptybaud import termios_baud
        self._pty_baud_at = now_w + 0.05
        self._pty_baud_v = termios_baud(self._pty[1]) or self.baudrate
        return self._pty_baud_v

    def _port_fault(self, fault: str, now: float, kw: dict) -> bool:
        """The link faults (drop_link, corrupt, stall); False for another fault name."""
        if fault == "drop_link":
            if isinstance(self._conn, _TcpConn):
                self._conn.close()
            elif isinstance(self._conn, _PtyConn):
                self._pty_drop_until = now + float(kw.get("duration_s", 0.5))
                self._rx.clear()
                self._rx_busy = False
        elif fault == "corrupt":
            d = kw.get("direction", "rx")
            if d not in ("rx", "tx"):
                raise ValueError(f"corrupt: direction must be 'rx' or 'tx', got {d!r}")
            self._corrupt[d] += int(kw.get("bytes", 1))
        elif fault == "stall":
            self._stall_until = now + float(kw.get("duration_s", 0.5))
        else:
            return False
        return True

    def _port_clear(self) -> None:
        self._corrupt = {"rx": 0, "tx": 0}
        self._stall_until = self._pty_drop_until = 0.0

    def _hang_up(self, notice: bool) -> None:
        """A reset board leaves its TCP connection (a USB board re-enumerates); with ``notice`` after the
        bytes already written (FIN, then close later: a close with the host's bytes still unread would reset
        the connection and the host would lose the notice)."""
        self._rx.clear()
        self._rx_busy = False
        self._dec = self._new_decoder()
        if isinstance(self._conn, _TcpConn):
            conn, t = self._conn, self._conn.transport
            self._conn = None                    # the board is gone from this connection
            if notice and t is not None and not t.is_closing() and t.can_write_eof():
                t.write_eof()
                asyncio.get_running_loop().call_later(0.2, conn.close)
            else:
                conn.close()

    async def _close_port(self) -> None:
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
