"""The simulated inkjet driver's drop tile (protocol 1.1, PROTOCOL.md 4 and 6b): the one it holds and the one
being uploaded, as firmware keeps it.

:class:`TileStore` takes TILE_BEGIN / TILE_DATA / TILE_END (size, offsets and CRC-32 checked, up to
``capacity`` packed bytes), says what to report in TILE_STATUS, and counts uploads: ``loaded`` since power-on
(``InkjetSim.status()["tiles_loaded"]``; a reset clears it, a reboot does not) and ``uploads`` /
``uploads_started`` since the simulator started (``status()["since_start"]``: neither a reboot nor a reset
clears them, so a shared test rig can prove how many uploads a session saw). No link, no job: the board says
whether a codec-2 job is running on the tile (``busy``), so the store can be tested alone.
"""
from __future__ import annotations

import zlib

import numpy as np

from helixhost import wire as P


class TileStore:
    """One driver's drop tile (see the module docstring)."""

    def __init__(self, capacity: int, max_nozzles: int, check_crc: bool = True):
        self.capacity = int(capacity)
        self.max_nozzles = int(max_nozzles)
        self.check_crc = bool(check_crc)
        self.tile: np.ndarray | None = None          # uint8 (P, N) levels, READY
        self.info: P.TileBegin | None = None         # its TILE_BEGIN
        self._load: dict | None = None               # {"begin": TileBegin, "buf": bytearray, "received": int}
        self.loaded = 0                              # uploads taken since power-on (TILE_END accepted)
        self.uploads = 0                             # ... since the simulator started (a reset keeps it)
        self.uploads_started = 0                     # TILE_BEGINs taken since the simulator started

    def lose(self) -> None:
        """Power gone (a reboot): the tile and an upload in progress are lost."""
        self.tile = self.info = self._load = None

    def status(self) -> P.TileStatus:
        ld = self._load
        if ld is not None:
            b = ld["begin"]
            return P.TileStatus(tile_id=b.tile_id, period=b.period, nozzles=b.nozzles,
                                bits_per_pixel=b.bits_per_pixel, tile_state=P.TileState.LOADING,
                                received=ld["received"], total_bytes=b.total_bytes, capacity=self.capacity)
        t = self.info
        if t is None or self.tile is None:
            return P.TileStatus(capacity=self.capacity)
        return P.TileStatus(tile_id=t.tile_id, period=t.period, nozzles=t.nozzles, bits_per_pixel=t.bits_per_pixel,
                            tile_state=P.TileState.READY, received=t.total_bytes, total_bytes=t.total_bytes,
                            capacity=self.capacity)

    def take(self, m, busy: str | None = None) -> tuple[str | None, bool]:
        """One tile message -> (BAD_TILE text or None, whether a TILE_STATUS is due now). ``busy``: the state
        name of a codec-2 job running on the current tile (a TILE_BEGIN is refused then)."""
        if isinstance(m, P.TileBegin):
            return self._begin(m, busy), False
        ld = self._load
        if ld is None or ld["begin"].tile_id != m.tile_id:
            return (f"{type(m).__name__} for tile {m.tile_id:#010x} without its TILE_BEGIN: start the upload "
                    f"again"), False
        b = ld["begin"]
        if isinstance(m, P.TileData):
            n = len(m.data)
            if m.offset != ld["received"] or m.offset + n > b.total_bytes:
                return (f"tile {m.tile_id:#010x}: data at {m.offset}..{m.offset + n - 1}, expected offset "
                        f"{ld['received']} of {b.total_bytes}"), False
            ld["buf"][m.offset:m.offset + n] = m.data
            ld["received"] += n
            return None, False
        # TileEnd
        self._load = None
        why = None
        if ld["received"] != b.total_bytes:
            why = f"{ld['received']} of {b.total_bytes} bytes received"
        elif zlib.crc32(ld["buf"]) != b.crc and self.check_crc:
            why = f"CRC-32 {zlib.crc32(ld['buf']):#010x} does not match TILE_BEGIN's {b.crc:#010x}"
        else:
            try:
                tile = P.unpack_tile(ld["buf"], b.period, b.nozzles, b.bits_per_pixel)
            except P.ProtocolError as e:
                why = str(e)
        if why:
            return f"tile {m.tile_id:#010x} not taken: {why}; upload it again", True
        tile.setflags(write=False)
        self.tile, self.info = tile, b
        self.loaded += 1
        self.uploads += 1
        return None, True

    def _begin(self, m: P.TileBegin, busy: str | None) -> str | None:
        if busy:
            return f"tile {m.tile_id:#010x}: a codec-2 job is {busy} on the current tile: abort or finish it first"
        why = None
        W = P.line_bytes(m.nozzles, m.bits_per_pixel) if m.bits_per_pixel in (1, 2, 4) else 0
        if m.tile_id == 0:
            why = "tile_id 0 is reserved (no tile)"
        elif not W or not 1 <= m.nozzles <= self.max_nozzles:
            why = f"{m.nozzles} nozzles at {m.bits_per_pixel} bpp not supported"
        elif m.period < 1 or m.total_bytes != m.period * W:
            why = (f"total_bytes {m.total_bytes} is not period {m.period} x {W} bytes per line "
                   f"({m.nozzles} nozzles at {m.bits_per_pixel} bpp)")
        elif m.total_bytes > self.capacity:
            why = (f"tile of {m.total_bytes} bytes does not fit this driver's {self.capacity} bytes: use a "
                   f"shorter period_lines")
        if why:
            return f"tile {m.tile_id:#010x}: {why}"
        self.tile = self.info = None            # the old tile is gone once a new upload starts
        self._load = {"begin": m, "buf": bytearray(m.total_bytes), "received": 0}
        self.uploads_started += 1
        return None
