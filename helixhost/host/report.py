"""What a print made: printed vs sliced revolutions, the printed volume against the model, a picture.

Inputs are the record folders the host and the simulated driver write (same format):
``sliced/rev_NNNNN.png`` (what the host sent) and ``printed/rev_NNNNN.png`` (what the driver fired):
x = line k, y = 0 at the outermost nozzle (row N-1-j), mode "L", level 0 white, max level black.

- :func:`compare_revolutions` -> per revolution: identical pixel for pixel, or why not;
- :func:`fired_drops` -> (nozzle, absolute line) of every fired drop; :func:`drop_xyz` -> their positions;
  :func:`compare_and_fired` -> both of the above, each picture decoded once;
- :func:`drop_positions` -> float64 (D, 3) machine coordinates (mm) of every fired drop;
- :func:`volume_iou` -> IoU of the printed volume against the model, both sides by the same rule on the
  same sub-sample points (a point is printed when it lies in a fired drop's cell, model when inside the mesh);
- :func:`render_drops` -> an oblique 3-D picture of the printed result (PNG bytes).
"""
from __future__ import annotations

import io
import math
import re
from pathlib import Path

import numpy as np
from PIL import Image

from ..geometry.machine import Machine

_REV = re.compile(r"^rev_(\d{5,})\.png$")


class ReportError(ValueError):
    """A record folder is missing or inconsistent; the message names the file."""


def revolution_files(folder: Path) -> dict[int, Path]:
    """{n: path} of ``rev_NNNNN.png`` in ``folder`` (empty if the folder does not exist)."""
    folder = Path(folder)
    if not folder.is_dir():
        return {}
    out = {}
    for p in folder.iterdir():
        m = _REV.match(p.name)
        if m:
            out[int(m.group(1))] = p
    return dict(sorted(out.items()))


def compare_revolutions(sliced_dir: Path, printed_dir: Path) -> dict:
    """Every sliced revolution against the printed one, pixel for pixel.

    Returns ``{"identical": bool, "revolutions": int, "differing": [n...], "missing": [n...],
    "extra": [n...], "pixels_differing": int}``."""
    s, p = revolution_files(sliced_dir), revolution_files(printed_dir)
    differing, missing, px = [], [], 0
    for n, sp in s.items():
        if n not in p:
            missing.append(n)
            continue
        a, b = np.asarray(Image.open(sp)), np.asarray(Image.open(p[n]))
        if a.shape != b.shape:
            differing.append(n)
            px += max(a.size, b.size)
        elif not np.array_equal(a, b):
            differing.append(n)
            px += int(np.count_nonzero(a != b))
    extra = sorted(set(p) - set(s))
    return {"identical": bool(s) and not differing and not missing and not extra, "revolutions": len(s),
            "differing": differing, "missing": missing, "extra": extra, "pixels_differing": px}


def _png(path: Path) -> np.ndarray:
    """The pixels of a record picture: the record writer's own form (8-bit grey, one IDAT, rows unfiltered:
    helixhost.wire.recpng) straight from zlib, anything else through PIL."""
    import struct
    import zlib
    data = Path(path).read_bytes()
    if data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR":
        w, h, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", data[16:29])
        idat, i = [], 8
        while i + 8 <= len(data):
            n, kind = struct.unpack(">I4s", data[i:i + 8])
            if kind == b"IDAT":
                idat.append(data[i + 8:i + 8 + n])
            i += 12 + n
        if (depth, colour, interlace) == (8, 0, 0) and len(idat) == 1:
            try:
                raw = np.frombuffer(zlib.decompress(idat[0]), dtype=np.uint8)
            except zlib.error:
                raw = None
            if raw is not None and raw.size == h * (w + 1):
                raw = raw.reshape(h, w + 1)
                if not raw[:, 0].any():          # every row unfiltered: the bytes are the pixels
                    return raw[:, 1:]
    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im)


