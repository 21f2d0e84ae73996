"""The chaos suite's inkjet link proxy (bench/chaos.py): loopback TCP between the daemon and the simulated
driver, in its own thread and event loop, that passes everything unchanged except during a *burst*:
``burst("drop" | "dup" | "reorder", frames)`` drops, duplicates or swaps (each with the next one) the next
``frames`` sequenced frames the host sends; ``blackhole(seconds)`` throws away every byte both ways.
What it did is counted in ``stats`` (seen by the proxy, not by either end).
"""
from __future__ import annotations

import asyncio
import struct
import threading
import time

MAGIC = b"\xa5\x5a"
HEADER = 12          # magic(2) type flags seq(2) ack(2) len(2) + 2 more header bytes before the payload
TRAILER = 4          # CRC-32


class ChaosProxy:
    def __init__(self, target_port: int):
        self.target = target_port
        self.port: int | None = None
        self.stats = {"connections": 0, "dropped": 0, "duplicated": 0, "reordered": 0, "blackholed_bytes": 0}
        self._burst: list | None = None
        self._blackhole_until = 0.0
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server = None
        self._tasks: set = set()
        self._writers: set = set()

    # ---------------------------------------------------------------- control (any thread)
    def start(self) -> int:
        ready = threading.Event()

        def run():
            self._loop = asyncio.new_event_loop()
            asyncio.set_event_loop(self._loop)
            self._server = self._loop.run_until_complete(asyncio.start_server(self._client, "127.0.0.1", 0))
            self.port = self._server.sockets[0].getsockname()[1]
            ready.set()
            self._loop.run_forever()
            self._loop.run_until_complete(self._shutdown())
            self._loop.close()

        self._thread = threading.Thread(target=run, name="chaos-proxy", daemon=True)
        self._thread.start()
        if not ready.wait(10):
            raise RuntimeError("the chaos proxy did not start listening within 10 s")
        return self.port

    def burst(self, mode: str, frames: int) -> None:
        if mode not in ("drop", "dup", "reorder"):
            raise ValueError(f"burst mode must be drop, dup or reorder, got {mode!r}")
        with self._lock:
            self._burst = [mode, int(frames)]

    def blackhole(self, seconds: float) -> None:
        with self._lock:
            self._blackhole_until = time.monotonic() + float(seconds)

    def stop(self) -> None:
        if self._loop is not None and self._thread is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(10)

    # ---------------------------------------------------------------- the proxy's loop
    async def _shutdown(self):
        if self._server is not None:
            self._server.close()
        for w in list(self._writers):
            w.close()
        for t in list(self._tasks):
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)

    async def _client(self, r, w):
        self.stats["connections"] += 1
        try:
            tr, tw = await asyncio.open_connection("127.0.0.1", self.target)
        except OSError:
            w.close()
            return
        self._writers.update((w, tw))
        for a, b, up in ((r, tw, True), (tr, w, False)):
            t = asyncio.ensure_future(self._pump(a, b, w if up else tw, up))
            self._tasks.add(t)
            t.add_done_callback(self._tasks.discard)

    def _holed(self, n: int) -> bool:
        if time.monotonic() < self._blackhole_until:
            self.stats["blackholed_bytes"] += n
            return True
        return False

    async def _pump(self, r, w, other, up: bool):
        buf = bytearray()
        held: bytes | None = None
        try:
            while True:
                data = await r.read(65536)
                if not data:
                    break
                if self._holed(len(data)):
                    continue
                if not up or self._burst is None and held is None:
                    if up and buf:              # a burst just ended mid-parse: flush what was buffered
                        data, buf = bytes(buf) + data, bytearray()
                    w.write(data)
                    await w.drain()
                    continue
                buf += data
                out = bytearray()
                while True:
                    i = buf.find(MAGIC)
                    if i < 0:
                        k = len(buf) - 1 if buf.endswith(b"\xa5") else len(buf)
                        out += buf[:k]
                        del buf[:k]
                        break
                    if len(buf) - i < HEADER:
                        break
                    if i:
                        out += buf[:i]
                        del buf[:i]
                    _typ, flags, _seq, _ack, ln = struct.unpack_from("<BBHHH", buf, 2)
                    n = HEADER + ln + TRAILER
                    if len(buf) < n:
                        break
                    frame = bytes(buf[:n])
                    del buf[:n]
                    out += self._mangle(frame, flags & 1, held_ref := [held])
                    held = held_ref[0]
                if out:
                    w.write(bytes(out))
                    await w.drain()
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            w.close()
            other.close()

    def _mangle(self, frame: bytes, sequenced: int, held_ref: list) -> bytes:
        held = held_ref[0]
        if held is not None:                     # reorder: the held frame goes after this one
            held_ref[0] = None
            self.stats["reordered"] += 1
            return frame + held
        with self._lock:
            b = self._burst
            if b is None or not sequenced:
                return frame
            mode = b[0]
            b[1] -= 1
            if b[1] <= 0:
                self._burst = None
        if mode == "drop":
            self.stats["dropped"] += 1
            return b""
        if mode == "dup":
            self.stats["duplicated"] += 1
            return frame + frame
        held_ref[0] = frame
        return b""
