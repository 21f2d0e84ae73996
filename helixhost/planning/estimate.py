"""Estimates before a job is committed: print time, binder, sand, per part and in total, and a
whole-job preflight that slices every revolution and fails early naming the revolution and part.

Binder, exactly
---------------
The firing planner fires tile row ``(n*L + k) mod P`` wherever the slicer covers line ``k`` of
revolution ``n`` (helixhost.datapath), so the binder of one run ``(k, start:stop)`` is a sum of
``drop_volumes_pl[tile[p, start:stop]]``.  With per-row cumulative sums of the tile (per level, or
one table when the volumes are proportional to the level, as on the shipped machines) every run
costs two look-ups: the binder of a revolution is exact (integer drop counts times the profile's
drop volumes) without building its (L, N) levels.  It is the same figure the driver fires.

Runs are attributed to parts by their middle sample (parts of a packed job are ``gap`` apart, so a
run never spans two), tested against the parts' bounding boxes, the mesh itself where those overlap.

Time: revolutions x L / line rate, plus the printer's ramps (helixhost.printer: it starts a ramp
distance ``1.25 v^2 / (2 a) + 0.01`` turns before the first line, accelerates at ``a`` = the
daemon's ``print.accel_rps2``, and stops at ``a`` after the last line).  The move back to that
start before the first ramp, and pauses, are not included.
Sand: the whole annulus is spread every revolution from z0 to the job's top; the sand bound to the
parts is their volume, the rest is loose.
"""
from __future__ import annotations

import math
import multiprocessing as mp
import time
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Estimate", "PartEstimate", "PreflightError", "estimate", "binder_tables"]

# the daemon's default print.accel_rps2 (helixhost.host.settings.PrintSettings): the planner sits below the
# host, so callers that have the daemon's settings pass theirs (the API does)
DEFAULT_ACCEL_RPS2 = 0.5


class PreflightError(ValueError):
    """A revolution of the job cannot be printed; names the revolution and the parts in it."""

    def __init__(self, message: str, revolution: int | None = None, parts: list | None = None):
        super().__init__(message)
        self.revolution = revolution
        self.parts = list(parts or [])


@dataclass
class PartEstimate:
    index: int
    label: str
    z_min_mm: float
    z_max_mm: float
    volume_mm3: float              # mesh volume = sand bound by binder in this part
    binder_pl: float = 0.0         # exact, from the drop levels the driver will fire
    printed_mm3: float = 0.0       # covered samples x sample volume (what the slicer prints)
    samples: int = 0

    @property
    def binder_ml(self) -> float:
        return self.binder_pl * 1e-9

    def to_dict(self) -> dict:
        return {"index": self.index, "label": self.label, "z_mm": [round(self.z_min_mm, 3), round(self.z_max_mm, 3)],
                "volume_mm3": round(self.volume_mm3, 1), "printed_mm3": round(self.printed_mm3, 1),
                "binder_ml": round(self.binder_ml, 6), "binder_pl": round(self.binder_pl, 3),
                "samples": self.samples, "sand_bound_l": round(self.volume_mm3 * 1e-6, 6)}