def _fired_at(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row, column) of every pixel below 255 (a fired drop), row by row: ``np.nonzero(img < 255)``, ~5x faster
    on a revolution's picture (one flat pass, then the division)."""
    return np.divmod(np.flatnonzero((img != 255).ravel()), img.shape[1])


def _png_pixel_chunks(path: Path) -> bytes | None:
    """The chunks of a PNG file that fix its pixels (IHDR, PLTE, IDAT; not text or time), or None when it is
    not a PNG. Two files with the same are the same picture, pixel for pixel, without decoding either."""
    import struct
    data = Path(path).read_bytes()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    out, i = [], 8
    while i + 8 <= len(data):
        n, kind = struct.unpack(">I4s", data[i:i + 8])
        if kind in (b"IHDR", b"PLTE", b"IDAT"):
            out.append(kind + data[i + 8:i + 8 + n])
        i += 12 + n
    return b"".join(out)


def compare_and_fired(sliced_dir: Path, printed_dir: Path, machine: Machine, threads: int = 2) -> tuple[dict, tuple]:
    """:func:`compare_revolutions` and :func:`fired_drops` of the printed folder in one pass, ``threads``
    pictures at a time: each printed picture decoded once; a sliced one only when its compressed pixel data
    differs from the printed one's (the host and the simulator write them with the same encoder and settings,
    so the same pixels give the same bytes; other bytes are compared pixel for pixel). Returns (the
    comparison, (nozzle j, absolute line t) of every fired drop), both equal to what the two functions answer."""
    from concurrent.futures import ThreadPoolExecutor
    m = machine
    L, N = m.lines_per_rev, m.num_nozzles
    s, p = revolution_files(sliced_dir), revolution_files(printed_dir)

    def one(n):
        b = _png(p[n])
        if b.shape != (N, L):
            raise ReportError(f"{p[n]}: image is {b.shape[1]} x {b.shape[0]} pixels, the machine "
                              f"{m.name} makes {L} lines x {N} nozzles; was it printed on another machine?")
        y, k = _fired_at(b)
        if n not in s:
            return None, (N - 1 - y, n * L + k)
        same = _png_pixel_chunks(s[n])
        if same is not None and same == _png_pixel_chunks(p[n]):
            return 0, (N - 1 - y, n * L + k)
        a = _png(s[n])
        if a.shape != b.shape:
            return max(a.size, b.size), (N - 1 - y, n * L + k)
        return int(np.count_nonzero(a != b)), (N - 1 - y, n * L + k)
    with ThreadPoolExecutor(max(1, int(threads))) as ex:
        res = dict(zip(p, ex.map(one, p)))
    differing = [n for n in s if n in res and res[n][0]]
    missing = [n for n in s if n not in p]
    extra = sorted(set(p) - set(s))
    cmp = {"identical": bool(s) and not differing and not missing and not extra, "revolutions": len(s),
           "differing": differing, "missing": missing, "extra": extra,
           "pixels_differing": sum(res[n][0] for n in differing)}
    if not res:
        return cmp, (np.zeros(0, np.int64), np.zeros(0, np.int64))
    return cmp, (np.concatenate([r[1][0] for r in res.values()]).astype(np.int64),
                 np.concatenate([r[1][1] for r in res.values()]).astype(np.int64))


def fired_drops(printed_dir: Path, machine: Machine) -> tuple[np.ndarray, np.ndarray]:
    """(nozzle j int64 (D,), absolute line t = n*L + k int64 (D,)) of every drop in ``printed_dir``."""
    m = machine
    L, N = m.lines_per_rev, m.num_nozzles
    js, ts = [], []
    for n, path in revolution_files(printed_dir).items():
        img = np.asarray(Image.open(path))
        if img.shape != (N, L):
            raise ReportError(f"{path}: image is {img.shape[1]} x {img.shape[0]} pixels, the machine "
                              f"{m.name} makes {L} lines x {N} nozzles; was it printed on another machine?")
        y, k = _fired_at(img)
        js.append(N - 1 - y)
        ts.append(n * L + k)
    if not js:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(js).astype(np.int64), np.concatenate(ts).astype(np.int64)


