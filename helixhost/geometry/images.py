"""Flattened revolution images, projection disks and the pre-print preview.

Flattened image of revolution n (the paper's Fig. 17-18: x = R*theta, y = R - r):
pixel x = line k (0..L-1), pixel y = N-1-j so that y = 0 is the outermost nozzle,
black = binder.  Arrays in: coverage ``cov`` bool (L, N) as ``HelixSlicer.coverage(n)``
returns it; drop levels uint8 (L, N) as ``helixhost.datapath.firing`` returns them.

The projection disk is the same revolution seen from above in cartesian pixels
(+x right, +y up, machine axis at the centre).
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

WHITE, BLACK = 255, 0
EDGE_GREY = 200          # the annulus edges in disk images


def _check_2d(a, name: str) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 2 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"{name} must be a 2-D array of shape (L lines, N nozzles), got shape {a.shape}")
    return a


def coverage_image(cov) -> Image.Image:
    """Flattened 1-bit image of one revolution: cov bool (L, N) -> PIL mode "1", size (L, N).

    Pixel (x=k, y=N-1-j) is black where ``cov[k, j]`` (binder), white elsewhere.
    """
    cov = _check_2d(cov, "coverage")
    if cov.dtype != bool:
        raise ValueError(f"coverage must be a bool array (True = binder), got dtype {cov.dtype}; "
                         f"for drop levels use levels_image()")
    L, N = cov.shape
    # Pack each line (contiguous in cov) as one row of an (N wide, L high) 1-bit picture, then let
    # PIL turn it 90 degrees counter-clockwise: source (x=j, y=k) -> (x=k, y=N-1-j).  Blocks of
    # lines keep memory small (helix-ref: L*N = 270 M samples); True = white in mode "1".
    packed = np.empty((L, (N + 7) // 8), np.uint8)      # MSB first, as PIL expects
    B = 4096
    for k0 in range(0, L, B):
        packed[k0:k0 + B] = np.packbits(np.logical_not(cov[k0:k0 + B]), axis=1)
    src = Image.frombytes("1", (N, L), packed.tobytes())
    return src.transpose(Image.Transpose.ROTATE_90)


def levels_image(levels, bits_per_pixel: int) -> Image.Image:
    """Flattened greyscale image of drop levels: uint8 (L, N) -> PIL mode "L", size (L, N).

    Level 0 = white (255), the largest level 2**bpp - 1 = black (0), linear greys between.
    """
    levels = _check_2d(levels, "levels")
    if bits_per_pixel not in (1, 2, 4, 8):
        raise ValueError(f"bits_per_pixel must be 1, 2, 4 or 8, got {bits_per_pixel!r}")
    top = (1 << bits_per_pixel) - 1
    if levels.size and (levels.min() < 0 or levels.max() > top):
        raise ValueError(f"drop levels must be 0..{top} for {bits_per_pixel} bits per pixel, "
                         f"got {int(levels.min())}..{int(levels.max())}")
    lv = levels.astype(np.int32)
    grey = (255 - (lv * 255 + top // 2) // top).astype(np.uint8)     # (L, N)
    return Image.fromarray(np.ascontiguousarray(grey.T[::-1]), mode="L")


def _nearest_nozzle(machine, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For radii r (any shape): (index of the nearest nozzle, True where within half a pitch of it)."""
    rad = np.asarray(machine.nozzle_radius_mm, dtype=np.float64)
    order = np.argsort(rad, kind="stable")
    rs = rad[order]
    pos = np.clip(np.searchsorted(rs, r), 1, len(rs) - 1) if len(rs) > 1 else np.zeros(r.shape, int)
    if len(rs) > 1:
        lo, hi = rs[pos - 1], rs[pos]
        pos = np.where(np.abs(r - lo) <= np.abs(hi - r), pos - 1, pos)
    j = order[pos]
    pitch = min(h.pitch_mm for h in machine.heads)
    ok = np.abs(rad[j] - r) <= 0.5 * pitch + 1e-9
    return j, ok


_MAP_CACHE: dict = {}


