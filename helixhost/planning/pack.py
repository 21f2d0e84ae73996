"""Pack parts into a helix machine's printable annulus, as low as possible, at least ``gap`` apart.

How it works
------------
The build volume is a square grid of ``cell`` mm columns over the machine's disk; columns whose
square is not wholly inside the printable annulus (``r_min..r_max`` of the nozzles) are blocked.
The packed build is kept as a height map ``H`` (top of the material in each column, machine z).

Each part, in each candidate orientation, becomes a *column model*: for every grid column its
lowest and highest point ``zlo/zhi`` (relative to its bottom).  It is built from points on the
surface no further than ``cell`` from any surface point of the same triangle (each triangle
subdivided to edges <= ``cell``), widened by one column to each side and, in z, by ``cell`` times
the sine of the sample's triangle's tilt, clamped to that triangle's own z range (so flat tops and
bottoms are exact; see pack_columns), so the true part lies inside its column model: the model is
conservative, never optimistic.

``H`` is dilated by a ball of radius ``gap``: column ``p`` gets the highest ``H[q] + sqrt(gap^2 -
rho^2)`` over columns ``q`` whose squares are at least ``rho`` apart (``rho`` = centre distance -
cell diagonal).  A part whose every column starts above the dilated map is at least ``gap`` from
every packed part, by true surface distance.  The lowest bottom ``Z`` at every grid offset is one
max-plus correlation of the dilated map with the part's bottom ``zlo``; it is computed exactly
(on the conservative model) with running maxima: the bottom is cut into <= 4 height bands, each
band's footprint into blocks of rows with the same runs, each block a 2-D window maximum
(two ``scipy.ndimage.maximum_filter1d`` passes), so the cost does not grow with the part's area.

Each part goes where the build height ``max(target, its top)`` is lowest (target: the current top,
at least the tallest part and volume / annulus area), then (``strategy="waste"``, the default) the
least empty space it leaves under itself (sum over its footprint of its bottom minus the dilated
map: one FFT correlation per orientation), then the highest bottom (it keeps the floor for the tall
parts: thin plates go over other parts, in the powder, rather than beside them); ``"low"``: its own
top instead; ``"stack"``: the highest bottom alone; then nearest the axis (a compact, inner sweep), over all offsets (any angle around the axis, any
radius) and all its candidate orientations: ``none`` keeps the file's orientation, ``z`` adds
turns about the vertical (its minimal-area rectangle and quarter turns), ``free`` also lays the
part on each face of its oriented bounding box and its most stable resting poses
(``trimesh.poses``).  Parts go in order of decreasing footprint (in their lowest orientation), then height
(``order="area"``, the default; ``"height"``: the other way round).

Nothing is ever interlocked: each packed part lies wholly above every part packed before it in
every column they share, so the cake can be emptied part by part, in reverse packing order, each
lifted straight up.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from scipy import ndimage

from .pack_columns import column_bounds, footprint_sums, surface_samples

__all__ = ["PartSpec", "Placement", "PackResult", "PackError", "PackCancelled", "pack", "write_job",
           "pack_picture", "parse_part_arg", "ROTATE_MODES"]

ROTATE_MODES = ("none", "z", "free")
_SQRT2 = math.sqrt(2.0)


class PackError(ValueError):
    """The parts cannot be packed as asked; the message names the parts and what to do."""


class PackCancelled(RuntimeError):
    """Packing was cancelled (Ctrl-C or the cancel event); nothing was written."""


@dataclass
class PartSpec:
    """One part to pack: a mesh file (or ``builtin:propeller``), its units and how many copies."""
    file: str
    units: str = "mm"
    copies: int = 1


@dataclass
class Placement:
    """One packed copy: what the job file says about it, and the placed mesh (machine frame)."""
    index: int                  # 1-based over all packed copies, in packing order
    label: str                  # "bracket.stl copy 2"
    file: str
    units: str
    copy: int
    rotate_deg: tuple           # (rx, ry, rz), x then y then z, about the part's own centre (job format)
    translate_mm: tuple         # (x, y, z): bounding box xy centre, bottom z (job format)
    z_top_mm: float
    volume_mm3: float
    mesh: trimesh.Trimesh = field(repr=False, default=None)


@dataclass
class PackResult:
    machine: object
    placements: list
    unplaced: list              # labels of the copies that did not fit
    gap_mm: float
    cell_mm: float
    rotate: str
    seconds: float = 0.0
    name: str = "packed build"

    @property
    def z_top_mm(self) -> float:
        return max((p.z_top_mm for p in self.placements), default=self.machine.z0_mm)

    @property
    def height_mm(self) -> float:
        """Packed build height above the z reference."""
        return self.z_top_mm - self.machine.z0_mm

    @property
    def annulus_mm2(self) -> float:
        return math.pi * (self.machine.r_max_mm ** 2 - self.machine.r_min_mm ** 2)

    @property
    def part_volume_mm3(self) -> float:
        return float(sum(p.volume_mm3 for p in self.placements))

    @property
    def density(self) -> float:
        """Part volume / (annulus area x packed height)."""
        h = self.height_mm
        return self.part_volume_mm3 / (self.annulus_mm2 * h) if h > 0 else 0.0

    @property
    def lower_bound_mm(self) -> float:
        """No packing can be lower than the parts' volume spread over the whole annulus, nor than the
        shortest height of the tallest part in any allowed orientation."""
        return self.part_volume_mm3 / self.annulus_mm2

    def summary(self) -> dict:
        return {"parts": len(self.placements), "unplaced": list(self.unplaced),
                "height_mm": round(self.height_mm, 3), "density": round(self.density, 4),
                "volume_lower_bound_mm": round(self.lower_bound_mm, 3),
                "part_volume_mm3": round(self.part_volume_mm3, 1), "gap_mm": self.gap_mm,
                "cell_mm": self.cell_mm, "rotate": self.rotate, "seconds": round(self.seconds, 3)}


def parse_part_arg(text: str, default_copies: int = 1, default_units: str = "mm") -> PartSpec:
    """``FILE``, ``FILE:N`` (N copies) or ``FILE:N:UNITS`` -> PartSpec (``builtin:propeller`` works too)."""
    t = str(text)
    units = default_units
    copies = default_copies
    head = t
    parts = t.rsplit(":", 2)
    # the file itself may hold a colon (builtin:propeller); only trailing numeric / unit fields count
    from ..geometry.model import UNITS
    if len(parts) >= 2 and parts[-1].strip().lower() in UNITS and len(parts) == 3 and parts[-2].isdigit():
        head, copies, units = parts[0], int(parts[1]), parts[2].strip().lower()
    elif len(parts) >= 2 and parts[-1].isdigit():
        head, copies = t.rsplit(":", 1)[0], int(parts[-1])
    if not head or head.endswith(":"):
        raise PackError(f"part {text!r}: no file given; use FILE, FILE:COPIES or FILE:COPIES:UNITS")
    if not 1 <= copies <= 1000:
        raise PackError(f"part {text!r}: {copies} copies is out of range 1..1000")
    return PartSpec(head, units, copies)


# ------------------------------------------------------------------------------------------------
# column models
# ------------------------------------------------------------------------------------------------
@dataclass
class _Column:
    R: np.ndarray               # 3x3 rotation (about the origin; translation is free)
    ext: np.ndarray             # true extents of the rotated part (x, y, z)
    zlo: np.ndarray             # (fy, fx) float32, +inf outside the footprint
    zhi: np.ndarray             # (fy, fx) float32, -inf outside the footprint
    bands: list                 # [(level, [(y0, h, [(x0, w), ...]), ...]), ...]
    area_cells: int
    fft: dict = field(default_factory=dict)     # the footprint's transforms (pack_columns.footprint_sums)

    @property
    def shape(self):
        return self.zlo.shape


def _row_blocks(mask: np.ndarray) -> list:
    """Blocks of consecutive rows with identical runs: [(y0, h, ((x0, w), ...)), ...]."""
    fy, fx = mask.shape
    pad = np.zeros((fy, fx + 2), dtype=np.int8)
    pad[:, 1:-1] = mask
    d = np.diff(pad, axis=1)
    blocks = []
    prev = None
    for y in range(fy):
        starts = np.flatnonzero(d[y] == 1)
        stops = np.flatnonzero(d[y] == -1)
        runs = tuple((int(a), int(b - a)) for a, b in zip(starts, stops))
        if runs and blocks and runs == prev and blocks[-1][0] + blocks[-1][1] == y:
            y0, h, r = blocks[-1]
            blocks[-1] = (y0, h + 1, r)
        elif runs:
            blocks.append((y, 1, runs))
        prev = runs
    return blocks


def _column_model(samples, R: np.ndarray, cell: float, mesh: trimesh.Trimesh, cache: dict | None = None) -> _Column:
    """Conservative column model of ``mesh`` rotated by R, from its surface samples (pack_columns)."""
    ext, lo, hi = column_bounds(samples, mesh, R, cell, cache)
    foot = np.isfinite(lo)
    zl = lo[foot]
    zmin, zmax = float(zl.min()), float(zl.max())
    q_band = max(cell, (zmax - zmin) / 3.0)
    band = np.full(lo.shape, -1, dtype=np.int64)
    band[foot] = np.floor((lo[foot] - zmin) / q_band).astype(np.int64)
    bands = []
    for b in np.unique(band[foot]):
        m = band == b
        bands.append((float(lo[m].min()), _row_blocks(m)))
    return _Column(R=R, ext=ext, zlo=lo.astype(np.float32), zhi=hi.astype(np.float32), bands=bands,
                   area_cells=int(foot.sum()))


def _rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _min_rect_yaw(points_xy: np.ndarray) -> float:
    """Yaw (deg) that turns the smallest-area bounding rectangle of the points to the axes."""
    try:
        T, _ = trimesh.bounds.oriented_bounds_2D(points_xy)
    except Exception:       # degenerate (a line); no preferred yaw
        return 0.0
    return math.degrees(math.atan2(T[1, 0], T[0, 0]))


def _tilts(mesh: trimesh.Trimesh, rotate: str) -> list:
    """Candidate 3-D orientations (before a yaw about z)."""
    if rotate != "free":
        return [np.eye(3)]
    out = [np.eye(3)]
    try:
        to_origin, _ = trimesh.bounds.oriented_bounds(mesh)
        B = to_origin[:3, :3]
        for P in (np.eye(3), np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], float),
                  np.array([[0, 1, 0], [0, 0, 1], [1, 0, 0]], float)):
            out.append(P @ B)
    except Exception:
        pass
    try:        # rest on the largest flat facets of the convex hull (the part's natural resting faces)
        hull = mesh.convex_hull
        order = np.argsort(-np.asarray(hull.facets_area))[:3]
        for nrm in np.asarray(hull.facets_normal)[order]:
            T = trimesh.geometry.align_vectors(nrm, [0.0, 0.0, -1.0])
            out.append(np.asarray(T)[:3, :3])
    except Exception:
        pass
    # keep distinct "up" directions (row 2 of R: the part's direction that becomes +z)
    v = np.asarray(mesh.vertices)
    uniq = []
    for R in out:
        up = R[2]
        if any(float(up @ u) > 0.9999 for _, u in uniq):
            continue
        uniq.append((R, up))
    heights = [float(np.ptp(v @ R[2])) for R, _ in uniq]
    best = min(heights)
    keep = [R for (R, _), h in sorted(zip(uniq, heights), key=lambda t: t[1]) if h <= 1.25 * best + 1.0]
    return keep[:3]


class _Grid:
    """The build: blocked columns outside the annulus, the height map of packed parts, its dilation."""

    def __init__(self, machine, cell: float, gap: float):
        self.m = machine
        self.cell = c = float(cell)
        self.gap = g = float(gap)
        n = int(math.ceil(2 * machine.r_max_mm / c)) + 2
        self.n = n
        self.x0 = -0.5 * n * c                       # lower-left corner of column (0, 0)
        centres = self.x0 + (np.arange(n) + 0.5) * c
        X, Y = np.meshgrid(centres, centres)
        r = np.hypot(X, Y)
        half_diag = 0.5 * c * _SQRT2
        self.blocked = (r < machine.r_min_mm + half_diag) | (r > machine.r_max_mm - half_diag)
        self.H = np.full((n, n), -np.inf, dtype=np.float32)       # top of packed material
        self.label = np.zeros((n, n), dtype=np.int32)             # topmost part per column (1-based)
        self.k = int(math.ceil((g + c * _SQRT2) / c))
        k = self.k
        dy, dx = np.mgrid[-k:k + 1, -k:k + 1]
        rho = np.maximum(0.0, np.hypot(dx, dy) * c - c * _SQRT2)
        self.kfoot = rho <= g
        self.kstruct = np.where(self.kfoot, np.sqrt(np.maximum(g * g - rho * rho, 0.0)), 0.0).astype(np.float32)
        self.D = np.where(self.blocked, np.inf, -np.inf).astype(np.float32)   # dilated map, +inf blocked
        self._cache: dict = {}

    def _window_max(self, h: int, w: int) -> np.ndarray:
        """A[y, x] = max D[y:y+h, x:x+w] for every window inside the grid."""
        key = (h, w)
        A = self._cache.get(key)
        if A is None:
            Mw = self._cache.get((1, w))
            if Mw is None:
                Mw = ndimage.maximum_filter1d(self.D, size=w, axis=1, mode="nearest")
                Mw = Mw[:, w // 2: w // 2 + self.n - w + 1]
                self._cache[(1, w)] = Mw
            if h == 1:
                return Mw
            A = ndimage.maximum_filter1d(Mw, size=h, axis=0, mode="nearest")[h // 2: h // 2 + self.n - h + 1]
            self._cache[key] = A
        return A

    def bottoms(self, col: _Column) -> np.ndarray | None:
        """Lowest bottom z (part frame z = 0) at every offset (oy, ox); inf where it cannot go."""
        fy, fx = col.shape
        ny, nx = self.n - fy + 1, self.n - fx + 1
        if ny <= 0 or nx <= 0:
            return None
        out = np.full((ny, nx), np.float32(self.m.z0_mm), dtype=np.float32)
        band = np.empty((ny, nx), dtype=np.float32)
        for level, blocks in col.bands:
            band.fill(-np.inf)
            for y0, h, runs in blocks:
                for x0, w in runs:
                    np.maximum(band, self._window_max(h, w)[y0:y0 + ny, x0:x0 + nx], out=band)
            band -= np.float32(level)
            np.maximum(out, band, out=out)
        return out

    def place(self, col: _Column, oy: int, ox: int, z: float, label: int) -> None:
        fy, fx = col.shape
        win = self.H[oy:oy + fy, ox:ox + fx]
        top = np.float32(z) + col.zhi
        self.label[oy:oy + fy, ox:ox + fx][top > win] = label
        np.maximum(win, top, out=win)
        k = self.k
        y0, y1 = max(oy - k, 0), min(oy + fy + k, self.n)
        x0, x1 = max(ox - k, 0), min(ox + fx + k, self.n)
        ya, yb = max(y0 - k, 0), min(y1 + k, self.n)
        xa, xb = max(x0 - k, 0), min(x1 + k, self.n)
        src = self.H[ya:yb, xa:xb]
        dil = ndimage.grey_dilation(src, footprint=self.kfoot, structure=self.kstruct, mode="constant",
                                    cval=-np.inf)
        dil = dil[y0 - ya: y1 - ya, x0 - xa: x1 - xa]
        self.D[y0:y1, x0:x1] = np.where(self.blocked[y0:y1, x0:x1], np.inf, dil)
        self._cache.clear()

    def offset_xy(self, oy, ox) -> tuple:
        """Machine xy of a column model's true bounding-box corner when placed at (oy, ox)."""
        c = self.cell
        return self.x0 + (ox + 1) * c, self.x0 + (oy + 1) * c