@dataclass
class Estimate:
    name: str
    machine: str
    revolutions: range
    lines: int
    print_s: float                  # lines / line rate
    ramps_s: float                  # accelerate + slack before the first line + stop after the last
    sand_total_mm3: float
    parts: list
    preflight: bool
    preflight_s: float = 0.0
    workers: int = 1
    warnings: list = field(default_factory=list)

    @property
    def time_s(self) -> float:
        return self.print_s + self.ramps_s

    @property
    def binder_pl(self) -> float:
        return float(sum(p.binder_pl for p in self.parts))

    @property
    def binder_ml(self) -> float:
        return self.binder_pl * 1e-9

    @property
    def sand_bound_mm3(self) -> float:
        return float(sum(p.volume_mm3 for p in self.parts))

    @property
    def sand_loose_mm3(self) -> float:
        return self.sand_total_mm3 - self.sand_bound_mm3

    def to_dict(self) -> dict:
        return {"name": self.name, "machine": self.machine,
                "revolutions": [self.revolutions.start, self.revolutions.stop], "lines": self.lines,
                "time_s": round(self.time_s, 3), "print_s": round(self.print_s, 3), "ramps_s": round(self.ramps_s, 3),
                "binder_ml": round(self.binder_ml, 6) if self.preflight else None,
                "sand_total_l": round(self.sand_total_mm3 * 1e-6, 4),
                "sand_bound_l": round(self.sand_bound_mm3 * 1e-6, 4),
                "sand_loose_l": round(self.sand_loose_mm3 * 1e-6, 4),
                "preflight": self.preflight, "preflight_s": round(self.preflight_s, 3), "workers": self.workers,
                "parts": [p.to_dict() for p in self.parts], "warnings": list(self.warnings)}

    def lines_text(self) -> list[str]:
        t = self.time_s          # "27.4 s", "12 min 05 s", "3 h 07 min": never "0 h 0.5 min = 27.4 s"
        when = (f"{t:.1f} s" if t < 60 else f"{int(t // 60)} min {int(t % 60):02d} s" if t < 3600 else
                f"{int(t // 3600)} h {int(t % 3600 // 60):02d} min")
        out = [f"{self.name} on {self.machine}: revolutions {self.revolutions.start}..{self.revolutions.stop - 1} "
               f"({len(self.revolutions)}), {self.lines:,} lines",
               f"  time {when} (printing {self.print_s:.1f} s + ramps {self.ramps_s:.2f} s)",
               f"  sand {self.sand_total_mm3 * 1e-6:.3f} l: bound in parts {self.sand_bound_mm3 * 1e-6:.3f} l, loose "
               f"{self.sand_loose_mm3 * 1e-6:.3f} l"]
        if self.preflight:
            out.append(f"  binder {self.binder_ml:.4f} ml (exact, from the drop levels); preflight of every "
                       f"revolution passed in {self.preflight_s:.1f} s on {self.workers} workers")
        else:
            out.append("  binder: not computed (no preflight)")
        for p in self.parts:
            b = f", binder {p.binder_ml:.4f} ml" if self.preflight else ""
            out.append(f"  part {p.index} {p.label}: z {p.z_min_mm:.1f}..{p.z_max_mm:.1f} mm, volume "
                       f"{p.volume_mm3 / 1000:.2f} cm^3{b}")
        out += [f"  warning: {w}" for w in self.warnings]
        return out


# ------------------------------------------------------------------------------------------------
def binder_tables(planner) -> list:
    """[(volume_pl, cum (P, N+1))]: per-row cumulative sums of the tile, one table per level (or one
    of the level values when the volumes are proportional to the level)."""
    tile = planner.tile
    vols = np.asarray(planner.vols, dtype=np.float64)
    P, N = tile.shape
    levels = len(vols)

    def cum(a, dtype):
        out = np.zeros((P, N + 1), dtype=dtype)
        np.cumsum(a, axis=1, dtype=dtype, out=out[:, 1:])
        return out
    if levels > 1 and np.allclose(vols, vols[1] * np.arange(levels), rtol=0, atol=1e-12 * vols[-1]):
        dtype = np.uint16 if (levels - 1) * N < 65536 else np.uint32
        return [(float(vols[1]), cum(tile, dtype))]
    dtype = np.uint16 if N < 65536 else np.uint32
    return [(float(vols[lv]), cum(tile == lv, dtype)) for lv in range(1, levels)]


_S: dict = {}          # preflight state: set in the parent before the worker pool forks


