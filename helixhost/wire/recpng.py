"""The record pictures' PNG writer: ``sliced/rev_NNNNN.png`` (the host, what it sent) and
``printed/rev_NNNNN.png`` (the simulated driver, what it fired), one greyscale picture per revolution
(x = line, y = nozzle row; helixhost.host.report reads them). Not imported by this package's ``__init__``.

A plain 8-bit greyscale PNG that any reader opens (PIL, browsers): the rows unfiltered (filter type 0) and
deflated at level 1. A revolution of helix-mini (860 x 7154) writes in ~30 ms of one core, where PIL's encoder
(adaptive row filters) takes ~95 ms at level 1 and ~185 ms at its default 6, and both ends write one per
revolution while the print runs. The host and the simulator share this writer, so the same pixels give the
same bytes (the demo's report compares those before decoding anything: helixhost.host.report).
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

__all__ = ["encode_grey_png", "write_grey_png"]

_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def encode_grey_png(img: np.ndarray, text: dict[str, str] | None = None, level: int = 1) -> bytes:
    """PNG bytes of ``img`` (uint8 (H, W), 0 black .. 255 white); ``text``: tEXt chunks (latin-1)."""
    img = np.asarray(img)
    if img.dtype != np.uint8 or img.ndim != 2 or 0 in img.shape:
        raise ValueError(f"a record picture is uint8 (H, W) and not empty, got {img.dtype} {img.shape}")
    h, w = img.shape
    raw = np.empty((h, w + 1), dtype=np.uint8)
    raw[:, 0] = 0                                   # filter type 0 (none) on every row
    raw[:, 1:] = img
    out = [_SIGNATURE, _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))]
    for k, v in (text or {}).items():
        out.append(_chunk(b"tEXt", k.encode("latin-1") + b"\0" + str(v).encode("latin-1")))
    out.append(_chunk(b"IDAT", zlib.compress(raw.tobytes(), level)))
    out.append(_chunk(b"IEND", b""))
    return b"".join(out)


def write_grey_png(path, img: np.ndarray, text: dict[str, str] | None = None) -> None:
    """Write :func:`encode_grey_png` of ``img`` to ``path`` (as it is: callers that replace a picture write a
    temporary file and ``os.replace`` it)."""
    Path(path).write_bytes(encode_grey_png(img, text))