# ------------------------------------------------------------------------------------------------
# packing
# ------------------------------------------------------------------------------------------------
@dataclass
class _Unique:
    spec: PartSpec
    mesh: trimesh.Trimesh
    volume: float
    columns: list


def _auto_cell(machine) -> float:
    return float(min(2.5, max(0.5, machine.r_max_mm / 250.0)))


def _load(spec: PartSpec):
    from ..geometry.model import _load_builtin, load_mesh, normalize_units
    if spec.file.startswith("builtin:"):
        return _load_builtin(spec.file).mesh
    return load_mesh(spec.file, normalize_units(spec.units, spec.file)).mesh


def _order_key(u: "_Unique", order: str, cell: float):
    low = u.columns[0]                     # the lowest orientation
    h, a = -round(float(low.ext[2]) / cell), -low.area_cells
    if order == "volume":
        return (-(h * a), a)
    return (h, a) if order == "height" else (a, h)


ORDERS = ("area", "height", "volume")
STRATEGIES = ("waste", "low", "stack")


def pack(specs, machine, gap_mm: float = 3.0, rotate: str = "z", cell_mm: float | None = None,
         progress=None, cancel: threading.Event | None = None, name: str = "packed build",
         order: str = "area", strategy: str = "waste") -> PackResult:
    """See :func:`_pack`; a packing that runs out of memory is a PackError that says what to change."""
    try:
        return _pack(specs, machine, gap_mm, rotate, cell_mm, progress, cancel, name, order, strategy)
    except MemoryError:
        raise PackError(f"packing with a {gap_mm:g} mm gap ran out of memory; use a smaller --gap or a coarser --cell") from None


