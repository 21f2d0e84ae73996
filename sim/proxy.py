"""A frame-aware loopback TCP proxy for the inkjet link: loses exactly the frames a test or benchmark names.

``FrameDropProxy(target_port)``; ``port = await proxy.start()``; ``proxy.arm(seq, "drop" | "corrupt")`` makes
it throw away (or flip one payload bit in) the first copy of the host's sequenced frame ``seq`` that passes;
``proxy.t_lost`` is when it did, ``proxy.t_acked`` when the first driver STATUS acking that frame passed back
(both ``time.monotonic()``, seen by the proxy, not by either end). Everything else is forwarded unchanged.
"""
from __future__ import annotations

import asyncio
import struct
import time


class FrameDropProxy:
    """Loopback TCP proxy that reads the frames in both directions: drops (or damages) the first copy of
    the host's sequenced frame ``target_seq`` and timestamps the driver's first STATUS acking it."""

    def __init__(self, target_port: int):
        self.target = target_port
        self.server = None
        self.tasks: set = set()
        self.target_seq = None
        self.mode = "drop"
        self.t_lost = None
        self.t_acked = None

    def arm(self, seq: int, mode: str) -> None:
        if mode not in ("drop", "corrupt"):
            raise ValueError(f"FrameDropProxy.arm: mode must be 'drop' or 'corrupt', got {mode!r}")
        self.target_seq, self.mode, self.t_lost, self.t_acked = seq % 65536, mode, None, None

    async def start(self) -> int:
        self.server = await asyncio.start_server(self._client, "127.0.0.1", 0)
        return self.server.sockets[0].getsockname()[1]

    async def _client(self, r, w):
        tr, tw = await asyncio.open_connection("127.0.0.1", self.target)
        for a, b, up in ((r, tw, True), (tr, w, False)):
            t = asyncio.ensure_future(self._pump(a, b, up))
            self.tasks.add(t)

    async def _pump(self, r, w, up: bool):
        buf = bytearray()
        try:
            while True:
                data = await r.read(65536)
                if not data:
                    break
                buf += data
                out = bytearray()
                while True:
                    i = buf.find(b"\xa5\x5a")
                    if i < 0:                   # no frame start: pass it on (but a last 0xA5 may begin one)
                        k = len(buf) - 1 if buf.endswith(b"\xa5") else len(buf)
                        out += buf[:k]
                        del buf[:k]
                        break
                    if len(buf) - i < 12:
                        break
                    if i:
                        out += buf[:i]
                        del buf[:i]
                    typ, flags, seq, ack, ln = struct.unpack_from("<BBHHH", buf, 2)
                    n = 16 + ln
                    if len(buf) < n:
                        break
                    frame = bytes(buf[:n])
                    del buf[:n]
                    if up and self.t_lost is None and flags & 1 and seq == self.target_seq:
                        self.t_lost = time.monotonic()
                        if self.mode == "drop":
                            continue
                        frame = bytearray(frame)
                        frame[12 + ln // 2] ^= 0x10           # one bit in the payload: CRC fails
                        frame = bytes(frame)
                    if not up and typ == 0x82 and self.t_lost is not None and self.t_acked is None \
                            and 0 < (ack - self.target_seq) % 65536 < 32768:
                        self.t_acked = time.monotonic()
                    out += frame
                if out:
                    w.write(bytes(out))
                    await w.drain()
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            w.close()

    async def close(self):
        self.server.close()
        for t in self.tasks:
            t.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)
        await self.server.wait_closed()
