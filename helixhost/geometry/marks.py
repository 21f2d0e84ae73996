"""Data-matrix marks cut into a part on the print grid (issue 22): the part carries its serial.

A job part may ask for its serial to be printed into it::

    mark: {code: datamatrix, face: top, module_mm: 1.2, depth_mm: 1.2}
    mark: {code: datamatrix, face: side, angle_deg: 0, module_mm: 1.2, depth_mm: 1.2}

No mesh boolean: the symbol is cut out of the part's *samples* (``HelixSlicer.runs(n)``), each sample
decided by its own position by the geometry contract (ARCHITECTURE.md), so the cut is exact to the grid.

The mark's frame (docs/CONTRACTS.md, "Marks", says the same; an outside decoder needs only this)
--------------------------------------------------------------------------------------------------
``C`` = the centre of the placed part's bounding box (machine frame, mm), ``theta_c = atan2(C_y, C_x)``,
``r_hat = (cos theta_c, sin theta_c, 0)``, ``t_hat = (-sin theta_c, cos theta_c, 0)``.

* ``face: top``: normal ``nrm = +z``, ``up = r_hat`` (away from the axis), ``right = -t_hat``.
* ``face: side``: ``nrm = (cos(theta_c + A), sin(theta_c + A), 0)`` with ``A = angle_deg`` (0: the face
  looking away from the axis, 180: the face looking at it, counter-clockwise seen from above),
  ``up = +z``, ``right = (-nrm_y, nrm_x, 0)``.

``right x up = nrm``: the symbol reads unmirrored looking at the face from outside.  The face point
``O`` is where the line ``P0 + t*nrm`` (``P0 = C + at_mm[0]*right + at_mm[1]*up``) last leaves the part.
A point ``P`` has face coordinates ``u = (P-O).right``, ``v = (P-O).up`` and depth ``d = (O-P).nrm``.
The symbol (``H`` rows x ``W`` columns of ``m = module_mm``, row 0 at the top) is centred on ``O``: module
``(i, c)`` holds ``c = floor(u/m + W/2)``, ``i = floor(H/2 - v/m)``.  A sample at ``P`` is cut (not printed)
iff ``0 <= d < depth_mm`` and its module is dark.  The quiet zone (``quiet_modules``, default 2, around the
symbol) and everything else is printed as sliced.  Dark = no binder: the mark reads as recesses.

Refusals (:class:`MarkError`): a face that does not hold the symbol plus quiet zone ``depth_mm`` deep (part
material missing under it, or material above it), and a module the grid cannot resolve: along each of
``right`` and ``up`` a module needs at least 2 samples (grid pitch along a direction ``e``:
``sqrt((p e.r)^2 + (2*pi*r/L e.t)^2 + (s e.z)^2)``, ``p`` nozzle pitch, ``r`` the mark's outermost radius,
``s`` the layer pitch), and the depth at least one sample.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["MarkError", "MarkSpec", "MarkPlan", "parse_mark", "symbol", "plan_mark", "plan_marks",
           "cut_runs", "MarkingSlicer", "marking", "read_face", "face_image"]

CODES = ("datamatrix",)
FACES = ("top", "side")


class MarkError(ValueError):
    """A mark that cannot be cut: the message names the part, the reason and what to do."""


@dataclass(frozen=True)
class MarkSpec:
    code: str = "datamatrix"
    face: str = "top"
    module_mm: float = 1.2
    depth_mm: float = 1.2
    angle_deg: float = 0.0
    at_mm: tuple = (0.0, 0.0)
    quiet_modules: int = 2
    shape: str = "square"

    def to_dict(self) -> dict:
        return {"code": self.code, "face": self.face, "module_mm": self.module_mm, "depth_mm": self.depth_mm,
                "angle_deg": self.angle_deg, "at_mm": list(self.at_mm), "quiet_modules": self.quiet_modules,
                "shape": self.shape}


def parse_mark(sec) -> MarkSpec:
    """A job part's ``mark:`` (a helixhost.config Section) -> MarkSpec; errors name the file and key."""
    code = sec.getstr("code", "datamatrix", choices=list(CODES))
    face = sec.getstr("face", "top", choices=list(FACES))
    module = sec.getfloat("module_mm", 1.2, minval=0.05, maxval=50.0)
    depth = sec.getfloat("depth_mm", 1.2, minval=0.01, maxval=100.0)
    angle = sec.getfloat("angle_deg", 0.0, minval=-360.0, maxval=360.0)
    at = sec.getfloatlist("at_mm", [0.0, 0.0], minval=-1e4, maxval=1e4, minlen=2, maxlen=2)
    quiet = sec.getint("quiet_modules", 2, minval=1, maxval=10)
    shape = sec.getstr("shape", "square", choices=["square", "rectangle"])
    sec.check_unused()
    return MarkSpec(code, face, module, depth, angle, tuple(at), quiet, shape)