def _disk_map(machine, size: int, supersample: int):
    """Inverse polar mapping of a disk picture, cached per machine geometry and size.

    Returns (k, j, ok, edge), each (S, S) with S = size*supersample: the line and nozzle sampled
    by each output sample, whether that radius is printed at all, and the annulus edge mask.
    """
    key = (machine.name, machine.lines_per_rev, machine.phi0_rad, machine.nozzle_radius_mm.tobytes(),
           machine.nozzle_phase_rad.tobytes(), size, supersample)
    hit = _MAP_CACHE.get(key)
    if hit is not None:
        return hit
    L = machine.lines_per_rev
    S = size * supersample
    R = machine.r_max_mm * 1.03
    c = (np.arange(S) + 0.5) / S * 2 * R - R                   # sample centres, mm
    x = c[None, :]
    y = -c[:, None]                                            # row 0 is the top (+y)
    r = np.hypot(x, y)                                         # (S, S)
    th = np.arctan2(y, x)
    j, ok = _nearest_nozzle(machine, r)
    ph = np.asarray(machine.nozzle_phase_rad)[j]
    k = np.rint((th - machine.phi0_rad - ph) * (L / (2 * math.pi))).astype(np.int64) % L
    w = 2 * R / S * 1.5 * supersample                          # faint annulus edges, ~1.5 px wide
    edge = (np.abs(r - machine.r_min_mm) < w) | (np.abs(r - machine.r_max_mm) < w)
    k = k.astype(np.int32)
    j = j.astype(np.int32)
    if len(_MAP_CACHE) >= 4:
        _MAP_CACHE.pop(next(iter(_MAP_CACHE)))
    _MAP_CACHE[key] = (k, j, ok, edge)
    return k, j, ok, edge


def disk_array(values, machine, size: int = 1024, supersample: int = 2) -> np.ndarray:
    """Projection disk as a grey uint8 (size, size) array (row 0 = +y top, column 0 = -x).

    ``values``: bool coverage (L, N) or drop levels (L, N).  Inverse mapping, vectorised:
    each output sample (x, y) -> (r, theta) -> nozzle j (nearest radius) and line
    k = round((theta - phi0 - phase_j) * L / 2pi) mod L; nearest sample.  Rendered at
    ``supersample`` x the size and box-downscaled, so thin features stay visible as grey.
    """
    values = _check_2d(values, "coverage")
    L, N = values.shape
    if L != machine.lines_per_rev or N != machine.num_nozzles:
        raise ValueError(f"array shape {values.shape} does not match machine {machine.name}: "
                         f"(L={machine.lines_per_rev}, N={machine.num_nozzles})")
    k, j, ok, edge = _disk_map(machine, int(size), int(supersample))
    v = values[k, j]                                           # gather first: never a float copy of (L, N)
    if values.dtype == bool:
        dark = v.astype(np.float32)
    else:
        top = max(int(machine.levels) - 1, 1)
        dark = np.clip(v.astype(np.float32) / top, 0, 1)
    img = np.where(ok, 1.0 - dark, 1.0)                        # 1 = white
    img = np.where(edge & (img > 0.99), EDGE_GREY / 255.0, img)
    img = img.reshape(size, supersample, size, supersample).mean(axis=(1, 3))
    return np.clip(np.rint(img * 255), 0, 255).astype(np.uint8)


def disk_image(cov_or_levels, machine, size: int = 1024) -> Image.Image:
    """Projection disk of one revolution in cartesian pixels, PIL mode "L", size x size.

    Axis at the centre, +x to the right, +y up; dark = binder; annulus edges drawn faintly.
    """
    return Image.fromarray(disk_array(cov_or_levels, machine, size), mode="L")


def revolution_paths(out_dir, n: int) -> tuple[Path, Path]:
    out = Path(out_dir)
    return out / f"rev_{n:05d}.png", out / f"rev_{n:05d}_disk.png"