def _attribute(n: int, k: np.ndarray, jmid: np.ndarray, S: dict | None = None) -> np.ndarray:
    """Part index (0-based) of each run from its middle sample; -1 where none holds it.
    ``S``: the state (machine, lo, hi, meshes, cell); the preflight's ``_S`` by default."""
    _S = globals()["_S"] if S is None else S
    m, lo, hi = _S["machine"], _S["lo"], _S["hi"]
    L = m.lines_per_rev
    ang = m.phi0_rad + 2 * np.pi * k / L + m.nozzle_phase_rad[jmid]
    r = m.nozzle_radius_mm[jmid]
    pts = np.column_stack([r * np.cos(ang), r * np.sin(ang), m.z0_mm + (n + k / L) * m.layer_mm + m.nozzle_dz_mm[jmid]])
    zlo, zhi = m.z0_mm + n * m.layer_mm - 1.0, m.z0_mm + (n + 1) * m.layer_mm + 1.0
    cand = np.flatnonzero((lo[:, 2] <= zhi) & (hi[:, 2] >= zlo))
    out = np.full(len(pts), -1, dtype=np.int64)
    if len(cand) == 0 or len(pts) == 0:
        return out
    # a coarse xy raster of the candidates' boxes: a point whose cell meets one box only is that part's
    g, R = _S["cell"], m.r_max_mm + 1.0
    nc = int(math.ceil(2 * R / g))
    cnt = np.zeros((nc, nc), dtype=np.int32)
    lab = np.full((nc, nc), -1, dtype=np.int64)
    i0 = np.clip(np.floor((lo[cand, :2] + R) / g).astype(np.int64), 0, nc - 1)
    i1 = np.clip(np.floor((hi[cand, :2] + R) / g).astype(np.int64), 0, nc - 1)
    for c, a, b in zip(cand, i0, i1):
        cnt[a[1]:b[1] + 1, a[0]:b[0] + 1] += 1
        lab[a[1]:b[1] + 1, a[0]:b[0] + 1] = c
    ij = np.clip(np.floor((pts[:, :2] + R) / g).astype(np.int64), 0, nc - 1)
    pc = cnt[ij[:, 1], ij[:, 0]]
    single = pc == 1
    out[single] = lab[ij[single, 1], ij[single, 0]]
    rest = np.flatnonzero(~single)
    if len(rest) == 0:
        return out
    sub = _attribute_exact(pts[rest], cand, _S)
    out[rest] = sub
    return out


def _attribute_exact(pts: np.ndarray, cand: np.ndarray, S: dict | None = None) -> np.ndarray:
    """Part of each point among ``cand``: its box, the mesh where boxes overlap, else the nearest box."""
    _S = globals()["_S"] if S is None else S
    lo, hi = _S["lo"], _S["hi"]
    out = np.full(len(pts), -1, dtype=np.int64)
    inside = np.all((pts[:, None, :] >= lo[cand][None] - 1e-3) & (pts[:, None, :] <= hi[cand][None] + 1e-3), axis=2)
    count = inside.sum(axis=1)
    one = count == 1
    out[one] = cand[np.argmax(inside[one], axis=1)]
    amb = count > 1                              # overlapping boxes: ask the meshes, one call per part
    if amb.any():
        for ci, c in enumerate(cand):
            sel = np.flatnonzero(amb & inside[:, ci] & (out < 0))
            if len(sel):
                hit = _S["meshes"][c].contains(pts[sel])
                out[sel[hit]] = c
        left = np.flatnonzero(amb & (out < 0))
        if len(left):
            out[left] = cand[np.argmax(inside[left], axis=1)]
    none = np.flatnonzero(count == 0)           # float noise at a face: the nearest box
    if len(none):
        q = pts[none][:, None, :]
        d = np.linalg.norm(np.maximum(np.maximum(lo[cand][None] - q, q - hi[cand][None]), 0), axis=2)
        out[none] = cand[np.argmin(d, axis=1)]
    return out