def encoder():
    """zxing-cpp (the marks' Data Matrix writer; the extra ``helixhost[record]``), or MissingExtra."""
    from ..extras import need
    return need("zxingcpp", "record", "the parts' Data Matrix marks", "zxing-cpp")


def reader():
    """pylibdmtx over the system's libdmtx (reads the marks back; the extra ``helixhost[record]``), or
    MissingExtra."""
    from ..extras import need
    return need("pylibdmtx.pylibdmtx", "record", "reading the Data Matrix marks back", "pylibdmtx",
                " and the system library libdmtx (Debian: apt-get install libdmtx0b)")


def symbol(text: str, shape: str = "square") -> np.ndarray:
    """The Data Matrix (ECC 200) of ``text``: bool (H, W), True = dark module, no quiet zone.
    Encoder: zxing-cpp's writer (verify-marks reads back with libdmtx, another code base): the extra
    ``helixhost[record]``; without it, MarkError saying so."""
    from ..extras import MissingExtra
    try:
        zxingcpp = encoder()
    except MissingExtra as e:
        raise MarkError(str(e)) from None
    b = zxingcpp.create_barcode(text, zxingcpp.BarcodeFormat.DataMatrix, force_square=(shape == "square"))
    return np.asarray(b.to_image(scale=1, add_quiet_zones=False)) < 128


@dataclass
class MarkPlan:
    """One mark placed on one part: its frame (module docstring) and its modules."""
    part: int
    text: str
    spec: MarkSpec
    origin: np.ndarray
    right: np.ndarray
    up: np.ndarray
    nrm: np.ndarray
    modules: np.ndarray = field(repr=False)      # bool (H, W), True = dark (cut)

    @property
    def size_mm(self) -> tuple[float, float]:
        H, W = self.modules.shape
        return W * self.spec.module_mm, H * self.spec.module_mm

    def to_dict(self) -> dict:
        H, W = self.modules.shape
        return {"part": self.part, "text": self.text, **self.spec.to_dict(), "rows": int(H), "cols": int(W),
                "origin_mm": [round(float(x), 6) for x in self.origin],
                "right": [round(float(x), 9) for x in self.right], "up": [round(float(x), 9) for x in self.up],
                "normal": [round(float(x), 9) for x in self.nrm]}

    # -- geometry ---------------------------------------------------------------------------------
    def corners(self, margin_modules: float = 0.0, depth: float | None = None) -> np.ndarray:
        w, h = self.size_mm
        g = margin_modules * self.spec.module_mm
        d = self.spec.depth_mm if depth is None else depth
        out = []
        for a in (-w / 2 - g, w / 2 + g):
            for b in (-h / 2 - g, h / 2 + g):
                for dd in (0.0, d):
                    out.append(self.origin + a * self.right + b * self.up - dd * self.nrm)
        return np.array(out)

    def classify(self, P):
        """Face coordinates of points P (..., 3), or a tuple (x, y, z) of arrays -> (u, v, d, dark, in_symbol)."""
        x, y, z = (P[..., 0], P[..., 1], P[..., 2]) if isinstance(P, np.ndarray) else P
        qx, qy, qz = x - self.origin[0], y - self.origin[1], z - self.origin[2]
        u = qx * self.right[0] + qy * self.right[1] + qz * self.right[2]
        v = qx * self.up[0] + qy * self.up[1] + qz * self.up[2]
        d = -(qx * self.nrm[0] + qy * self.nrm[1] + qz * self.nrm[2])
        H, W = self.modules.shape
        m = self.spec.module_mm
        c = np.floor(u / m + W / 2).astype(np.int64)
        i = np.floor(H / 2 - v / m).astype(np.int64)
        inside = (c >= 0) & (c < W) & (i >= 0) & (i < H)
        dark = np.zeros(u.shape, dtype=bool)
        dark[inside] = self.modules[i[inside], c[inside]]
        return u, v, d, dark, inside