def _pack(specs, machine, gap_mm: float = 3.0, rotate: str = "z", cell_mm: float | None = None,
          progress=None, cancel: threading.Event | None = None, name: str = "packed build",
          order: str = "area", strategy: str = "waste") -> PackResult:
    """Pack ``specs`` (PartSpec list) into ``machine``; copies that do not fit are in ``unplaced``.

    progress: optional callable(done, total, label) after each copy; cancel: a threading.Event that
    stops the packing with :class:`PackCancelled` (Ctrl-C does the same through KeyboardInterrupt).
    Raises PackError for bad arguments, MeshError for a bad mesh.
    """
    t0 = time.perf_counter()
    from ..geometry.machine import Machine
    if isinstance(machine, (str, Path)):
        machine = Machine.load(machine)
    if rotate not in ROTATE_MODES:
        raise PackError(f"rotate {rotate!r}: use one of {', '.join(ROTATE_MODES)}")
    if strategy not in STRATEGIES or order not in ORDERS:
        raise PackError(f"strategy {strategy!r} / order {order!r}: use one of {', '.join(STRATEGIES)} / {', '.join(ORDERS)}")
    if not (0.0 <= gap_mm <= 100.0):
        raise PackError(f"gap {gap_mm} mm is out of range 0..100 mm")
    width = machine.r_max_mm - machine.r_min_mm
    if gap_mm >= width:
        raise PackError(f"gap {gap_mm:g} mm is not less than the annulus' width ({width:g} mm on {machine.name}); "
                        f"use a gap of a few mm (depowdering needs 2-5)")
    cell = _auto_cell(machine) if cell_mm is None else float(cell_mm)
    if not (0.1 <= cell <= 20.0):
        raise PackError(f"cell {cell} mm is out of range 0.1..20 mm")
    if not specs:
        raise PackError("no parts to pack; give at least one mesh file")
    uniques: dict = {}
    for s in specs:
        key = (s.file, s.units)
        if key in uniques:
            continue
        if cancel is not None and cancel.is_set():
            raise PackCancelled("packing cancelled")
        mesh = _load(s)
        samples = surface_samples(mesh, cell)
        cols, seen, zcache = [], set(), {}
        for T in _tilts(mesh, rotate):
            yaws = [0.0]
            if rotate != "none":
                v = np.asarray(mesh.vertices) @ T.T
                y0 = _min_rect_yaw(v[:, :2])
                yaws = sorted({round((y0 + 90.0 * k) % 360.0, 6) for k in range(4)} | {0.0})
            for yaw in yaws:
                col = _column_model(samples, _rot_z(yaw) @ T, cell, mesh, zcache)
                sig = (col.shape, col.zlo.tobytes(), col.zhi.tobytes())
                if sig not in seen:          # symmetric parts: the same model from several yaws
                    seen.add(sig)
                    cols.append(col)
        cols.sort(key=lambda c: (c.ext[2], c.area_cells))
        uniques[key] = _Unique(s, mesh, float(abs(mesh.volume)), cols)
    todo = []
    for s in specs:
        u = uniques[(s.file, s.units)]
        for c in range(s.copies):
            todo.append((u, c + 1, s.copies))
    todo.sort(key=lambda t: _order_key(t[0], order, cell))

    grid = _Grid(machine, cell, gap_mm)
    z_top = machine.z0_mm + machine.build_height_mm
    placements, unplaced = [], []
    cur_top = machine.z0_mm
    # no build can be lower than its tallest part (lowest orientation) nor than volume / annulus area
    vol = sum(t[0].volume for t in todo)
    area = math.pi * (machine.r_max_mm ** 2 - machine.r_min_mm ** 2)
    target = machine.z0_mm + max(max(float(t[0].columns[0].ext[2]) for t in todo), vol / area)
    stack = strategy == "stack"
    hq = 0.05 * cell            # build heights compare to 1/20 cell: the build height comes first
    from scipy.fft import next_fast_len
    fft_n = next_fast_len(grid.n + max(max(c.shape) for t in todo for c in t[0].columns))
    total = len(todo)
    for i, (u, copy, copies) in enumerate(todo):
        if cancel is not None and cancel.is_set():
            raise PackCancelled("packing cancelled")
        if i and todo[i - 1][0] is not u:      # the footprints' transforms (~4 MB each): one part's at a time
            for c in todo[i - 1][0].columns:
                c.fft.clear()
        label = Path(u.spec.file).name + (f" copy {copy}" if copies > 1 else "")
        best = None
        for col in u.columns:
            ez = float(col.ext[2])
            if best is not None and round(max(target, machine.z0_mm + ez) / hq) > best[0][0]:
                continue            # cannot beat the best orientation so far: its top can only be higher
            Z = grid.bottoms(col)
            if Z is None:
                continue
            top = Z + np.float32(col.ext[2])
            ok = np.isfinite(Z) & (top <= z_top + 1e-6)
            if not ok.any():
                continue
            prim = np.where(ok, np.maximum(top, np.float32(target)), np.inf)
            pmin = float(prim.min())
            cand = prim <= pmin + hq
            if stack:       # under the target height: the highest bottom (keeps the floor for tall parts)
                sec = -float(Z[cand].max())
                cand &= Z >= -sec - 0.25 * cell
            elif strategy == "waste":     # the least empty space left under it, then the highest bottom
                wy, wx = np.nonzero(cand)
                fs = footprint_sums(grid.D, machine.z0_mm, np.isfinite(col.zlo), fft_n, grid._cache, col.fft)
                w = (col.area_cells * Z[wy, wx].astype(np.float64) + float(col.zlo[np.isfinite(col.zlo)].sum())
                     - fs[wy, wx]) * cell * cell
                keep = w <= float(w.min()) + 0.5 * cell * cell * cell * max(1.0, 0.02 * col.area_cells)
                cand[wy[~keep], wx[~keep]] = False
                hb = float(Z[cand].max())
                cand &= Z >= hb - 0.25 * cell
                sec = float(w.min()) / (100.0 * cell * cell) - 1e-3 * hb
            else:           # the lowest top
                sec = float(top[cand].min())
                cand &= top <= sec + 0.25 * cell
            oys, oxs = np.nonzero(cand)
            cx = grid.x0 + (oxs + 1) * cell + 0.5 * col.ext[0]
            cy = grid.x0 + (oys + 1) * cell + 0.5 * col.ext[1]
            r = np.hypot(cx, cy)
            j = int(np.argmin(r))
            key = (round(pmin / hq), round(sec / cell), float(r[j]))
            if best is None or key < best[0]:
                best = (key, col, int(oys[j]), int(oxs[j]), float(Z[oys[j], oxs[j]]))
        if best is None:
            unplaced.append(label)
        else:
            _, col, oy, ox, z = best
            grid.place(col, oy, ox, z, len(placements) + 1)
            bx, by = grid.offset_xy(oy, ox)
            v = np.asarray(u.mesh.vertices) @ col.R.T
            v = v - v.min(axis=0) + np.array([bx, by, z])
            placed = trimesh.Trimesh(v, np.asarray(u.mesh.faces), process=False)
            rx, ry, rz = trimesh.transformations.euler_from_matrix(col.R, "sxyz")
            placements.append(Placement(
                index=len(placements) + 1, label=label, file=u.spec.file, units=u.spec.units, copy=copy,
                rotate_deg=tuple(round(math.degrees(a), 9) for a in (rx, ry, rz)),
                translate_mm=(bx + 0.5 * col.ext[0], by + 0.5 * col.ext[1], z),
                z_top_mm=z + float(col.ext[2]), volume_mm3=u.volume, mesh=placed))
            cur_top = max(cur_top, z + float(col.ext[2]))
            target = max(target, cur_top)
        if progress is not None:
            progress(i + 1, total, label)
    return PackResult(machine=machine, placements=placements, unplaced=unplaced, gap_mm=float(gap_mm),
                      cell_mm=cell, rotate=rotate, seconds=time.perf_counter() - t0, name=name)