def drop_xyz(fired: tuple[np.ndarray, np.ndarray], machine: Machine) -> np.ndarray:
    """Machine coordinates float64 (D, 3) in mm of drops given as (nozzle j, absolute line t)."""
    m = machine
    j, t = (np.asarray(a, dtype=np.int64) for a in fired)
    L = m.lines_per_rev
    n, k = np.divmod(t, L)
    ang = m.phi0_rad + 2 * np.pi * k / L + m.nozzle_phase_rad[j]
    r = m.nozzle_radius_mm[j]
    z = m.z0_mm + (n + k / L) * m.layer_mm + m.nozzle_dz_mm[j]
    return np.column_stack([r * np.cos(ang), r * np.sin(ang), z]) if len(j) else np.zeros((0, 3))


def drop_positions(printed_dir: Path, machine: Machine) -> np.ndarray:
    """Machine coordinates float64 (D, 3) in mm of every drop in ``printed_dir`` (by the geometry
    contract: nozzle j at line k of revolution n fires at radius r_j, angle phi0 + 2*pi*k/L + phase_j,
    height z0 + (n + k/L)*s + dz_j)."""
    return drop_xyz(fired_drops(printed_dir, machine), machine)


def firing_rate(machine: Machine) -> np.ndarray:
    """float64 (N,): the fraction of lines nozzle j fires inside a solid region (the datapath's drop schedule,
    :class:`helixhost.datapath.FiringPlanner` tile; 0 for a disabled nozzle)."""
    from ..datapath import planner_for
    return (np.asarray(planner_for(machine).tile) > 0).mean(axis=0)


IOU_METHOD = (
    "Both sides by the same rule on the same points: every voxel ({vx:g} x {vx:g} x {vz:g} mm) has {sub}x{sub}x{sub} "
    "sub-sample points (centres of its {sub}^3 sub-cells). A point is 'model' when it is inside the mesh (ray "
    "parity); it is 'printed' when it lies in the cell of a fired drop. The cell of nozzle j's drop at absolute "
    "line t is its share of the helix: radius r_j +- pitch_j/2, height +- layer/2 (layer {layer:g} mm) about the helix "
    "turn through the point, and along the arc +- half the nozzle's mean drop spacing, 0.5/rate_j lines (rate_j = "
    "fraction of lines nozzle j fires inside a solid region, from the datapath's schedule; arc cell {arc_lo:.3f}.."
    "{arc_hi:.3f} mm). A voxel is model (printed) when at least half of its points are. iou = |printed & model| / "
    "|printed | model| over voxels. iou_any_drop_vs_centre is the earlier, lopsided criterion (printed = any drop "
    "in the voxel, model = voxel centre inside), kept for comparison.")


