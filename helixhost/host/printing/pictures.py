"""Live pictures of the revolution being printed, for the dashboard: a projection disk with the arm at its
angle, or the flattened strip with the current line marked. Downscaled, cached, rendered at most ~3 times a
second (the API renders them in a thread, off the streaming loop)."""
from __future__ import annotations

import io
import math
import time

import numpy as np


class LivePictures:
    """``keep(n, preview)`` as revolutions go out (the sender); ``png(kind, turns, marker)`` on request."""

    LIVE_MIN_PERIOD_S = 0.3
    #: revolutions kept: the sender runs ahead of the arm by the driver's buffer (16k lines, over 2 revolutions
    #: of helix-mini), so keeping three lost the one being printed and the live disk showed nothing
    KEEP_REVS = 8

    def __init__(self, machine):
        self.machine = machine
        self.previews: dict[int, np.ndarray] = {}     # revolution -> downscaled drop levels (rows, cols)
        self._png_cache: dict[tuple, tuple[float, bytes]] = {}
        self._disk_map = None

    def keep(self, n: int, preview: np.ndarray) -> None:
        """The preview of revolution ``n`` (the last ``KEEP_REVS`` are kept)."""
        self.previews[n] = preview
        for k in [k for k in self.previews if k <= n - self.KEEP_REVS]:
            del self.previews[k]

    def clear(self) -> None:
        self.previews.clear()

    def png(self, kind: str, turns: float, marker: bool = True) -> bytes:
        """PNG of the revolution at ``turns``: ``"disk"`` (projection disk with the arm at its angle)
        or ``"strip"`` (flattened, current line marked). ``marker=False`` leaves the arm / line marker
        out (a client that draws its own, smoothly)."""
        if kind not in ("disk", "strip"):
            raise ValueError(f"live picture kind must be 'disk' or 'strip', got {kind!r}")
        now = time.monotonic()
        key = (kind, bool(marker))
        hit = self._png_cache.get(key)
        if hit is not None and now - hit[0] < self.LIVE_MIN_PERIOD_S:
            return hit[1]
        from PIL import Image
        L = self.machine.lines_per_rev
        n = math.floor(turns)
        pv = self.previews.get(n)
        if pv is None:
            pv = np.zeros((min(128, self.machine.num_nozzles), min(720, L)), dtype=np.uint8)
        top = max(1, self.machine.levels - 1)
        grey = 255 - (pv.astype(np.uint16) * 255 // top).astype(np.uint8)       # (rows, cols)
        frac = turns - n
        if kind == "strip":
            rgb = np.repeat(grey[:, :, None], 3, axis=2)
            col = min(rgb.shape[1] - 1, int(frac * rgb.shape[1]))
            if marker:
                rgb[:, max(0, col - 1):col + 1] = (220, 30, 30)
            img = Image.fromarray(rgb, "RGB")
        else:
            img = Image.fromarray(self.render_disk(grey, frac if marker else None), "RGB")
        buf = io.BytesIO()
        img.save(buf, format="PNG")
        data = buf.getvalue()
        self._png_cache[key] = (now, data)
        return data

    def render_disk(self, grey: np.ndarray, frac: float | None, size: int = 256) -> np.ndarray:
        """Projection disk uint8 (size, size, 3) from a preview (rows: outermost first, cols: lines),
        with the arm drawn at revolution fraction ``frac`` (None: no arm)."""
        m = self.machine
        rows, cols = grey.shape
        key = (rows, cols, size)
        if self._disk_map is None or self._disk_map[0] != key:
            R = m.r_max_mm * 1.02
            c = (np.arange(size) + 0.5) / size * 2 * R - R
            x, y = np.meshgrid(c, -c)
            r = np.hypot(x, y)
            th = (np.arctan2(y, x) - m.phi0_rad) % (2 * np.pi)
            col = np.minimum((th / (2 * np.pi) * cols).astype(np.int64), cols - 1)
            edges = np.sort(m.nozzle_radius_mm)
            j = np.clip(np.searchsorted(edges, r) - 1, 0, m.num_nozzles - 1)
            row = rows - 1 - np.minimum(j * rows // m.num_nozzles, rows - 1)
            inside = (r >= m.r_min_mm) & (r <= m.r_max_mm)
            self._disk_map = (key, row, col, inside, R)
        _, row, col, inside, R = self._disk_map
        g = np.where(inside, grey[row, col], 235).astype(np.uint8)
        rgb = np.repeat(g[:, :, None], 3, axis=2)
        if frac is None:
            return rgb
        a = m.phi0_rad + 2 * np.pi * frac
        t = np.linspace(m.r_min_mm, m.r_max_mm, size)
        px = ((t * np.cos(a) + R) / (2 * R) * size).astype(int)
        py = ((R - t * np.sin(a)) / (2 * R) * size).astype(int)
        ok = (px >= 0) & (px < size) & (py >= 0) & (py < size)
        rgb[py[ok], px[ok]] = (220, 30, 30)
        return rgb
