"""What a print made: printed vs sliced revolutions, the printed volume against the model, a picture.

Inputs are the record folders the host and the simulated driver write (same format):
``sliced/rev_NNNNN.png`` (what the host sent) and ``printed/rev_NNNNN.png`` (what the driver fired):
x = line k, y = 0 at the outermost nozzle (row N-1-j), mode "L", level 0 white, max level black.

- :func:`compare_revolutions` -> per revolution: identical pixel for pixel, or why not;
- :func:`drop_positions` -> float64 (D, 3) machine coordinates (mm) of every fired drop;
- :func:`volume_iou` -> IoU of voxels that received a drop against voxels inside the model;
- :func:`render_drops` -> an oblique 3-D picture of the printed result (PNG bytes).
"""
from __future__ import annotations

import io
import math
import re
from pathlib import Path

import numpy as np
from PIL import Image

from .machine import Machine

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


def drop_positions(printed_dir: Path, machine: Machine) -> np.ndarray:
    """Machine coordinates float64 (D, 3) in mm of every drop in ``printed_dir`` (by the geometry
    contract: nozzle j at line k of revolution n fires at radius r_j, angle phi0 + 2*pi*k/L + phase_j,
    height z0 + (n + k/L)*s + dz_j)."""
    m = machine
    L, N = m.lines_per_rev, m.num_nozzles
    out = []
    for n, path in revolution_files(printed_dir).items():
        img = np.asarray(Image.open(path))
        if img.shape != (N, L):
            raise ReportError(f"{path}: image is {img.shape[1]} x {img.shape[0]} pixels, the machine "
                              f"{m.name} makes {L} lines x {N} nozzles; was it printed on another machine?")
        y, k = np.nonzero(img < 255)
        j = N - 1 - y
        ang = m.phi0_rad + 2 * np.pi * k / L + m.nozzle_phase_rad[j]
        r = m.nozzle_radius_mm[j]
        z = m.z0_mm + (n + k / L) * m.layer_mm + m.nozzle_dz_mm[j]
        out.append(np.column_stack([r * np.cos(ang), r * np.sin(ang), z]))
    return np.concatenate(out) if out else np.zeros((0, 3))


def volume_iou(drops: np.ndarray, mesh, voxel_mm: float = 0.5) -> dict:
    """IoU of the printed volume against the model on a voxel grid of ``voxel_mm``.

    Printed: voxels holding at least one drop.  Model: voxels whose centre is inside the mesh
    (:func:`inside_voxels`, the answer of ``mesh.contains``, by column rays).
    Returns {iou, voxel_mm, printed_voxels, model_voxels, intersection}."""
    if voxel_mm <= 0:
        raise ReportError(f"voxel size must be > 0 mm, got {voxel_mm}")
    lo = np.floor(np.minimum(mesh.bounds[0], drops.min(axis=0) if len(drops) else mesh.bounds[0]) / voxel_mm)
    hi = np.ceil(np.maximum(mesh.bounds[1], drops.max(axis=0) if len(drops) else mesh.bounds[1]) / voxel_mm)
    shape = (hi - lo + 1).astype(np.int64)
    printed = np.zeros(shape, dtype=bool)
    if len(drops):
        idx = np.floor(drops / voxel_mm).astype(np.int64) - lo.astype(np.int64)
        printed[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    model = inside_voxels(mesh, lo.astype(np.int64), shape, voxel_mm)
    inter = int(np.count_nonzero(printed & model))
    union = int(np.count_nonzero(printed | model))
    return {"iou": round(inter / union, 4) if union else 0.0, "voxel_mm": voxel_mm,
            "printed_voxels": int(printed.sum()), "model_voxels": int(model.sum()), "intersection": inter}


def inside_voxels(mesh, lo: np.ndarray, shape, voxel_mm: float) -> np.ndarray:
    """bool (shape) grid: voxel (i, j, k) (centre ``(lo + (i, j, k) + 0.5) * voxel_mm``) inside ``mesh``.

    What ``mesh.contains`` answers for every centre, computed with one ray per (x, y) column along +z
    (trimesh's ray intersector) and the parity of the crossings below each centre: ~shape[2] times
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
    z0 = float(mesh.bounds[0][2]) - 1.0
    origins = np.column_stack([cx[cols], cy[cols], np.full(len(cols), z0)])
    dirs = np.tile([0.0, 0.0, 1.0], (len(cols), 1))
    locs, ray_idx, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=True)
    if not len(locs):
        return out
    # each crossing toggles inside/outside for every centre above it
    first_above = np.ceil(locs[:, 2] / voxel_mm - lo[2] - 0.5).astype(np.int64)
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
