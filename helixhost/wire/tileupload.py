"""The inkjet link's drop-tile upload (protocol 1.1, PROTOCOL.md 4): a session exchange of its own.

``await link.upload_tile(tile_id, tile, bpp)`` makes the driver hold the machine's drop tile: TILE_BEGIN,
chunked TILE_DATA in the send window, TILE_END, then the driver's TILE_STATUS confirming it (size and CRC-32
checked there); skipped when the driver already reports that tile READY with the same shape. ``link.tile`` is
the tile the driver last reported. :class:`TileUploadMixin` runs on :class:`helixhost.wire.link.InkjetLink`
(its ``_reliable``, ``info``, ``_tile`` and ``_tile_waiters``).
"""
from __future__ import annotations

import asyncio
import time

from .. import wire as P
from .errors import DriverRefusedError, LinkError, LinkTimeout


class TileUploadMixin:
    """``upload_tile`` and ``tile`` of :class:`helixhost.wire.link.InkjetLink` (see the module docstring)."""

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
        # packing the tile and framing its chunks is numpy work of 0.1-0.2 s (helix-mini, CI): off the loop
        msgs = await asyncio.to_thread(P.tile_messages, tid, t, int(bits_per_pixel), self.max_payload)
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

    def _on_tile_status(self, m: P.TileStatus) -> None:
        self._tile = m
        for tid, fut in list(self._tile_waiters):
            if not fut.done() and (m.tile_id == tid or m.tile_state == P.TileState.NONE):
                fut.set_result(m)