def _frame(spec: MarkSpec, C: np.ndarray):
    th = math.atan2(C[1], C[0])
    r_hat = np.array([math.cos(th), math.sin(th), 0.0])
    t_hat = np.array([-math.sin(th), math.cos(th), 0.0])
    if spec.face == "top":
        return np.array([0.0, 0.0, 1.0]), r_hat, -t_hat
    a = th + math.radians(spec.angle_deg)
    nrm = np.array([math.cos(a), math.sin(a), 0.0])
    return nrm, np.array([0.0, 0.0, 1.0]), np.array([-nrm[1], nrm[0], 0.0])


def grid_pitch(machine, P: np.ndarray, e: np.ndarray) -> float:
    """The print grid's sample spacing along unit direction ``e`` at points P (the largest over them)."""
    r = float(np.hypot(P[:, 0], P[:, 1]).max())
    th = math.atan2(float(P[:, 1].mean()), float(P[:, 0].mean()))
    er = e[0] * math.cos(th) + e[1] * math.sin(th)
    et = -e[0] * math.sin(th) + e[1] * math.cos(th)
    p = max(h.pitch_mm for h in machine.heads)
    t = 2 * math.pi * r / machine.lines_per_rev
    return math.sqrt((p * er) ** 2 + (t * et) ** 2 + (machine.layer_mm * e[2]) ** 2)


def plan_mark(part: int, label: str, mesh, spec: MarkSpec, text: str, machine) -> MarkPlan:
    """Place ``spec`` with ``text`` on the placed part ``mesh``; MarkError if the face cannot hold it or
    the grid cannot resolve it."""
    who = f"part {part} ({label})"
    if spec.code != "datamatrix":
        raise MarkError(f"{who}: mark code {spec.code!r} is not known; use code: datamatrix")
    try:
        mods = symbol(text, spec.shape)
    except MarkError as e:          # the encoder is not installed (the extra helixhost[record])
        raise MarkError(f"{who}: {e}") from None
    except Exception as e:          # the encoder refuses (text too long for any symbol)
        raise MarkError(f"{who}: cannot encode {text!r} as a Data Matrix: {e}") from None
    b = np.asarray(mesh.bounds, dtype=float)
    C = b.mean(axis=0)
    nrm, up, right = _frame(spec, C)
    P0 = C + spec.at_mm[0] * right + spec.at_mm[1] * up
    span = float(np.linalg.norm(b[1] - b[0])) + 10.0
    locs, _, _ = mesh.ray.intersects_location([P0 + nrm * span], [-nrm])
    if len(locs) == 0:
        raise MarkError(f"{who}: no {spec.face} face at the mark's place (the line through {np.round(P0, 2)} "
                        f"along the face normal misses the part); move it with at_mm or choose another face")
    O = P0 + nrm * float(((np.asarray(locs) - P0) @ nrm).max())
    plan = MarkPlan(part, text, spec, O, right, up, nrm, mods)
    H, W = mods.shape
    m = spec.module_mm
    corners = plan.corners(spec.quiet_modules)
    for name, e in (("along the face (right)", right), ("up the face", up)):
        g = grid_pitch(machine, corners, e)
        if m < 2 * g - 1e-9:
            raise MarkError(f"{who}: the print grid cannot resolve a {m:g} mm module on the {spec.face} face: its "
                            f"sample pitch {name} is {g:.3f} mm and a module needs at least 2 samples; use "
                            f"module_mm >= {math.ceil(2 * g * 100) / 100:.2f}")
    gn = grid_pitch(machine, corners, nrm)
    if spec.depth_mm < gn - 1e-9:
        raise MarkError(f"{who}: depth_mm {spec.depth_mm:g} is less than one sample of the grid into the face "
                        f"({gn:.3f} mm): use depth_mm >= {math.ceil(gn * 100) / 100:.2f}")
    _check_face(plan, mesh, machine, who, gn)
    return plan