# ------------------------------------------------------------------------------------------------
# output
# ------------------------------------------------------------------------------------------------
def write_job(result: PackResult, path, absolute: bool = False) -> Path:
    """Write the packed build as an ordinary job file (one entry per copy) that slice/preview/the
    daemon read through :func:`helixhost.model.prepare`.  File paths are relative to the job file
    where possible."""
    import os
    import yaml
    p = Path(path)
    base = p.parent.resolve()
    parts = []
    for pl in result.placements:
        f = pl.file
        if not f.startswith("builtin:"):
            fp = Path(f).resolve()
            if not absolute:
                try:
                    f = os.path.relpath(fp, base)
                except ValueError:
                    f = str(fp)
            else:
                f = str(fp)
        entry = {"file": f}
        if pl.units != "mm":
            entry["units"] = pl.units
        entry["translate_mm"] = [round(float(x), 6) for x in pl.translate_mm]
        if any(abs(a) > 1e-9 for a in pl.rotate_deg):
            entry["rotate_deg"] = [float(a) for a in pl.rotate_deg]
        parts.append(entry)
    doc = {"name": result.name, "machine": result.machine.name, "parts": parts}
    s = result.summary()
    head = (f"# packed by helixhost pack: {s['parts']} parts, height {s['height_mm']:.1f} mm "
            f"(volume lower bound {s['volume_lower_bound_mm']:.1f} mm), density {s['density']:.3f}, "
            f"gap {s['gap_mm']:g} mm, rotate {s['rotate']}\n")
    if result.unplaced:
        head += f"# did not fit: {', '.join(result.unplaced)}\n"
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(head + yaml.safe_dump(doc, sort_keys=False))
    os.replace(tmp, p)
    return p