def _covered(points: np.ndarray, machine: Machine, keys: np.ndarray, T: int, half_lines: np.ndarray) -> np.ndarray:
    """bool (P,): the point lies in the cell of a fired drop (``keys`` = sorted ``j * T + t`` of the drops,
    every t < T; ``half_lines`` (N,) = the cell's half length along the arc, in lines)."""
    m = machine
    L = m.lines_per_rev
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    r = np.hypot(x, y)
    theta = np.arctan2(y, x)
    radius = np.asarray(m.nozzle_radius_mm, dtype=np.float64)
    heads = np.asarray(m.nozzle_head)
    out = np.zeros(len(points), dtype=bool)
    for h in np.unique(heads):
        idx = np.flatnonzero(heads == h)
        idx = idx[np.argsort(radius[idx])]
        rad = radius[idx]
        pitch = float(m.heads[int(h)].pitch_mm)
        pos = np.clip(np.searchsorted(rad, r), 1, len(rad) - 1) if len(rad) > 1 else np.zeros(len(r), np.int64)
        near = pos - (np.abs(r - rad[pos - 1]) <= np.abs(r - rad[pos])) if len(rad) > 1 else pos
        j = idx[near]
        ok = np.abs(r - radius[j]) <= pitch / 2
        if not ok.any():
            continue
        sel = np.flatnonzero(ok)
        j = j[sel]
        frac = np.mod((theta[sel] - m.phi0_rad - m.nozzle_phase_rad[j]) / (2 * np.pi), 1.0)
        u0 = frac * L
        turn = np.rint((z[sel] - m.z0_mm - m.nozzle_dz_mm[j]) / m.layer_mm - frac)
        u = u0 + turn * L                              # the point's position on nozzle j's helix, in lines
        hw = half_lines[j]
        lo = np.ceil(u - hw).astype(np.int64)
        hi = np.floor(u + hw).astype(np.int64)
        good = (hw > 0) & (hi >= lo) & (hi >= 0) & (lo < T)
        lo, hi = np.clip(lo, 0, T - 1), np.clip(hi, 0, T - 1)
        a = np.searchsorted(keys, j * T + lo, side="left")
        b = np.searchsorted(keys, j * T + hi, side="right")
        out[sel[good & (b > a)]] = True
    return out