def _check_face(plan: MarkPlan, mesh, machine, who: str, gn: float) -> None:
    spec = plan.spec
    w, h = plan.size_mm
    g = spec.quiet_modules * spec.module_mm
    step = spec.module_mm / 2
    us = np.linspace(-w / 2 - g, w / 2 + g, max(2, int(math.ceil((w + 2 * g) / step)) + 1))
    vs = np.linspace(-h / 2 - g, h / 2 + g, max(2, int(math.ceil((h + 2 * g) / step)) + 1))
    U, V = np.meshgrid(us, vs)
    base = plan.origin + U.reshape(-1, 1) * plan.right + V.reshape(-1, 1) * plan.up
    eps = min(1e-3, spec.depth_mm / 10)
    solid = np.concatenate([base - d * plan.nrm for d in (eps, spec.depth_mm / 2, spec.depth_mm - eps)])
    ok = mesh.contains(solid)
    tot = f"{w + 2 * g:.1f} x {h + 2 * g:.1f} mm ({plan.modules.shape[1]} x {plan.modules.shape[0]} modules + " \
          f"{spec.quiet_modules} quiet)"
    if not ok.all():
        bad = solid[~ok][0]
        raise MarkError(f"{who}: the {spec.face} face cannot hold the mark: {tot}, {spec.depth_mm:g} mm deep, "
                        f"needs part material under all of it, missing near ({bad[0]:.2f}, {bad[1]:.2f}, "
                        f"{bad[2]:.2f}) mm; use a smaller module_mm, move it (at_mm) or mark a larger face")
    above = mesh.contains(base + 0.5 * gn * plan.nrm)
    if above.any():
        raise MarkError(f"{who}: the {spec.face} face is not flat under the mark ({tot}): part material "
                        f"stands above it; move it (at_mm) or mark another face")


def plan_marks(parts, meshes, machine, texts: dict) -> list[MarkPlan]:
    """MarkPlans for the placed parts (``PlacedPart`` with ``.mark``) that ask for one; ``texts``:
    {part index: serial}.  A part asking for a mark without a serial is refused."""
    plans = []
    for p, mesh in zip(parts, meshes):
        spec = getattr(p, "mark", None)
        if spec is None:
            continue
        text = texts.get(int(p.index)) if texts else None
        if not text:
            raise MarkError(f"part {p.index} ({p.label}) asks for a mark but the job has no serial for it; "
                            f"serials are given when the job is queued (helixhost.host.serials)")
        plans.append(plan_mark(int(p.index), p.label, mesh, spec, str(text), machine))
    return plans


# ------------------------------------------------------------------------------------------- the cut
def _candidates(plan: MarkPlan, machine, n: int, margin: float = 0.0, depth=None):
    """(lines K, nozzles J, positions (len K, len J, 3)) of revolution n near the mark's box, or None."""
    L = machine.lines_per_rev
    P = plan.corners(margin, depth)
    z0 = machine.z0_mm + n * machine.layer_mm + float(machine.nozzle_dz_mm.min())
    z1 = machine.z0_mm + (n + 1) * machine.layer_mm + float(machine.nozzle_dz_mm.max())
    if P[:, 2].max() < z0 or P[:, 2].min() >= z1:
        return None
    rad = machine.nozzle_radius_mm
    pitch = max(h.pitch_mm for h in machine.heads)
    rr = np.hypot(P[:, 0], P[:, 1])
    # the box's inner edge can be closer to the axis than any corner (a chord): sample the corner pairs'
    # segments; its angular range is that of its corners (a convex box away from the axis)
    t = np.linspace(0.0, 1.0, 65)[:, None]
    xy = P[:, :2]
    seg = (xy[:, None, None, :] * (1 - t) + xy[None, :, None, :] * t).reshape(-1, 2)
    r_lo = float(np.hypot(seg[:, 0], seg[:, 1]).min())
    J = np.flatnonzero((rad >= r_lo - pitch) & (rad <= rr.max() + pitch))
    a_c = math.atan2(plan.origin[1], plan.origin[0])
    da = np.angle(np.exp(1j * (np.arctan2(P[:, 1], P[:, 0]) - a_c)))
    ph = machine.nozzle_phase_rad
    lo = a_c + float(da.min()) - float(ph.max()) - machine.phi0_rad
    hi = a_c + float(da.max()) - float(ph.min()) - machine.phi0_rad
    k0, k1 = int(math.floor(lo * L / (2 * math.pi))) - 1, int(math.ceil(hi * L / (2 * math.pi))) + 2
    if len(J) == 0 or k1 <= k0:
        return None
    K = np.mod(np.arange(k0, min(k1, k0 + L)), L)
    th = machine.phi0_rad + 2 * math.pi * K / L                  # the contract's angle, by angle addition
    ck, sk, cj, sj = np.cos(th)[:, None], np.sin(th)[:, None], np.cos(ph[J])[None, :], np.sin(ph[J])[None, :]
    r = rad[J][None, :]
    x = r * (ck * cj - sk * sj)
    y = r * (sk * cj + ck * sj)
    z = machine.z0_mm + (n + K[:, None] / L) * machine.layer_mm + machine.nozzle_dz_mm[J][None, :]
    return K, J, (x, y, np.broadcast_to(z, x.shape))


