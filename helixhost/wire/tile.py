"""Protocol 1.1: the drop tile, the driver's copy of the firing planner's periodic drop levels
(pack, unpack, its id, and the TileBegin/TileData/TileEnd messages that upload it)."""
from __future__ import annotations

import struct
import zlib

import numpy as np

from .messages import MAX_PAYLOAD, ProtocolError, TileBegin, TileData, TileEnd
from .codec1 import line_bytes, pack_lines, unpack_lines, _check_bpp


# --------------------------------------------------------------------------------------------
# protocol 1.1: the drop tile and codec 2 (TILE: coverage runs; levels come from the driver's tile)
# --------------------------------------------------------------------------------------------
TILE_DATA_HEADER_LEN = 8       # TileData: u32 tile_id, u32 offset, then bytes


def _check_tile(tile, bits_per_pixel: int) -> np.ndarray:
    bpp = _check_bpp(bits_per_pixel)
    t = np.asarray(tile)
    if t.ndim != 2 or t.dtype != np.uint8:
        raise ProtocolError(f"tile must be a uint8 array (period, nozzles), got {t.dtype} {t.shape}")
    P_, N = t.shape
    if not (1 <= P_ <= 2 ** 31 - 1) or not (1 <= N <= 65535):
        raise ProtocolError(f"tile shape {t.shape}: period must be >= 1 and nozzles 1..65535")
    if t.size and int(t.max()) >= (1 << bpp):
        raise ProtocolError(f"tile level {int(t.max())} exceeds the {bpp}-bit range 0..{(1 << bpp) - 1}; "
                            f"check bits_per_pixel of the machine profile")
    return np.ascontiguousarray(t)


def pack_tile(tile, bits_per_pixel: int) -> bytes:
    """Tile uint8 (P, N) -> the packed bytes the driver receives: P lines of line_bytes(N, bpp), row 0 first."""
    t = _check_tile(tile, bits_per_pixel)
    return pack_lines(t, bits_per_pixel).tobytes()


def unpack_tile(data, period: int, nozzles: int, bits_per_pixel: int) -> np.ndarray:
    """Inverse of :func:`pack_tile`; ProtocolError if the size or the pad bits are wrong."""
    bpp = _check_bpp(bits_per_pixel)
    W = line_bytes(nozzles, bpp)
    if len(data) != period * W:
        raise ProtocolError(f"tile data is {len(data)} bytes, a {period} x {nozzles} tile at {bpp} bpp is "
                            f"{period * W}")
    packed = np.frombuffer(bytes(data), np.uint8).reshape(period, W)
    if nozzles * bpp != W * 8 and unpack_lines(packed, W * 8 // bpp, bpp)[:, nozzles:].any():
        raise ProtocolError(f"tile: non-zero pad bits beyond nozzle {nozzles - 1}")
    return unpack_lines(packed, nozzles, bpp)


def tile_id_of(tile, bits_per_pixel: int) -> int:
    """A tile's identity: CRC-32 of (period, nozzles, bpp, packed bytes), never 0 (0 = "no tile")."""
    t = _check_tile(tile, bits_per_pixel)
    crc = zlib.crc32(struct.pack("<4sIHB", b"HXT1", t.shape[0], t.shape[1], int(bits_per_pixel)))
    crc = zlib.crc32(pack_lines(t, bits_per_pixel), crc)
    return crc or 1


def tile_messages(tile_id: int, tile, bits_per_pixel: int, max_payload: int = MAX_PAYLOAD) -> list:
    """[TileBegin, TileData..., TileEnd] uploading ``tile`` as ``tile_id`` in frames of <= max_payload bytes."""
    t = _check_tile(tile, bits_per_pixel)
    if not (1 <= int(tile_id) <= 0xFFFFFFFF):
        raise ProtocolError(f"tile_id must be 1..2**32-1 (0 means no tile), got {tile_id!r}")
    data = pack_tile(t, bits_per_pixel)
    chunk = (min(max_payload, MAX_PAYLOAD) - TILE_DATA_HEADER_LEN) // 4 * 4
    if chunk < 4:
        raise ProtocolError(f"max_payload {max_payload} too small for tile data")
    msgs = [TileBegin(tile_id=int(tile_id), period=t.shape[0], nozzles=t.shape[1], bits_per_pixel=int(bits_per_pixel),
                      total_bytes=len(data), crc=zlib.crc32(data))]
    for off in range(0, len(data), chunk):
        msgs.append(TileData(tile_id=int(tile_id), offset=off, data=data[off:off + chunk]))
    msgs.append(TileEnd(tile_id=int(tile_id)))
    return msgs