def volume_iou(fired, mesh, machine: Machine, voxel_mm: float = 0.5, voxel_z_mm: float | None = None,
               sub: int = 3, drops: np.ndarray | None = None) -> dict:
    """IoU of the printed volume against the model on a voxel grid, both sides by the same rule.

    ``fired`` = (nozzle j, absolute line t) of every fired drop (:func:`fired_drops`). Voxels are
    ``voxel_mm`` x ``voxel_mm`` x ``voxel_z_mm`` (default ``voxel_mm``; it must not be thinner than the layer
    pitch, or a solid print would leave whole voxels between two turns of the helix). Each voxel has
    ``sub``^3 sub-sample points, the same for both sides: a point is *model* when it is inside the mesh, and
    *printed* when it lies in a fired drop's cell, the part of the helix the drop stands for: radius
    ``r_j +- pitch/2``, ``+- layer/2`` in height about the helix turn through the point, and along the arc
    ``+- 0.5 / rate_j`` lines, half the nozzle's mean spacing between drops in a solid region
    (:func:`firing_rate`, the datapath's schedule). A perfect print covers (almost) every point inside the
    model, so the figure measures the print, not the criterion. A voxel is model (printed) when at least
    half of its points are. ``iou`` = |printed & model| / |printed | model|.

    ``iou_any_drop_vs_centre`` (and ``any_drop_vs_centre``) keep the earlier, lopsided figure for comparison:
    printed = a voxel holds at least one drop, model = its centre is inside the mesh.

    ``drops``: :func:`drop_xyz` of ``fired`` where the caller has it already (the demo draws them too).

    Returns {iou, method, voxel_mm, voxel_z_mm, subsamples, printed_voxels, model_voxels, intersection,
    union, drop_cell_mm, iou_any_drop_vs_centre, any_drop_vs_centre}."""
    m = machine
    vx = float(voxel_mm)
    vz = vx if voxel_z_mm is None else float(voxel_z_mm)
    if vx <= 0:
        raise ReportError(f"voxel size must be > 0 mm, got {voxel_mm}")
    if vz < m.layer_mm - 1e-9:
        raise ReportError(f"voxel z size {vz:g} mm is thinner than the layer pitch {m.layer_mm:g} mm of "
                          f"{m.name}: a voxel could fall between two turns of the helix; use voxel_z_mm >= "
                          f"{m.layer_mm:g}")
    sub = int(sub)
    if sub < 1:
        raise ReportError(f"sub-samples per voxel axis must be >= 1, got {sub}")
    j, t = (np.asarray(a, dtype=np.int64).ravel() for a in fired)
    if j.shape != t.shape:
        raise ReportError(f"fired drops: {len(j)} nozzles but {len(t)} lines")
    drops = drop_xyz((j, t), m) if drops is None else np.asarray(drops, dtype=np.float64)
    if len(drops) != len(j):
        raise ReportError(f"drops: {len(drops)} positions for {len(j)} fired drops")
    step = np.array([vx, vx, vz])
    lo = np.floor(np.minimum(mesh.bounds[0], drops.min(axis=0) if len(drops) else mesh.bounds[0]) / step) - 1
    hi = np.ceil(np.maximum(mesh.bounds[1], drops.max(axis=0) if len(drops) else mesh.bounds[1]) / step) + 1
    lo = lo.astype(np.int64)
    shape = (hi.astype(np.int64) - lo + 1)
    nx, ny, nz = (int(v) for v in shape)

    # the earlier figure: any drop in the voxel vs the voxel's centre inside
    any_drop = np.zeros((nx, ny, nz), dtype=bool)
    if len(drops):
        idx = np.floor(drops / step).astype(np.int64) - lo
        any_drop[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    centre = inside_voxels(mesh, lo, shape, vx, vz)
    a_int = int(np.count_nonzero(any_drop & centre))
    a_uni = int(np.count_nonzero(any_drop | centre))

    # model: share of the sub-sample points inside the mesh
    fine = inside_voxels(mesh, lo * sub, shape * sub, vx / sub, vz / sub)
    need = (sub ** 3 + 1) // 2                                 # "at least half" of the points
    model_n = fine.reshape(nx, sub, ny, sub, nz, sub).sum(axis=(1, 3, 5))
    model = model_n >= need

    # printed: share of the same points inside a fired drop's cell
    rate = firing_rate(m)
    half_lines = np.where(rate > 0, 0.5 / np.maximum(rate, 1e-12), 0.0)
    arc = 2 * np.pi * np.asarray(m.nozzle_radius_mm) / m.lines_per_rev * 2 * half_lines
    live = rate > 0
    printed = np.zeros((nx, ny, nz), dtype=bool)
    if len(j):
        T = int(t.max()) + 1
        keys = np.sort(j * T + t)
        # only voxels a cell can reach hold printed points: those with a drop, dilated by the cell's size
        pitch_max = max(float(h.pitch_mm) for h in m.heads)
        ext_xy = pitch_max / 2 + float(arc[live].max() if live.any() else 0) / 2
        ext_z = m.layer_mm / 2 + float(np.ptp(m.nozzle_dz_mm)) + m.layer_mm
        dxy, dz = int(math.ceil(ext_xy / vx)), int(math.ceil(ext_z / vz))
        cand = np.zeros_like(any_drop)
        src = np.argwhere(any_drop)
        for ox in range(-dxy, dxy + 1):
            for oy in range(-dxy, dxy + 1):
                for oz in range(-dz, dz + 1):
                    q = src + (ox, oy, oz)
                    q = q[((q >= 0) & (q < shape)).all(axis=1)]
                    cand[q[:, 0], q[:, 1], q[:, 2]] = True
        vox = np.argwhere(cand)
        offs = (np.stack(np.meshgrid(*[np.arange(sub)] * 3, indexing="ij"), -1).reshape(-1, 3) + 0.5) / sub
        for c0 in range(0, len(vox), 20000):
            v = vox[c0:c0 + 20000]
            pts = ((v[:, None, :] + lo + offs[None, :, :]) * step).reshape(-1, 3)
            cov = _covered(pts, m, keys, T, half_lines).reshape(len(v), -1).sum(axis=1)
            hit = v[cov >= need]
            printed[hit[:, 0], hit[:, 1], hit[:, 2]] = True
    inter = int(np.count_nonzero(printed & model))
    union = int(np.count_nonzero(printed | model))
    cell = {"radial": round(float(min(h.pitch_mm for h in m.heads)), 4),
            "arc_min": round(float(arc[live].min()), 4) if live.any() else None,
            "arc_max": round(float(arc[live].max()), 4) if live.any() else None,
            "layer": float(m.layer_mm)}
    return {"iou": round(inter / union, 4) if union else 0.0,
            "method": IOU_METHOD.format(vx=vx, vz=vz, sub=sub, layer=m.layer_mm, arc_lo=cell["arc_min"] or 0,
                                        arc_hi=cell["arc_max"] or 0),
            "voxel_mm": vx, "voxel_z_mm": vz, "subsamples": sub ** 3,
            "printed_voxels": int(printed.sum()), "model_voxels": int(model.sum()), "intersection": inter,
            "union": union, "drop_cell_mm": cell, "inside_backend": ray_backend(),
            "iou_any_drop_vs_centre": round(a_int / a_uni, 4) if a_uni else 0.0,
            "any_drop_vs_centre": {"printed_voxels": int(any_drop.sum()), "model_voxels": int(centre.sum()),
                                   "intersection": a_int}}


def ray_backend() -> str:
    """The ray backend :func:`inside_voxels` uses here: ``"embree"`` (``embreex``, a declared dependency where
    it has wheels: x86-64) or ``"rtree"`` (trimesh's ``ray_triangle``, candidate triangles from an ``rtree``
    index; declared everywhere).  Both gave the same answer at every point of ``bench/bench_inside.py``;
    embree is ~20x faster on the demo's grid.  Raises :class:`ReportError` when neither imports."""
    try:
        from trimesh.ray import ray_pyembree  # noqa: F401
        import embreex  # noqa: F401
        return "embree"
    except ImportError:
        pass
    try:
        import rtree  # noqa: F401
        return "rtree"
    except ImportError as e:
        raise ReportError(f"the report's inside-the-model test (trimesh ray queries) has no backend: neither "
                          f"embreex nor rtree imports here ({e}); helixhost declares them as dependencies, so "
                          f"reinstall it (python3 -m pip install -e .) or install rtree "
                          f"(python3 -m pip install rtree)") from e


def ray_intersector(mesh, backend: str | None = None):
    """A trimesh ray intersector for ``mesh`` on ``backend`` ("embree" or "rtree"; default
    :func:`ray_backend`), chosen explicitly (not whatever the mesh happened to be built with), so that a
    missing backend is a clear :class:`ReportError`."""
    backend = backend or ray_backend()
    if backend not in ("embree", "rtree"):
        raise ReportError(f"ray backend {backend!r} is not one of 'embree', 'rtree'")
    if backend == "embree":
        from trimesh.ray.ray_pyembree import RayMeshIntersector
    else:
        from trimesh.ray.ray_triangle import RayMeshIntersector
    return RayMeshIntersector(mesh)


def inside_voxels(mesh, lo: np.ndarray, shape, voxel_mm: float, voxel_z_mm: float | None = None,
                  backend: str | None = None) -> np.ndarray:
    """bool (shape) grid: voxel (i, j, k) (centre ``(lo + (i, j, k) + 0.5) * (voxel_mm, voxel_mm, voxel_z_mm)``,
    ``voxel_z_mm`` defaults to ``voxel_mm``) inside ``mesh``.

    What ``mesh.contains`` answers for every centre, computed with one ray per (x, y) column along +z
    (trimesh's ray intersector on ``backend``, see :func:`ray_intersector`) and the parity of the crossings below each centre: ~shape[2] times
    fewer rays than asking ``contains`` point by point."""
    nx, ny, nz = (int(v) for v in shape)
    out = np.zeros((nx, ny, nz), dtype=bool)
    ci, cj = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    cx = (ci.ravel() + lo[0] + 0.5) * voxel_mm
    cy = (cj.ravel() + lo[1] + 0.5) * voxel_mm
    inb = (cx >= mesh.bounds[0][0]) & (cx <= mesh.bounds[1][0]) & (cy >= mesh.bounds[0][1]) & \
        (cy <= mesh.bounds[1][1])
    cols = np.flatnonzero(inb)
    if not len(cols):
        return out
    vz = voxel_mm if voxel_z_mm is None else voxel_z_mm
    z0 = float(mesh.bounds[0][2]) - 1.0
    origins = np.column_stack([cx[cols], cy[cols], np.full(len(cols), z0)])
    dirs = np.tile([0.0, 0.0, 1.0], (len(cols), 1))
    locs, ray_idx, _ = ray_intersector(mesh, backend).intersects_location(origins, dirs, multiple_hits=True)
    if not len(locs):
        return out
    # each crossing toggles inside/outside for every centre above it
    first_above = np.ceil(locs[:, 2] / vz - lo[2] - 0.5).astype(np.int64)
    first_above = np.clip(first_above, 0, nz)
    toggles = np.zeros((len(cols), nz + 1), dtype=np.int32)
    np.add.at(toggles, (ray_idx, first_above), 1)
    parity = (np.cumsum(toggles[:, :nz], axis=1) & 1).astype(bool)
    flat = out.reshape(nx * ny, nz)
    flat[cols] = parity
    return out


def render_drops(drops: np.ndarray, size: tuple[int, int] = (900, 640), voxel_mm: float = 0.25,
                 azimuth_deg: float = -55.0, elevation_deg: float = 35.0, title: str | None = None) -> bytes:
    """Oblique 3-D picture (PNG bytes) of the printed drops: voxels of ``voxel_mm`` that got a drop,
    seen from ``azimuth``/``elevation``, depth-sorted, shaded by height and by facing depth."""
    W, H = size
    img = np.full((H, W, 3), 250, dtype=np.uint8)
    if len(drops):
        q = np.floor(drops / voxel_mm).astype(np.int64)
        q -= q.min(axis=0)
        dims = q.max(axis=0) + 1
        lin = np.unique((q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2])
        v = np.column_stack([lin // (dims[1] * dims[2]), (lin // dims[2]) % dims[1], lin % dims[2]])
        p = (v + 0.5) * voxel_mm
        c = p - p.mean(axis=0)
        az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
        x1 = c[:, 0] * math.cos(az) - c[:, 1] * math.sin(az)
        y1 = c[:, 0] * math.sin(az) + c[:, 1] * math.cos(az)
        sx = x1
        sy = -(c[:, 2] * math.cos(el) - y1 * math.sin(el))      # screen y down
        depth = y1 * math.cos(el) + c[:, 2] * math.sin(el)      # larger = nearer the viewer
        span = max(np.ptp(sx), np.ptp(sy), 1e-6)
        scale = 0.9 * min(W, H) / span
        px = ((sx - sx.mean()) * scale + W / 2).astype(np.int64)
        py = ((sy - sy.mean()) * scale + H / 2).astype(np.int64)
        dot = max(1, int(math.ceil(voxel_mm * scale)))
        order = np.argsort(depth)                                # far first; near overwrite
        zf = (p[:, 2] - p[:, 2].min()) / max(np.ptp(p[:, 2]), 1e-6)
        df = (depth - depth.min()) / max(np.ptp(depth), 1e-6)
        shade = 0.45 + 0.55 * df
        col = np.column_stack([60 + 150 * zf, 90 + 60 * (1 - zf), 200 - 120 * zf]) * shade[:, None]
        col = np.clip(col, 0, 255).astype(np.uint8)
        for dy in range(dot):
            for dx in range(dot):
                xx, yy = px[order] + dx, py[order] + dy
                ok = (xx >= 0) & (xx < W) & (yy >= 0) & (yy < H)
                img[yy[ok], xx[ok]] = col[order][ok]
    im = Image.fromarray(img, "RGB")
    if title:
        from PIL import ImageDraw
        ImageDraw.Draw(im).text((10, 10), title, fill=(20, 20, 20))
    buf = io.BytesIO()
    im.save(buf, format="PNG")
    return buf.getvalue()