def _dense(runs, lines: np.ndarray, N: int) -> np.ndarray:
    """Dense bool (len(lines), N) coverage of the sorted ``lines`` (runs are disjoint and never adjacent, so
    no two of a line share a start or a stop)."""
    offsets, start, stop = (np.asarray(x, dtype=np.int64) for x in runs)
    line = np.repeat(np.arange(len(offsets) - 1, dtype=np.int64), np.diff(offsets))
    sel = np.isin(line, lines)
    row = np.searchsorted(lines, line[sel])
    out = np.zeros((len(lines), N + 1), dtype=np.int8)
    out[row, start[sel]] = 1
    out[row, stop[sel]] = -1
    return np.cumsum(out, axis=1)[:, :N] > 0


def _replace(runs, lines: np.ndarray, dense: np.ndarray, L: int):
    offsets, start, stop = (np.asarray(x, dtype=np.int64) for x in runs)
    line = np.repeat(np.arange(L, dtype=np.int64), np.diff(offsets))
    keep = ~np.isin(line, lines)
    d = np.diff(np.pad(dense.astype(np.int8), ((0, 0), (1, 1))), axis=1)
    r1, s1 = np.nonzero(d == 1)
    r2, s2 = np.nonzero(d == -1)          # row-major: starts and stops pair up in order
    nl = np.concatenate([line[keep], lines[r1]])
    ns = np.concatenate([start[keep], s1])
    ne = np.concatenate([stop[keep], s2])
    order = np.lexsort((ns, nl))
    off = np.zeros(L + 1, dtype=np.int64)
    np.cumsum(np.bincount(nl, minlength=L), out=off[1:])
    return off, ns[order], ne[order]


def cut_runs(runs, n: int, machine, plans) -> tuple:
    """The CSR runs of revolution ``n`` with every mark of ``plans`` cut out (a pure function; the same
    object when no mark reaches this revolution)."""
    L, N = machine.lines_per_rev, machine.num_nozzles
    cuts = []
    for plan in plans:
        c = _candidates(plan, machine, n)
        if c is None:
            continue
        K, J, pos = c
        _, _, d, dark, _ = plan.classify(pos)
        cut = dark & (d >= 0) & (d < plan.spec.depth_mm)
        rows = np.flatnonzero(cut.any(axis=1))
        if len(rows):
            cuts.append((K[rows], J, cut[rows]))
    if not cuts:
        return runs
    lines = np.unique(np.concatenate([k for k, _, _ in cuts]))
    dense = _dense(runs, lines, N)
    for k, J, cut in cuts:
        ri = np.searchsorted(lines, k)
        sub = dense[np.ix_(ri, J)]
        sub[cut] = False
        dense[np.ix_(ri, J)] = sub
    return _replace(runs, lines, dense, L)


class MarkingSlicer:
    """A slicer whose ``runs(n)`` has the marks cut out; everything else is the slicer's."""

    def __init__(self, slicer, plans):
        self._s, self.plans = slicer, list(plans)

    def runs(self, n: int):
        return cut_runs(self._s.runs(n), n, self._s.machine, self.plans)

    def coverage(self, n: int):
        """Dense bool (L, N) of the cut runs (as ``HelixSlicer.coverage``)."""
        L = self._s.machine.lines_per_rev
        return _dense(self.runs(n), np.arange(L, dtype=np.int64), self._s.machine.num_nozzles)

    def runs_faces(self, n: int):
        return None                      # cut runs carry no face labels

    def __getattr__(self, name):
        return getattr(self._s, name)