def write_revolution(out_dir, n: int, cov, machine, disk_size: int = 1024) -> tuple[Path, Path]:
    """Write ``rev_NNNNN.png`` (flattened, 1-bit) and ``rev_NNNNN_disk.png`` for revolution n."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    flat, disk = revolution_paths(out, n)
    coverage_image(cov).save(flat, optimize=False)
    if disk_size:
        disk_image(cov, machine, disk_size).save(disk)
    return flat, disk


# ------------------------------------------------------------------------------------------
# preview
# ------------------------------------------------------------------------------------------
def subsample_runs(runs, N: int, lines: np.ndarray, nozzles: np.ndarray) -> np.ndarray:
    """Coverage on a sub-grid from CSR runs, without the dense (L, N) array.

    runs: (offsets (L+1,), start (R,), stop (R,)); lines: sorted int (a,) line indices;
    nozzles: sorted int (b,) nozzle indices.  Returns bool (a, b).
    """
    offsets, start, stop = (np.asarray(x, dtype=np.int64) for x in runs)
    counts = offsets[lines + 1] - offsets[lines]                # runs per chosen line
    row = np.repeat(np.arange(len(lines)), counts)
    idx = np.concatenate([np.arange(offsets[k], offsets[k + 1]) for k in lines]) if counts.sum() else \
        np.zeros(0, np.int64)
    lo = np.searchsorted(nozzles, start[idx], side="left")      # first chosen nozzle >= start
    hi = np.searchsorted(nozzles, stop[idx], side="left")       # first chosen nozzle >= stop
    diff = np.zeros((len(lines), len(nozzles) + 1), np.int32)
    np.add.at(diff, (row, lo), 1)
    np.add.at(diff, (row, hi), -1)
    return np.cumsum(diff[:, :-1], axis=1) > 0


def _revolution_samples(slicer, n: int, line_step: int, nozzle_step: int):
    """Covered samples of revolution n on a sub-grid: (k (m,), j (m,)) int arrays."""
    m = slicer.machine if hasattr(slicer, "machine") else None
    L, N = m.lines_per_rev, m.num_nozzles
    lines = np.arange(0, L, line_step)
    nozzles = np.arange(0, N, nozzle_step)
    if hasattr(slicer, "runs"):
        sub = subsample_runs(slicer.runs(n), N, lines, nozzles)
    else:
        sub = np.asarray(slicer.coverage(n))[np.ix_(lines, nozzles)]
    a, b = np.nonzero(sub)
    return lines[a], nozzles[b]


def _font(px: int):
    try:
        return ImageFont.load_default(size=px)
    except TypeError:                      # Pillow < 10.1
        return ImageFont.load_default()


def preview_image(slicer, revs=None, size=(1200, 900), max_revs: int = 40, name: str | None = None,
                  machine=None) -> Image.Image:
    """One overview picture to check before printing: the helical slices as a 3-D point cloud.

    Up to ``max_revs`` revolutions (evenly spread over ``revs`` or ``slicer.revolutions``) are
    sampled on a sub-grid of lines and nozzles; each covered sample is drawn at its real
    (r, angle, z) in an oblique view (azimuth -35 deg, elevation 28 deg), coloured by height
    and shaded by depth; the annulus at the bottom and top of the model and the arm axis are
    drawn for scale.  Labelled with model name, machine, revolutions and z range.
    Returns a PIL "RGB" image.
    """
    m = machine if machine is not None else slicer.machine
    W, H = int(size[0]), int(size[1])
    all_revs = list(revs if revs is not None else slicer.revolutions)
    if all_revs:
        pick = np.unique(np.linspace(0, len(all_revs) - 1, min(max_revs, len(all_revs))).round().astype(int))
        chosen = [all_revs[i] for i in pick]
    else:
        chosen = []
    L, N = m.lines_per_rev, m.num_nozzles
    line_step = max(1, L // 1440)
    nozzle_step = max(1, N // 300)
    pts, zs = [], []
    rad = np.asarray(m.nozzle_radius_mm)
    ph = np.asarray(m.nozzle_phase_rad)
    dz = np.asarray(m.nozzle_dz_mm)
    for n in chosen:
        k, j = _revolution_samples(slicer, n, line_step, nozzle_step)
        if len(k) == 0:
            continue
        ang = m.phi0_rad + 2 * math.pi * k / L + ph[j]
        z = m.z0_mm + (n + k / L) * m.layer_mm + dz[j]
        pts.append(np.column_stack([rad[j] * np.cos(ang), rad[j] * np.sin(ang), z]))
    P = np.vstack(pts) if pts else np.zeros((0, 3))
    if len(P):
        zlo, zhi = float(P[:, 2].min()), float(P[:, 2].max())
        lo, hi = P.min(axis=0), P.max(axis=0)
    else:
        zlo = zhi = m.z0_mm
        lo = np.array([m.r_min_mm, -1, m.z0_mm]); hi = lo + 1
    # view: look at the model's bounding box, oblique from the front-right and above
    az, el = math.radians(-35.0), math.radians(28.0)
    centre = 0.5 * (lo + hi)
    ca, sa, ce, se = math.cos(az), math.sin(az), math.cos(el), math.sin(el)

    def project(Q):
        d = Q - centre
        xr = d[:, 0] * ca - d[:, 1] * sa
        yr = d[:, 0] * sa + d[:, 1] * ca
        u = xr
        v = d[:, 2] * ce + yr * se            # screen up
        depth = yr * ce - d[:, 2] * se        # larger = farther
        return u, v, depth
    # annulus rings at bottom/top of the model, clipped to the model's angular sector view
    t = np.linspace(0, 2 * math.pi, 720)
    rings = []
    for zr in (zlo, zhi):
        for rr in (m.r_min_mm, m.r_max_mm):
            rings.append(np.column_stack([rr * np.cos(t), rr * np.sin(t), np.full_like(t, zr)]))
    u, v, depth = project(P) if len(P) else (np.zeros(0),) * 3
    # fit the model (not the whole annulus) into the frame, leaving room for the labels
    span_pts = np.vstack([P, np.array([[lo[0], lo[1], lo[2]], [hi[0], hi[1], hi[2]]])])
    su, sv, _ = project(span_pts)
    margin_top = 70
    sc = 0.9 * min(W / max(np.ptp(su), 1e-6), (H - margin_top) / max(np.ptp(sv), 1e-6))
    u0, v0 = 0.5 * (su.max() + su.min()), 0.5 * (sv.max() + sv.min())

    def to_px(uu, vv):
        return (W / 2 + (uu - u0) * sc), (margin_top + (H - margin_top) / 2 - (vv - v0) * sc)
    img = np.full((H, W, 3), 250, np.uint8)
    if len(P):
        px, py = to_px(u, v)
        px = np.rint(px).astype(np.int64)
        py = np.rint(py).astype(np.int64)
        inside = (px >= 0) & (px < W) & (py >= 0) & (py < H)
        f = (P[:, 2] - zlo) / max(zhi - zlo, 1e-9)              # 0 bottom .. 1 top
        # colour by height: deep blue -> teal -> orange; darker when farther
        c0, c1, c2 = np.array([30, 60, 160.]), np.array([20, 150, 140.]), np.array([230, 120, 30.])
        col = np.where(f[:, None] < 0.5, c0 + (c1 - c0) * (2 * f[:, None]), c1 + (c2 - c1) * (2 * f[:, None] - 1))
        dn = (depth - depth.min()) / max(np.ptp(depth), 1e-9)
        col = col * (1.0 - 0.45 * dn[:, None])
        order = np.argsort(-depth[inside], kind="stable")       # far first; near ones overwrite
        sel = np.nonzero(inside)[0][order]
        for ox, oy in ((0, 0), (1, 0), (0, 1), (1, 1)):         # 2x2 dots
            xx, yy = np.clip(px[sel] + ox, 0, W - 1), np.clip(py[sel] + oy, 0, H - 1)
            img[yy, xx] = col[sel].astype(np.uint8)
    im = Image.fromarray(img, "RGB")
    dr = ImageDraw.Draw(im)
    for ring in rings:
        ru, rv, _ = project(ring)
        rx, ry = to_px(ru, rv)
        dr.line(list(zip(rx.tolist(), ry.tolist())), fill=(175, 175, 175), width=1)
    ax = np.array([[0, 0, zlo], [0, 0, zhi]])
    au, av, _ = project(ax)
    axx, axy = to_px(au, av)
    dr.line(list(zip(axx.tolist(), axy.tolist())), fill=(120, 120, 120), width=2)
    title = name or getattr(slicer, "name", None) or "model"
    nrev = len(all_revs)
    rtxt = f"revolutions {all_revs[0]}..{all_revs[-1]} ({nrev}), {len(chosen)} shown" if nrev else \
        "no revolutions hold material"
    dr.text((12, 8), f"{title}  on  {m.name}", fill=(0, 0, 0), font=_font(22))
    dr.text((12, 38), f"{rtxt};  z {zlo:.2f}..{zhi:.2f} mm;  layer {m.layer_mm} mm;  "
                      f"L={L}, N={N};  grey rings: printable annulus r {m.r_min_mm:.1f}..{m.r_max_mm:.1f} mm",
            fill=(40, 40, 40), font=_font(14))
    return im