def _rev_figures(n: int):
    """(binder units per part, sample area per part, samples per part) of revolution n; raises."""
    slicer, planner = _S["slicer"], _S["planner"]
    L, P = planner.L, planner.period
    offsets, start, stop = planner.check_runs(slicer.runs(n), n)
    lf, face_who = getattr(slicer, "last_faces", None), None
    if _S.get("face_part") is not None and lf is not None and lf[0] == n \
            and int((lf[3] - lf[2]).sum()) == int((stop - start).sum()):
        # the same samples as unmerged runs, each run's part = the part of the face that closes it
        offsets, start, stop = lf[1], lf[2], lf[3]
        face_who = _S["face_part"][lf[4]]
    nparts = len(_S["lo"])
    if len(start) == 0:
        z = np.zeros(nparts)
        return z, z, z
    if face_who is not None and _S.get("kernel") is not None:     # compiled, the same sums
        cums, vols = _S["cums"]
        return _S["kernel"](offsets, start, stop, face_who, int(n), int(P), cums, vols, _S["cum_area"], nparts)
    k = np.repeat(np.arange(L, dtype=np.int64), np.diff(offsets))
    p = (n * L + k) % P
    vol = np.zeros(len(start), dtype=np.float64)
    for v, cum in _S["tables"]:
        vol += v * (cum[p, stop].astype(np.int64) - cum[p, start].astype(np.int64))
    area = _S["cum_area"][stop] - _S["cum_area"][start]
    if face_who is not None:
        who = face_who
    else:
        who = _attribute(n, k, (start + stop - 1) // 2) if nparts > 1 else np.zeros(len(start), dtype=np.int64)
    if (who < 0).any():
        who = np.where(who < 0, 0, who)
    return (np.bincount(who, weights=vol, minlength=nparts), np.bincount(who, weights=area, minlength=nparts),
            np.bincount(who, weights=(stop - start).astype(np.float64), minlength=nparts))


def _kernel():
    """The compiled per-revolution figures where numba is (the slicer's compiled sweep), else None."""
    from ..geometry import sweep_jit
    if not sweep_jit.available():
        return None
    return sweep_jit.import_kernels(__package__ + "._estimate_kernels").rev_figures


def _face_part(slicer, meshes):
    """Part index of each face of the slicer's mesh (the parts' faces in job order), or None when
    the counts do not match (then runs are attributed by their middle sample)."""
    counts = [len(m.faces) for m in meshes]
    if sum(counts) != slicer.num_faces:
        return None
    return np.repeat(np.arange(len(meshes), dtype=np.int64), counts)


def _work(revs):
    nparts = len(_S["lo"])
    acc = [np.zeros(nparts), np.zeros(nparts), np.zeros(nparts)]
    for n in revs:
        try:
            figs = _rev_figures(n)
        except Exception as e:          # reported with the revolution; the parent names the parts
            return ("error", int(n), f"{type(e).__name__}: {e}")
        for a, f in zip(acc, figs):
            a += f
    return ("ok", acc)


def _parts_at(n: int) -> list:
    m = _S["machine"]
    z0, z1 = m.z0_mm + n * m.layer_mm, m.z0_mm + (n + 1) * m.layer_mm
    return [i for i in range(len(_S["lo"])) if _S["lo"][i, 2] <= z1 and _S["hi"][i, 2] >= z0]


def estimate(job, machine, preflight: bool = True, workers: int = 2, accel_rps2: float | None = None,
             progress=None, chunk_revs: int = 16) -> Estimate:
    """Estimate ``job`` (anything helixhost.model.prepare takes) on ``machine``.

    preflight: slice every revolution (``workers`` processes, forked after the slicer is built so
    they share it) and compute the exact binder; the first failing revolution raises PreflightError
    naming it and the parts in it.  progress: callable(done_revs, total_revs).
    """
    from ..datapath import planner_for
    from ..geometry.machine import Machine
    from ..geometry.model import prepare
    from ..geometry.slicer import HelixSlicer
    if not isinstance(machine, Machine):
        machine = Machine.load(machine)
    if accel_rps2 is None:
        accel_rps2 = DEFAULT_ACCEL_RPS2
    if not (0.0 < accel_rps2 <= 100.0):
        raise ValueError(f"accel_rps2 {accel_rps2} is out of range (0, 100] turns/s^2")
    pm = prepare(job, machine)
    meshes = pm.part_meshes or [pm.mesh]
    parts = []
    for i, (pp, mesh) in enumerate(zip(pm.parts, meshes)):
        parts.append(PartEstimate(pp.index, pp.label, pp.z_min_mm, pp.z_max_mm, float(abs(mesh.volume))))
    slicer = HelixSlicer(pm.mesh, machine)
    revs = slicer.revolutions
    L = machine.lines_per_rev
    v = machine.line_rate_hz / L
    a = float(accel_rps2)
    ramp_turns = 1.25 * v * v / (2 * a) + 0.01
    ramps_s = v / a + (ramp_turns - v * v / (2 * a)) / v + v / a
    lines = len(revs) * L
    sand = math.pi * (machine.r_max_mm ** 2 - machine.r_min_mm ** 2) * (revs.stop * machine.layer_mm)
    est = Estimate(name=pm.name, machine=machine.name, revolutions=revs, lines=lines,
                   print_s=lines / machine.line_rate_hz, ramps_s=ramps_s if lines else 0.0,
                   sand_total_mm3=sand, parts=parts, preflight=preflight, workers=workers)
    if not preflight or not len(revs):
        return est
    t0 = time.perf_counter()
    planner = planner_for(machine)
    est.warnings += list(planner.warnings)
    sample_area = (2 * np.pi * np.asarray(machine.nozzle_radius_mm) / L) * planner.pitch * planner.seam_weight
    _S.clear()
    _S.update(machine=machine, slicer=slicer, planner=planner, tables=binder_tables(planner),
              cum_area=np.concatenate([[0.0], np.cumsum(sample_area)]),
              lo=np.array([m.bounds[0] for m in meshes]), hi=np.array([m.bounds[1] for m in meshes]),
              meshes=meshes, cell=4.0, face_part=_face_part(slicer, meshes))
    _S.update(kernel=_kernel(), cums=(np.stack([c for _, c in _S["tables"]]),
                                      np.array([v for v, _ in _S["tables"]], dtype=np.float64)))
    chunks = [list(revs[i:i + chunk_revs]) for i in range(0, len(revs), chunk_revs)]
    totals = [np.zeros(len(parts)) for _ in range(3)]
    done = 0
    try:
        def handle(res, chunk):
            nonlocal done
            if res[0] == "error":
                n = res[1]
                names = [f"part {parts[i].index} ({parts[i].label})" for i in _parts_at(n)]
                raise PreflightError(f"preflight failed at revolution {n} (z {machine.z0_mm + n * machine.layer_mm:.1f} mm"
                                     f", {', '.join(names) or 'no part'}): {res[2]}", revolution=n,
                                     parts=[parts[i].label for i in _parts_at(n)])
            for t, f in zip(totals, res[1]):
                t += f
            done += len(chunk)
            if progress is not None:
                progress(done, len(revs))
        if workers <= 1 or len(chunks) == 1:
            for c in chunks:
                handle(_work(c), c)
        else:
            ctx = mp.get_context("fork")
            pool = ctx.Pool(processes=workers)
            try:
                for c, res in zip(chunks, pool.imap(_work, chunks)):
                    handle(res, c)
                pool.close()
            except BaseException:
                pool.terminate()
                raise
            finally:
                pool.join()
    finally:
        _S.clear()
    for p, b, ar, ns in zip(parts, *totals):
        p.binder_pl = float(b)
        p.printed_mm3 = float(ar) * machine.layer_mm
        p.samples = int(ns)
    est.preflight_s = time.perf_counter() - t0
    return est