def _colour(i: int) -> tuple:
    from ..datapath import hashed_uniform
    h = float(hashed_uniform(np.array([i]), salt=7)[0])
    import colorsys
    r, g, b = colorsys.hsv_to_rgb(h, 0.55, 0.95)
    return int(r * 255), int(g * 255), int(b * 255)


def pack_picture(result: PackResult, path, size: int = 900) -> Path:
    """Top view of the packed build (each part its colour, shaded by height) above a side view
    (radius outwards vs z) of every part's outline; labelled with the figures."""
    from PIL import Image, ImageDraw
    m = result.machine
    R = m.r_max_mm
    top_h = size
    side_h = int(size * 0.35)
    im = Image.new("RGB", (size, top_h + side_h + 40), (250, 250, 250))
    d = ImageDraw.Draw(im)
    s = (size - 40) / (2 * R)
    cx = cy = size / 2

    def to_px(x, y):
        return cx + x * s, cy - y * s
    d.ellipse([cx - R * s, cy - R * s, cx + R * s, cy + R * s], fill=(235, 225, 200), outline=(120, 110, 90))
    r0 = m.r_min_mm
    d.ellipse([cx - r0 * s, cy - r0 * s, cx + r0 * s, cy + r0 * s], fill=(250, 250, 250), outline=(120, 110, 90))
    H = max(result.height_mm, 1e-6)
    order = sorted(result.placements, key=lambda p: p.z_top_mm)
    for pl in order:
        base = np.array(_colour(pl.index), dtype=float)
        shade = 0.55 + 0.45 * (pl.z_top_mm - m.z0_mm) / H
        col = tuple(int(x) for x in base * shade)
        tri = pl.mesh.vertices[pl.mesh.faces][:, :, :2]
        # footprint: projected triangles facing up (their union is the projection)
        up = pl.mesh.face_normals[:, 2] > 1e-9
        for t in tri[up]:
            d.polygon([to_px(*q) for q in t], fill=col)
    for pl in result.placements:
        x, y = pl.translate_mm[:2]
        px, py = to_px(x, y)
        d.text((px - 6, py - 6), str(pl.index), fill=(0, 0, 0))
    # side view: radius (0..R) against z (0..max(height, 1))
    y0 = top_h + 30
    zs = (side_h - 10) / max(H, 1.0)
    rs = (size - 40) / R
    d.rectangle([20 + r0 * rs, y0, 20 + R * rs, y0 + side_h - 10], outline=(120, 110, 90), fill=(235, 225, 200))
    for pl in order:
        v = pl.mesh.vertices
        r = np.hypot(v[:, 0], v[:, 1])
        z = v[:, 2] - m.z0_mm
        col = _colour(pl.index)
        d.rectangle([20 + r.min() * rs, y0 + side_h - 10 - z.max() * zs, 20 + r.max() * rs,
                     y0 + side_h - 10 - z.min() * zs], outline=col, width=2)
    sm = result.summary()
    d.text((10, 8), f"{result.name} on {m.name}: {sm['parts']} parts, height {sm['height_mm']:.1f} mm "
                    f"(lower bound {sm['volume_lower_bound_mm']:.1f}), density {sm['density']:.3f}, "
                    f"gap {sm['gap_mm']:g} mm", fill=(0, 0, 0))
    d.text((10, top_h + 10), "side view: radius (x) vs z (y)" +
           (f"; did not fit: {', '.join(result.unplaced)}"[:140] if result.unplaced else ""), fill=(0, 0, 0))
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    im.save(p)
    return p
