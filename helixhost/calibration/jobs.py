"""Calibration jobs: ``helixhost calibrate KIND --machine NAME --out DIR``.

Each writes a job printable like any other (submit it, start it from the dashboard) and a sheet
(``KIND-sheet.txt`` and ``KIND-sheet.png``) saying what to read off the print and the command that enters it:

- ``nozzle-check`` (print-grid pattern): a staircase per head: nozzle ``i`` of a head fires one short dash at
  step ``i mod 10`` of its head's staircase, so neighbours never share a place; a comb beside each head marks
  every second group of 10 nozzles (long tooth every 100).  A missing dash is nozzle
  ``head.first + 10 * group + step``.
- ``head-align`` (print-grid pattern): at every seam, an angular vernier (ticks of the inner head every T,
  of the outer head every T + one line: pair ``i`` is offset by ``i`` lines) and radial step blocks (in
  block ``i`` the outer head starts ``i`` nozzles away from the seamless position).  The best-aligned pair and
  the block without a seam line give the outer head's ``phase_deg`` and ``radius_mm``.
- ``density-ladder`` (print-grid pattern): blocks whose samples are thinned to stepped fractions, so block
  ``i`` gets ``fills[i]`` binder per area; the operator picks the weakest block that still holds.
- ``coupon`` (mesh + job file): a plate with steps, holes and pins of known size; caliper readings go to
  ``helixhost calibrate apply coupon``, which fits bleed and scale.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from PIL import Image, ImageDraw, ImageFont

from ..geometry.pattern import MARK_KEYS, GridPattern

__all__ = ["KINDS", "generate", "nozzle_check", "head_align", "density_ladder", "coupon", "coupon_features",
           "seams", "ladder_fills", "decode_nozzle_check", "decode_points"]

KINDS = ("nozzle-check", "head-align", "density-ladder", "coupon")


@dataclass
class CalibrationJob:
    kind: str
    job_file: Path                      # what to print
    sheet_txt: Path
    sheet_png: Path
    files: list = field(default_factory=list)


class _Marks:
    def __init__(self):
        self.cols = {k: [] for k in MARK_KEYS}

    def add(self, j0, j1, a0, a1, n0, n1, fill=1.0):
        for k, v in zip(MARK_KEYS, (j0, j1, a0, a1, n0, n1, fill)):
            self.cols[k].append(v)

    def arrays(self) -> dict:
        return {k: np.asarray(v, dtype=np.float64 if k in ("a0_deg", "a1_deg", "fill") else np.int64)
                for k, v in self.cols.items()}


def _deg(mm: float, r: float) -> float:
    return math.degrees(mm / r)


# ------------------------------------------------------------------------------------ nozzle check
def nozzle_check(machine, steps: int = 10, mark_mm: float = 1.5, gap_mm: float = 0.5, layers: int = 2,
                 start_deg: float = 10.0) -> GridPattern:
    """Staircase per head (see the module docstring)."""
    mk = _Marks()
    blocks = []
    a = start_deg
    n0, n1 = 1, 1 + layers
    for h in machine.heads:
        r_in = h.radius_mm
        span_mm = 3.0 + steps * (mark_mm + gap_mm)
        a_h = a
        for i in range(h.nozzles):
            j = h.first + i
            r = float(machine.nozzle_radius_mm[j])
            g, s = divmod(i, steps)
            x0 = 3.0 + s * (mark_mm + gap_mm)
            mk.add(j, j + 1, a_h + _deg(x0, r), a_h + _deg(x0 + mark_mm, r), n0, n1)
        for g in range(0, (h.nozzles + steps - 1) // steps, 2):            # the comb: every other group
            j0, j1 = h.first + g * steps, min(h.first + (g + 1) * steps, h.stop)
            r = float(machine.nozzle_radius_mm[j0])
            tooth = 2.5 if g % 10 == 0 else 1.5
            mk.add(j0, j1, a_h + _deg(2.7 - tooth, r), a_h + _deg(2.7, r), n0, n1)
        blocks.append({"head": h.index, "first": h.first, "nozzles": h.nozzles, "angle_deg": round(a_h, 6),
                       "radius_mm": h.radius_mm, "pitch_mm": h.pitch_mm})
        a += _deg(span_mm + 4.0, r_in)
    if a - start_deg > 350:
        raise ValueError(f"{machine.name}: the nozzle check of {len(machine.heads)} heads needs "
                         f"{a - start_deg:.0f} degrees; use shorter marks (mark_mm)")
    info = {"steps": steps, "mark_mm": mark_mm, "gap_mm": gap_mm, "start_mm": 3.0, "heads": blocks,
            "revolutions": [n0, n1]}
    return GridPattern("nozzle-check", machine.name, machine.num_nozzles, machine.lines_per_rev, mk.arrays(), info)


def decode_nozzle_check(xy_mm: np.ndarray, info: dict) -> set[int]:
    """Nozzles whose dash is seen, from drop positions (x, y) in mm as a top-view photo gives them."""
    ids = decode_points(xy_mm, info)
    return {int(v) for v in np.unique(ids[ids >= 0])}


def decode_points(xy_mm: np.ndarray, info: dict) -> np.ndarray:
    """The nozzle each drop position (x, y) of a nozzle check belongs to (-1: comb or nothing).

    Reads as an operator does: the head from the angle, the step from the position along the staircase,
    and the group from the radius, which need only be known to within half a group (steps x pitch / 2,
    0.35 mm on the shipped machines), so a photo need not resolve single nozzles."""
    steps, mark, gap, x_start = info["steps"], info["mark_mm"], info["gap_mm"], info["start_mm"]
    r = np.hypot(xy_mm[:, 0], xy_mm[:, 1])
    ang = np.degrees(np.arctan2(xy_mm[:, 1], xy_mm[:, 0])) % 360.0
    out = np.full(len(xy_mm), -1, dtype=np.int64)
    heads = sorted(info["heads"], key=lambda b: b["angle_deg"])
    for bi, b in enumerate(heads):
        a1 = heads[bi + 1]["angle_deg"] if bi + 1 < len(heads) else 360.0
        idx = np.flatnonzero((ang >= b["angle_deg"]) & (ang < a1))
        rr = r[idx]
        x = np.radians(ang[idx] - b["angle_deg"]) * rr - x_start        # along the staircase, mm
        s = np.floor(x / (mark + gap)).astype(np.int64)
        ok = (x >= 0) & ((x - s * (mark + gap)) <= mark) & (s < steps)   # on a dash (the comb lies before)
        g = np.round((rr - b["radius_mm"] - s * b["pitch_mm"]) / (steps * b["pitch_mm"])).astype(np.int64)
        i = g * steps + s
        ok &= (i >= 0) & (i < b["nozzles"])
        out[idx[ok]] = i[ok] + b["first"]
    return out


# ------------------------------------------------------------------------------------ head align
def seams(machine) -> list[dict]:
    """Neighbouring heads (by radius): inner head a, outer head b, their overlap in nozzles."""
    out = []
    hs = sorted(machine.heads, key=lambda h: h.radius_mm)
    for a, b in zip(hs, hs[1:]):
        ov = (a.last_radius_mm - b.radius_mm) / a.pitch_mm + 1
        out.append({"seam": len(out) + 1, "inner": a.index, "outer": b.index, "overlap_nozzles": int(round(ov))})
    return out


def head_align(machine, ticks: int = 10, tick_pitch_mm: float = 1.0, tick_mm: float = 0.3, band_mm: float = 1.5,
               block_mm: float = 2.0, block_gap_mm: float = 1.0, layers: int = 2, start_deg: float = 10.0) -> GridPattern:
    """Vernier and step blocks at every seam (see the module docstring)."""
    if len(machine.heads) < 2:
        raise ValueError(f"{machine.name} has one head: there is no seam to align")
    mk = _Marks()
    L = machine.lines_per_rev
    v_deg = 360.0 / L
    n0, n1 = 1, 1 + layers
    info_seams = []
    for sm in seams(machine):
        A, B = machine.heads[sm["inner"]], machine.heads[sm["outer"]]
        p = A.pitch_mm
        rA = np.asarray(machine.nozzle_radius_mm[A.first:A.stop])
        rB = np.asarray(machine.nozzle_radius_mm[B.first:B.stop])
        nb = max(3, int(round(band_mm / p)))
        # vernier bands: A's nozzles just inside B's first, B's just outside A's last (no shared radius)
        a_hi = A.first + int(np.searchsorted(rA, B.radius_mm, "left"))
        b_lo = B.first + int(np.searchsorted(rB, A.last_radius_mm, "right"))
        aj0, aj1 = max(A.first, a_hi - nb), a_hi
        bj0, bj1 = b_lo, min(B.stop, b_lo + nb)
        R = B.radius_mm
        T = _deg(tick_pitch_mm, R)
        w = _deg(tick_mm, R)
        a_c = start_deg + _deg(2.0, R) + ticks * T
        for i in range(-ticks, ticks + 1):
            ext = nb if i == 0 else (nb // 2 if i % 5 == 0 else 0)       # index marks: 0 long, +-5 medium
            ta = a_c + i * T
            tb = a_c + i * (T + v_deg)
            mk.add(max(A.first, aj0 - ext), aj1, ta, ta + w, n0, n1)
            mk.add(bj0, min(B.stop, bj1 + ext), tb, tb + w, n0, n1)
        a_blocks = a_c + (ticks + 2) * (T + v_deg) + _deg(3.0, R)
        # step blocks: A prints its band up to its last nozzle; B starts at A's last + (i + 1) pitches
        last = A.stop - 1
        i_min = -(sm["overlap_nozzles"])
        blocks = []
        for bi, i in enumerate(range(i_min, ticks + 1)):
            a0 = a_blocks + bi * _deg(block_mm + block_gap_mm, R)
            a1 = a0 + _deg(block_mm, R)
            mk.add(max(A.first, last - 2 * nb + 1), last + 1, a0, a1, n0, n1)
            r_first = float(machine.nozzle_radius_mm[last]) + (i + 1) * p
            jb = B.first + int(np.argmin(np.abs(rB - r_first)))
            mk.add(jb, min(B.stop, jb + 2 * nb), a0, a1, n0, n1)
            if i == 0 or i % 5 == 0:                                     # index mark beyond B's band
                mk.add(min(B.stop - 1, jb + 2 * nb + 2), min(B.stop, jb + 2 * nb + 2 + nb // 2 + (nb if i == 0 else 0)),
                       a0, a1, n0, n1)
            blocks.append(i)
        info_seams.append({**sm, "vernier_deg": round(a_c, 6), "blocks_deg": round(a_blocks, 6),
                           "angle_index": [-ticks, ticks], "radius_index": [i_min, ticks],
                           "line_deg": v_deg, "pitch_mm": p, "radius_mm": R})
        start_deg = a_blocks + len(blocks) * _deg(block_mm + block_gap_mm, R) + 5.0
    if start_deg > 360:
        raise ValueError(f"{machine.name}: the head-align pattern does not fit in one revolution; use fewer ticks")
    info = {"ticks": ticks, "seams": info_seams, "revolutions": [n0, n1]}
    return GridPattern("head-align", machine.name, machine.num_nozzles, machine.lines_per_rev, mk.arrays(), info)


# ------------------------------------------------------------------------------------ density ladder
def ladder_fills(machine, steps: int = 7, lowest: float = 0.4) -> list[float]:
    """Binder fills of the ladder's blocks: from lowest x the profile's binder_fill up to it."""
    f = machine.binder_fill
    return [round(f * (lowest + (1 - lowest) * i / (steps - 1)), 4) for i in range(steps)]


def density_ladder(machine, steps: int = 7, lowest: float = 0.4, block_mm: float = 15.0, gap_mm: float = 5.0,
                   height_mm: float = 6.0, start_deg: float = 10.0) -> GridPattern:
    fills = ladder_fills(machine, steps, lowest)
    hs = sorted(machine.heads, key=lambda h: h.last_radius_mm - h.radius_mm)
    h = hs[-1]                                                    # the widest head: no seam in a block
    rc = 0.5 * (h.radius_mm + h.last_radius_mm)
    half = min(0.5 * block_mm, 0.45 * (h.last_radius_mm - h.radius_mm))
    r = np.asarray(machine.nozzle_radius_mm[h.first:h.stop])
    j0 = h.first + int(np.searchsorted(r, rc - half))
    j1 = h.first + int(np.searchsorted(r, rc + half))
    layers = max(1, int(round(height_mm / machine.layer_mm)))
    n0, n1 = 1, 1 + layers
    mk = _Marks()
    pos = []
    for i, f in enumerate(fills):
        a0 = start_deg + i * _deg(block_mm + gap_mm, rc)
        a1 = a0 + _deg(block_mm, rc)
        mk.add(j0, j1, a0, a1, n0, n1, f / machine.binder_fill)
        pos.append(round(a0, 4))
    # orientation: a pin on block 1 (the leanest)
    jp0 = h.first + int(np.searchsorted(r, rc - 1.5))
    jp1 = h.first + int(np.searchsorted(r, rc + 1.5))
    mid = start_deg + _deg(0.5 * block_mm, rc)
    mk.add(jp0, jp1, mid - _deg(1.5, rc), mid + _deg(1.5, rc), n1, n1 + max(2, int(round(2.0 / machine.layer_mm))))
    if start_deg + steps * _deg(block_mm + gap_mm, rc) > 360:
        raise ValueError(f"{machine.name}: {steps} ladder blocks of {block_mm} mm do not fit; use fewer or smaller")
    info = {"fills": fills, "block_deg": pos, "radius_mm": round(rc, 3), "head": h.index,
            "profile_binder_fill": machine.binder_fill, "revolutions": [n0, n1]}
    return GridPattern("density-ladder", machine.name, machine.num_nozzles, machine.lines_per_rev, mk.arrays(), info)


# ------------------------------------------------------------------------------------ coupon
def coupon_features() -> dict:
    """Nominal sizes of the coupon (mm): name -> (nominal, 'outer'|'inner', 'xy'|'z', where)."""
    return {
        "plate_x": (60.0, "outer", "xy", "plate length along its long side"),
        "plate_y": (40.0, "outer", "xy", "plate width"),
        "hole_4": (4.0, "inner", "xy", "smallest through hole, diameter"),
        "hole_6": (6.0, "inner", "xy", "middle through hole, diameter"),
        "hole_10": (10.0, "inner", "xy", "largest through hole, diameter"),
        "pin_3": (3.0, "outer", "xy", "thinnest pin, diameter"),
        "pin_5": (5.0, "outer", "xy", "middle pin, diameter"),
        "pin_8": (8.0, "outer", "xy", "thickest pin, diameter"),
        "plate_z": (4.0, "outer", "z", "plate thickness (away from steps and pins)"),
        "step_1": (6.0, "outer", "z", "lowest step, height from the bottom"),
        "step_2": (8.0, "outer", "z", "second step, height from the bottom"),
        "step_3": (10.0, "outer", "z", "third step, height from the bottom"),
        "step_4": (12.0, "outer", "z", "top step, height from the bottom"),
        "pin_z": (10.0, "outer", "z", "pin height from the bottom"),
    }


STEP_W = 8.0          # width of a coupon step (mm): 4 steps from x = -30 to 2, clear of the pins at x = 8, 16, 25


def coupon_mesh():
    """The coupon, watertight (manifold3d booleans), bottom at z = 0, centred on the origin, its long side
    (plate_x) along y: placed on +x (the default for a bare file) it lies along the arm's path, so it fits
    the narrow annulus of helix-mini too."""
    import trimesh
    plate = trimesh.creation.box(extents=[60, 40, 4])
    plate.apply_translation([0, 0, 2])
    steps = []
    for i in range(4):            # steps along -x, 8 mm each (x -30..2: pin_3 at x 8 stands free), 12 mm deep
        top = 6.0 + 2 * i
        b = trimesh.creation.box(extents=[STEP_W, 12, top])
        b.apply_translation([-30 + STEP_W * (i + 0.5), 11.5, top / 2])
        steps.append(b)
    pins = []
    for d, x in ((3.0, 8.0), (5.0, 16.0), (8.0, 25.0)):
        c = trimesh.creation.cylinder(radius=d / 2, height=10.0, sections=128)
        c.apply_translation([x, 11.0, 5.0])
        pins.append(c)
    holes = []
    for d, x in ((4.0, -20.0), (6.0, -8.0), (10.0, 8.0)):
        c = trimesh.creation.cylinder(radius=d / 2, height=10.0, sections=128)
        c.apply_translation([x, -9.0, 2.0])
        holes.append(c)
    solid = trimesh.boolean.union([plate] + steps + pins, engine="manifold")
    out = trimesh.boolean.difference([solid] + holes, engine="manifold")
    out.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [0, 0, 1]))
    out.metadata["name"] = "coupon"
    return out


def coupon(machine, out_dir: Path) -> tuple[Path, Path]:
    """Write coupon.stl and the job file coupon.yaml (placed at mid-annulus); returns (job, stl)."""
    mesh = coupon_mesh()
    stl = out_dir / "coupon.stl"
    mesh.export(stl)
    job = out_dir / "coupon.yaml"
    r = 0.5 * (machine.r_min_mm + machine.r_max_mm)
    job.write_text(yaml.safe_dump({"name": "coupon", "machine": machine.name,
                                   "parts": [{"file": "coupon.stl", "translate_mm": [round(r, 3), 0.0, machine.z0_mm]}]},
                                  sort_keys=False))
    (out_dir / "coupon-features.yaml").write_text(yaml.safe_dump(
        {name: {"nominal_mm": v[0], "kind": v[1], "axis": v[2], "where": v[3]}
         for name, v in coupon_features().items()}, sort_keys=False))
    return job, stl


# ------------------------------------------------------------------------------------ sheets
def _font(size: int):
    return ImageFont.load_default(size=size)


def _polar(machine, r_mm: float, a_deg: float) -> tuple[float, float]:
    """Bed (x, y) in mm of radius r at pattern angle a (the angle the marks are placed at, phi0 included)."""
    a = machine.phi0_rad + math.radians(a_deg)
    return r_mm * math.cos(a), r_mm * math.sin(a)


def _pattern_png(pat: GridPattern, machine, path: Path, title: str, notes: list[str], px_mm: float = 0.05,
                 max_px: int = 1600, labels=(), shapes=()) -> None:
    """Top view of one revolution of the pattern, as the operator will see (and photograph) it.

    ``labels``: (x_mm, y_mm, text[, size]) drawn centred on that bed position, on a white box, so every block
    carries its number on the picture itself; ``shapes``: (polygon [(x_mm, y_mm), ...], text) drawn grey and
    outlined (what the first revolution does not show: the ladder's pin). An arrow says which way the arm
    turns and one points to the axis (the picture is cropped to the pattern)."""
    n = pat.revolutions.start
    o, a, b = pat.runs(machine, n)
    L = machine.lines_per_rev
    line = np.repeat(np.arange(L), np.diff(o))
    cnt = b - a
    k = np.repeat(line, cnt)
    j = np.repeat(a - np.cumsum(cnt) + cnt, cnt) + np.arange(int(cnt.sum()))
    ang = machine.phi0_rad + 2 * math.pi * k / L + machine.nozzle_phase_rad[j]
    r = machine.nozzle_radius_mm[j]
    x, y = r * np.cos(ang), r * np.sin(ang)
    pts = [(float(lx), float(ly)) for lx, ly, *_ in labels] + [q for poly, _t in shapes for q in poly]
    allx = np.concatenate([x, [q[0] for q in pts]]) if pts else x
    ally = np.concatenate([y, [q[1] for q in pts]]) if pts else y
    margin = 6.0
    lo = np.array([allx.min(), ally.min()]) - margin
    hi = np.array([allx.max(), ally.max()]) + margin
    scale = min(1 / px_mm, max_px / float(max(hi - lo)))
    W, H = (np.ceil((hi - lo) * scale).astype(int) + 1)
    pad = 150 if labels else 0                   # room for a label's text beyond its anchor
    top = 24 + 18 * len(notes) + 10
    W = max(int(W) + 2 * pad, max((int(_font(14).getlength(t)) for t in notes), default=0) + 200)
    img = Image.new("L", (int(W), int(H) + top), 255)
    px = ((x - lo[0]) * scale).astype(int) + pad
    py = ((hi[1] - y) * scale).astype(int) + top
    arr = np.asarray(img).copy()
    arr[py, px] = 0
    img = Image.fromarray(arr)
    d = ImageDraw.Draw(img)

    def P(xm, ym):
        return ((xm - lo[0]) * scale + pad, (hi[1] - ym) * scale + top)
    for poly, text in shapes:
        q = [P(*v) for v in poly]
        d.polygon(q, fill=150, outline=0)
        cx, cy = sum(v[0] for v in q) / len(q), sum(v[1] for v in q) / len(q)
        if text:
            d.text((cx, cy - 14), text, fill=0, font=_font(15), anchor="md",
                   stroke_width=3, stroke_fill=255)
    drawn = []
    for lab in labels:                           # in priority order: one that would cover another is left out
        lx, ly, text = lab[:3]
        size = lab[3] if len(lab) > 3 else 15
        f = _font(size)
        cx, cy = P(lx, ly)
        box = d.multiline_textbbox((cx, cy), text, font=f, anchor="mm", align="center")
        box = (box[0] - 3, box[1] - 2, box[2] + 3, box[3] + 2)
        if any(box[0] < o[2] and o[0] < box[2] and box[1] < o[3] and o[1] < box[3] for o in drawn):
            continue
        drawn.append(box)
        d.rectangle(box, fill=255, outline=0)
        d.multiline_text((cx, cy), text, fill=0, font=f, anchor="mm", align="center")
    # where the axis is (the picture is cropped to the pattern), as a compass in the header's right corner
    cxm, cym = 0.5 * (x.min() + x.max()), 0.5 * (y.min() + y.max())
    rc = math.hypot(cxm, cym)
    if rc > 1e-6:
        ux, uy = -cxm / rc, cym / rc                       # towards the axis, in image axes (y down)
        c0x, c0y = W - 70, top * 0.5
        x0, y0, x1, y1 = c0x - 14 * ux, c0y - 14 * uy, c0x + 14 * ux, c0y + 14 * uy
        d.line([x0, y0, x1, y1], fill=0, width=2)
        _arrow_head(d, x0, y0, x1, y1)
        d.text((c0x - 24, c0y), "to the axis", fill=0, font=_font(13), anchor="rm")
    d.text((4, 2), title, fill=0, font=_font(18))
    for i, t in enumerate(notes):
        d.text((4, 26 + 18 * i), t, fill=0, font=_font(14))
    img.save(path)


def _arrow_head(d, x0, y0, x1, y1, size: float = 9.0) -> None:
    a = math.atan2(y1 - y0, x1 - x0)
    for s in (-1, 1):
        d.line([x1, y1, x1 - size * math.cos(a + s * 0.45), y1 - size * math.sin(a + s * 0.45)], fill=0, width=2)


def _write_sheet(out_dir: Path, kind: str, text: str) -> Path:
    p = out_dir / f"{kind}-sheet.txt"
    p.write_text(text)
    return p


def generate(kind: str, machine, out_dir) -> CalibrationJob:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    prof = machine.source or machine.name
    if kind == "nozzle-check":
        pat = nozzle_check(machine)
        job = pat.save(out / "nozzle-check.yaml")
        st = pat.info["steps"]
        lines = [f"NOZZLE CHECK for {machine.name} ({machine.num_nozzles} nozzles, {len(machine.heads)} heads)",
                 f"print: {job.name} (helixhost job submit {job.name} --start), {pat.revolutions.stop - 1} layers.",
                 "Photograph the bed from above right after the print stops, before the next sand covers it.", "",
                 f"What you see: one block per head, counter-clockwise (the direction the arm turns), each a comb",
                 f"then staircases. Every staircase is {st} consecutive nozzles: one dash each, step 0 nearest the",
                 f"comb. The comb has one tooth per two staircases (a long tooth every 100 nozzles) from the head's",
                 f"inner edge outwards. A missing dash at step S of staircase G (G counted from 0 at the head's inner",
                 f"edge) is nozzle  first + {st} * G + S  of that head:", ""]
        for b in pat.info["heads"]:
            lines.append(f"  head {b['head']}: first = {b['first']}, {b['nozzles']} nozzles, block at "
                         f"{b['angle_deg']:.2f} deg, inner edge radius {b['radius_mm']:.3f} mm")
        silent = _silent_nozzles(machine)
        if len(silent):
            lines += ["", f"No dash is expected from these {len(silent)} nozzles: this profile never fires them "
                          f"(nozzles_out, or the far side of a seam with seam_policy hard): {_ranges(silent)}"]
        lines += ["", "Enter what you read (machine nozzle numbers, comma separated):",
                  f"  helixhost calibrate apply nozzle-check --machine {prof} --missing 17,403",
                  "Nozzles back in service after cleaning: --restored 17. Add --write to store it (shows the diff first)."]
        _pattern_png(pat, machine, out / "nozzle-check-sheet.png", f"nozzle check, {machine.name}",
                     [f"staircase of {st} nozzles per group G (G = 0 at the head's inner edge); comb: 1 tooth per 2 "
                      f"groups, long every 100 nozzles",
                      f"a missing dash at step S of group G is nozzle  first + {st}*G + S  (first: the head's label)"],
                     labels=_nozzle_check_labels(pat, machine))
    elif kind == "head-align":
        pat = head_align(machine)
        job = pat.save(out / "head-align.yaml")
        lines = [f"HEAD ALIGNMENT for {machine.name}", f"print: {job.name}; photograph or look with a loupe.", "",
                 "At every seam (inner head A, outer head B) two patterns, counter-clockwise:",
                 "1. VERNIER: a row of A ticks (inside) facing a row of B ticks (outside). Pair i is offset by i",
                 "   lines (long tick: i = 0, medium: i = +-5; i grows counter-clockwise). Read the i where the",
                 "   two ticks line up best: ANGLE INDEX.",
                 "2. STEP BLOCKS: in block i the outer head starts i nozzles further out than seamless (first",
                 "   block i = -overlap, the block with the long mark beyond it is i = 0, medium marks every 5).",
                 "   Read the i of the block with neither a light (gap) nor a dark (overlap) line: RADIUS INDEX.", ""]
        for s in pat.info["seams"]:
            lines.append(f"  seam {s['seam']}: head {s['inner']} | head {s['outer']}, vernier at {s['vernier_deg']:.2f} deg, "
                         f"blocks at {s['blocks_deg']:.2f} deg, angle index {s['angle_index'][0]}..{s['angle_index'][1]}"
                         f" (1 = {s['line_deg']:.5f} deg), radius index {s['radius_index'][0]}..{s['radius_index'][1]}"
                         f" (1 = {s['pitch_mm']} mm)")
        lines += ["", "Enter per seam SEAM:ANGLE_INDEX:RADIUS_INDEX:",
                  f"  helixhost calibrate apply head-align --machine {prof} --seam 1:-2:1",
                  "It corrects the outer head's phase_deg and radius_mm (and moves every head beyond with it)."]
        _pattern_png(pat, machine, out / "head-align-sheet.png", f"head alignment, {machine.name}",
                     ["vernier: tick pair i offset by i lines (labels: i); step blocks: the outer head starts i "
                      "nozzles further out (labels: i)",
                      "read the i of the best-aligned tick pair (ANGLE) and of the block with no seam line (RADIUS)"],
                     max_px=2400, labels=_head_align_labels(pat, machine))
    elif kind == "density-ladder":
        pat = density_ladder(machine)
        job = pat.save(out / "density-ladder.yaml")
        fills = pat.info["fills"]
        lines = [f"DENSITY LADDER for {machine.name} (profile binder_fill {machine.binder_fill})",
                 f"print: {job.name}; let it cure as usual, then depowder gently.", "",
                 f"{len(fills)} blocks counter-clockwise from the one with the pin (block 1, the leanest):"]
        lines += [f"  block {i + 1}: binder_fill {f}" for i, f in enumerate(fills)]
        lines += ["", "Pick the leanest block that holds its edges and does not crumble, plus a margin:",
                  f"  helixhost calibrate apply density-ladder --machine {prof} --step 5 --job {out / job.name}",
                  "(or --fill 0.6). If even the last block crumbles, raise binder_fill first (--fill 1.0) and print",
                  "the ladder again: it spans up to the profile's binder_fill."]
        _pattern_png(pat, machine, out / "density-ladder-sheet.png", f"density ladder, {machine.name}",
                     [f"block N: binder_fill printed; block 1 (the leanest) carries the pin; N grows "
                      f"counter-clockwise, the way the arm turns"], px_mm=0.1, **_ladder_labels(pat, machine))
    elif kind == "coupon":
        job, stl = coupon(machine, out)
        feats = coupon_features()
        lines = [f"DIMENSIONAL COUPON for {machine.name}", f"print: {job.name} (mesh {stl.name}); cure, depowder,",
                 "measure with a caliper (mm, two decimals; holes and pins: across, at half height):", ""]
        lines += [f"  {name:8s} nominal {v[0]:6.2f} mm  ({v[1]} {v[2]}: {v[3]})" for name, v in feats.items()]
        lines += ["", "Enter every value you measured (leave out what you could not measure):",
                  f"  helixhost calibrate apply coupon --machine {prof} plate_x=60.31 plate_y=40.22 hole_4=3.71 ...",
                  "It fits bleed_xy_mm, bleed_z_mm, scale_xy and scale_z (least squares), says how well, and shows",
                  "the change to the compensation section; --write stores it."]
        _coupon_png(out / "coupon-sheet.png", machine.name)
    else:
        raise ValueError(f"unknown calibration {kind!r}; one of: {', '.join(KINDS)}")
    txt = _write_sheet(out, kind, "\n".join(lines) + "\n")
    return CalibrationJob(kind, job, txt, out / f"{kind}-sheet.png", [job, txt, out / f"{kind}-sheet.png"])


def _ladder_labels(pat: GridPattern, machine) -> dict:
    """Every ladder block's number and fill inside it (toward the axis of its centre), and the pin on block 1."""
    m, fills, rc = pat.marks, pat.info["fills"], pat.info["radius_mm"]
    r_in = float(machine.nozzle_radius_mm[m["j0"][0]])
    labels = []
    for i, f in enumerate(fills):            # on the block, between its inner edge and the pin's place
        mid = 0.5 * (m["a0_deg"][i] + m["a1_deg"][i])
        labels.append((*_polar(machine, 0.5 * (r_in + rc) - 0.5, mid), f"{i + 1}\nfill {f:g}", 16))
    shapes = []
    if len(m["a0_deg"]) > len(fills):                 # the pin (printed on top of block 1, revolutions later)
        a0, a1 = m["a0_deg"][len(fills)], m["a1_deg"][len(fills)]
        r0 = float(machine.nozzle_radius_mm[m["j0"][len(fills)]])
        r1 = float(machine.nozzle_radius_mm[m["j1"][len(fills)] - 1])
        poly = [_polar(machine, r, a) for r, a in ((r0, a0), (r1, a0), (r1, a1), (r0, a1))]
        shapes.append((poly, "pin"))
    return {"labels": labels, "shapes": shapes}


def _nozzle_check_labels(pat: GridPattern, machine) -> list:
    """Each head's block named with its first nozzle, the steps 0..9 along its first staircase, and the group
    number at every long comb tooth (every 100 nozzles)."""
    info, st = pat.info, pat.info["steps"]
    mark, gap, x_start = info["mark_mm"], info["gap_mm"], info["start_mm"]
    out = []
    for b in info["heads"]:
        r_in = b["radius_mm"]
        r_out = r_in + (b["nozzles"] - 1) * b["pitch_mm"]
        out.append((*_polar(machine, r_out + 3.5, b["angle_deg"] + _deg(x_start + 0.5 * st * (mark + gap), r_out)),
                    f"head {b['head']}: first = {b['first']}, nozzles {b['first']}..{b['first'] + b['nozzles'] - 1}", 15))
        for s_ in range(st):
            xm = x_start + s_ * (mark + gap) + 0.5 * mark
            out.append((*_polar(machine, r_in - 1.4, b["angle_deg"] + _deg(xm, r_in)), f"S{s_}", 11))
        for g in range(0, (b["nozzles"] + st - 1) // st, 10):
            r = r_in + g * st * b["pitch_mm"]
            if r <= r_out:
                out.append((*_polar(machine, r, b["angle_deg"] - _deg(2.2, r)), f"G{g}", 11))
    return out


def _head_align_labels(pat: GridPattern, machine) -> list:
    """Per seam: its name, the index of every fifth vernier tick pair and of every step block."""
    out = []
    for s in pat.info["seams"]:
        R, p = s["radius_mm"], s["pitch_mm"]
        T = _deg(1.0, R)                                  # head_align's tick pitch (1 mm)
        ticks = s["angle_index"][1]
        out.append((*_polar(machine, R + 9.0, s["vernier_deg"]),
                    f"seam {s['seam']}: head {s['inner']} | head {s['outer']}\nvernier (ANGLE index)", 14))
        for i in range(-ticks, ticks + 1, 5):
            out.append((*_polar(machine, R - 3.0, s["vernier_deg"] + i * T + 0.5 * _deg(0.3, R)), f"{i:+d}" if i else "0", 12))
        i0, i1 = s["radius_index"]
        for bi, i in enumerate(range(i0, i1 + 1)):
            mid = s["blocks_deg"] + bi * _deg(3.0, R) + 0.5 * _deg(2.0, R)
            out.append((*_polar(machine, R - 1.5 - 2 * max(3, round(1.5 / p)) * p, mid), f"{i:+d}" if i else "0", 12))
        out.append((*_polar(machine, R + 10.0, s["blocks_deg"] + 0.5 * (i1 - i0 + 1) * _deg(3.0, R)),
                    f"seam {s['seam']}: step blocks (RADIUS index)", 14))
    return out


def _silent_nozzles(machine) -> np.ndarray:
    """Nozzles the data path never fires on this profile (their column of the drop tile is empty)."""
    from ..datapath import FiringPlanner
    return np.flatnonzero(~(np.asarray(FiringPlanner(machine).tile) > 0).any(axis=0))


def _ranges(ix) -> str:
    out, ix = [], [int(i) for i in ix]
    i = 0
    while i < len(ix):
        j = i
        while j + 1 < len(ix) and ix[j + 1] == ix[j] + 1:
            j += 1
        out.append(str(ix[i]) if i == j else f"{ix[i]}-{ix[j]}")
        i = j + 1
    return ", ".join(out)


def _coupon_png(path: Path, machine_name: str) -> None:
    """Top view of the coupon as it lies on the bed (its +y edge towards the axis, +x the way the arm turns:
    the job rotates it 90 degrees and places it on +x), every feature named as in the sheet, with its size."""
    s = 12
    img = Image.new("L", (60 * s + 40, 40 * s + 120), 255)
    d = ImageDraw.Draw(img)
    ox, oy = 20, 90
    f, fs = _font(14), _font(12)

    def P(x, y):
        return (ox + (x + 30) * s, oy + (20 - y) * s)
    d.text((4, 4), f"coupon, {machine_name}: top view as it lies on the bed (mm); names as in the sheet",
           fill=0, font=_font(16))
    x0, y0 = P(0, 20)
    d.line([x0, y0 - 6, x0, y0 - 40], fill=0, width=2)
    _arrow_head(d, x0, y0 - 6, x0, y0 - 40)
    d.text((x0 + 8, y0 - 30), "this edge faces the axis", fill=0, font=f, anchor="lm")
    xa, ya = P(30, -20)
    d.text((xa, ya + 22), "the arm turns this way (counter-clockwise) ->", fill=0, font=f, anchor="rm")
    d.rectangle([P(-30, 20), P(30, -20)], outline=0, width=2)
    d.text(P(0, -19), "plate_x = 60", fill=0, font=f, anchor="md")
    d.text(P(-29.5, 0), "plate_y = 40", fill=0, font=f, anchor="lm")
    d.text(P(20, 0), "plate_z = 4 (thickness)", fill=0, font=fs, anchor="mm")
    for i in range(4):
        x0 = -30 + STEP_W * i
        d.rectangle([P(x0, 17.5), P(x0 + STEP_W, 5.5)], outline=0, fill=200 - 40 * i)
        d.text(P(x0 + 0.5 * STEP_W, 11.5), f"step_{i + 1}\n{6 + 2 * i} mm", fill=255 if i > 1 else 0, font=f,
               anchor="mm", align="center")
    for dia, x, name in ((3.0, 8.0, "pin_3"), (5.0, 16.0, "pin_5"), (8.0, 25.0, "pin_8")):
        d.ellipse([P(x - dia / 2, 11 + dia / 2), P(x + dia / 2, 11 - dia / 2)], fill=60)
        d.text(P(x, 6.0), f"{name}\n{dia:g} across", fill=0, font=fs, anchor="ma", align="center")
    d.text(P(16, 18.8), "pins 10 mm tall (pin_z)", fill=0, font=fs, anchor="mm")
    for dia, x, name in ((4.0, -20.0, "hole_4"), (6.0, -8.0, "hole_6"), (10.0, 8.0, "hole_10")):
        d.ellipse([P(x - dia / 2, -9 + dia / 2), P(x + dia / 2, -9 - dia / 2)], outline=0, width=2)
        d.text(P(x, -9 - dia / 2 - 0.7), f"{name}\n{dia:g} across", fill=0, font=fs, anchor="ma", align="center")
    img.save(path)