def marking(slicer, prepared, machine, texts: dict | None):
    """The worker's hook: ``slicer`` wrapped to cut the marks of ``prepared``'s parts (a PreparedModel),
    or ``slicer`` itself when no part asks for a mark (or ``prepared`` is None: a built-in model)."""
    parts = list(getattr(prepared, "parts", None) or [])
    if not any(getattr(p, "mark", None) is not None for p in parts):
        return slicer
    plans = plan_marks(parts, prepared.part_meshes, machine, texts or {})
    return MarkingSlicer(slicer, plans)


# --------------------------------------------------------------------------------------- read back
def read_face(plan: MarkPlan, machine, printed) -> np.ndarray:
    """Rebuild the marked face from what was fired: ``printed(n)`` -> bool (L, N) printed samples of
    revolution n (or None: not fired).  Returns float (rows, cols) of the fraction printed over the
    mark's depth per pixel (module/q on each axis, q samples per module), the quiet zone included;
    NaN where no sample fell."""
    spec = plan.spec
    m, q_mod = spec.module_mm, spec.quiet_modules
    H, W = plan.modules.shape
    corners = plan.corners(q_mod)
    q = [max(1, min(6, int(m / grid_pitch(machine, corners, e)))) for e in (plan.right, plan.up)]
    cols, rows = (W + 2 * q_mod) * q[0], (H + 2 * q_mod) * q[1]
    tot = np.zeros(rows * cols)
    cnt = np.zeros(rows * cols)
    zs = corners[:, 2]
    s = machine.layer_mm
    n_lo = int(math.floor((zs.min() - machine.z0_mm - machine.nozzle_dz_mm.max()) / s)) - 1
    n_hi = int(math.ceil((zs.max() - machine.z0_mm - machine.nozzle_dz_mm.min()) / s)) + 1
    for n in range(n_lo, n_hi + 1):
        c = _candidates(plan, machine, n, margin=q_mod)
        if c is None:
            continue
        img = printed(n)
        if img is None:
            continue
        K, J, pos = c
        u, v, d, _, _ = plan.classify(pos)
        x = np.floor((u / m + W / 2 + q_mod) * q[0]).astype(np.int64)
        y = np.floor((H / 2 + q_mod - v / m) * q[1]).astype(np.int64)
        ok = (d >= 0) & (d < spec.depth_mm) & (x >= 0) & (x < cols) & (y >= 0) & (y < rows)
        val = img[np.ix_(K, J)]
        idx = (y * cols + x)[ok]
        np.add.at(tot, idx, val[ok].astype(float))
        np.add.at(cnt, idx, 1.0)
    with np.errstate(invalid="ignore"):
        out = (tot / cnt).reshape(rows, cols)
    out[cnt.reshape(rows, cols) == 0] = np.nan
    return out


def face_image(face: np.ndarray) -> np.ndarray:
    """The rebuilt face (read_face) thresholded as a picture: uint8, printed white (255), cut black (0),
    empty pixels filled from their nearest neighbour."""
    from scipy import ndimage
    f = np.array(face, dtype=float)
    if np.isnan(f).all():
        raise MarkError("nothing of the mark's face was fired: no printed samples where the mark is")
    miss = np.isnan(f)
    if miss.any():
        idx = ndimage.distance_transform_edt(miss, return_distances=False, return_indices=True)
        f = f[tuple(idx)]
    return np.where(f >= 0.5, 255, 0).astype(np.uint8)


def decode_face(face: np.ndarray, plan: MarkPlan, px_per_module: int = 10, border_modules: int = 4) -> str | None:
    """Decode the rebuilt face with libdmtx (pylibdmtx), not the encoder's code (zxing-cpp's writer).
    Returns the text or None (nothing decoded)."""
    from PIL import Image
    g = face_image(face)
    H, W = plan.modules.shape
    q = plan.spec.quiet_modules
    size = ((W + 2 * q) * px_per_module, (H + 2 * q) * px_per_module)
    im = Image.fromarray(g).resize(size, Image.NEAREST)
    b = border_modules * px_per_module
    arr = np.pad(np.asarray(im), b, constant_values=255)
    from ..extras import MissingExtra
    try:
        pylibdmtx = reader()
    except MissingExtra as e:
        raise MarkError(str(e)) from None
    found = pylibdmtx.decode(Image.fromarray(arr), timeout=5000, max_count=1)
    return found[0].data.decode("utf-8", "replace") if found else None
