"""Print-grid patterns: calibration jobs defined per nozzle and line instead of by a mesh.

A nozzle check must fire each nozzle on its own and a head-alignment vernier must put marks from one head
beside marks from the other, which no mesh can ask for (a mesh is printed by whichever nozzles reach it).
Such a job is a YAML file with a ``pattern:`` key, printable like any job:

    pattern: nozzle-check             # what it is (helixhost calibrate KIND wrote it)
    machine: helix-mini               # the profile it was made for: nozzles and lines must match
    nozzles: 860
    lines_per_rev: 7163
    marks:                            # columns, one entry per mark
      j0: [...]                       # nozzles j0 .. j1-1 (machine indices, inside out)
      j1: [...]
      a0_deg: [...]                   # printed angle a0 .. a1 (degrees, where the drop lands: the
      a1_deg: [...]                   #   head's phase is taken out per nozzle), a1 > a0, wraps at 360
      n0: [...]                       # revolutions n0 .. n1-1 (layers)
      n1: [...]
      fill: [...]                     # fraction of the mark's samples fired (1 = all; thinned by a
                                      #   fixed hash of (layer mod 4, line, nozzle), for density ladders)

Hooks (smallest possible): :func:`helixhost.geometry.model.prepare` hands such a file to :func:`prepare_pattern`,
which returns the usual ``PreparedModel`` whose ``mesh`` is the pattern's envelope (an annulus: bounds,
placement checks, the pipeline's record) carrying the pattern in ``mesh.metadata``; ``HelixSlicer`` then
takes ``runs(n)`` and ``revolutions`` from the pattern (:func:`pattern_of`).  A pattern is printed as it is
defined: the bleed compensation does not erode it (a one-nozzle mark would vanish).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
import yaml

from ..config import ConfigError, Section, load_yaml
from .prepared import MeshError, PlacedPart, PreparedModel, RepairReport, check_fit
from .runs import to_csr, transpose_runs, union

__all__ = ["GridPattern", "PatternError", "is_pattern_file", "prepare_pattern", "pattern_of", "MARK_KEYS"]

MARK_KEYS = ("j0", "j1", "a0_deg", "a1_deg", "n0", "n1", "fill")
META_KEY = "helixhost_pattern"
#: thinned marks use a different sample selection in each of this many consecutive layers (so unfired
#: samples do not line up through the block), repeating after it: each is computed once per slicer
THIN_LAYERS = 4


class PatternError(ValueError):
    """A pattern file is wrong or was made for another machine; the message says what to do."""


def _hash_unit(A: np.ndarray, j: np.ndarray) -> np.ndarray:
    """A fixed pseudo-random number in [0, 1) per (absolute line, nozzle) (splitmix-style integer hash)."""
    x = (A.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) ^ (j.astype(np.uint64) * np.uint64(0xBF58476D1CE4E5B9))
    x ^= x >> np.uint64(31)
    x *= np.uint64(0x94D049BB133111EB)
    x ^= x >> np.uint64(29)
    return (x >> np.uint64(11)).astype(np.float64) / float(1 << 53)


@dataclass
class GridPattern:
    kind: str
    machine_name: str
    nozzles: int
    lines_per_rev: int
    marks: dict                      # column arrays, MARK_KEYS
    info: dict                       # what the generator wants kept with it (indices, nominal values)
    source: str = "<pattern>"

    # ---------------------------------------------------------------- files
    def to_dict(self) -> dict:
        cols = {k: [float(x) if k in ("a0_deg", "a1_deg", "fill") else int(x) for x in self.marks[k]]
                for k in MARK_KEYS}
        return {"pattern": self.kind, "machine": self.machine_name, "nozzles": int(self.nozzles),
                "lines_per_rev": int(self.lines_per_rev), "info": self.info, "marks": cols}

    def save(self, path) -> Path:
        p = Path(path)
        text = yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None, width=1 << 20)
        p.write_text(f"# helixhost print-grid pattern ({self.kind}); print it like any job\n" + text)
        return p

    @classmethod
    def from_dict(cls, d: dict, source: str = "<pattern>") -> "GridPattern":
        sec = Section(d, source)
        kind = sec.getstr("pattern")
        name = sec.getstr("machine")
        N = sec.getint("nozzles", minval=1, maxval=10_000_000)
        L = sec.getint("lines_per_rev", minval=8, maxval=10_000_000)
        info = sec.get("info", {})
        ms = sec.getsection("marks")
        marks = {}
        for k in MARK_KEYS:
            marks[k] = np.asarray(ms.getfloatlist(k, minval=-1e9, maxval=1e9), dtype=np.float64)
        sec.check_unused()
        n = len(marks["j0"])
        if any(len(v) != n for v in marks.values()):
            raise PatternError(f"{source}: marks: the columns {', '.join(MARK_KEYS)} must have the same length "
                               f"(one entry per mark); got {', '.join(f'{k} {len(v)}' for k, v in marks.items())}")
        for k in ("j0", "j1", "n0", "n1"):
            marks[k] = marks[k].astype(np.int64)
        bad = np.flatnonzero((marks["j0"] < 0) | (marks["j1"] > N) | (marks["j1"] <= marks["j0"])
                             | (marks["n1"] <= marks["n0"]) | (marks["a1_deg"] <= marks["a0_deg"])
                             | (marks["a1_deg"] - marks["a0_deg"] > 360) | (marks["fill"] < 0) | (marks["fill"] > 1))
        if len(bad):
            i = int(bad[0])
            raise PatternError(f"{source}: marks[{i}] is out of range ({', '.join(f'{k}={marks[k][i]:g}' for k in MARK_KEYS)}): "
                               f"need 0 <= j0 < j1 <= {N}, n0 < n1, a0_deg < a1_deg <= a0_deg + 360, 0 <= fill <= 1; "
                               f"{len(bad)} marks are bad. Generate the pattern again with helixhost calibrate")
        return cls(kind, name, N, L, marks, dict(info or {}), source)

    @classmethod
    def load(cls, path) -> "GridPattern":
        """Load a pattern file (libyaml's C loader where PyYAML has it: a nozzle check of helix-ref
        holds 43,000 numbers, 23 s with the pure-Python loader)."""
        loader = getattr(yaml, "CSafeLoader", None)
        if loader is None:
            return cls.from_dict(load_yaml(path), source=str(path))
        try:
            with open(path, encoding="utf-8") as f:
                data = yaml.load(f, Loader=loader)
        except (OSError, UnicodeDecodeError, yaml.YAMLError):
            return cls.from_dict(load_yaml(path), source=str(path))     # its error names file and line
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: a pattern file must be a mapping (pattern:, machine:, marks: ...)")
        return cls.from_dict(data, source=str(path))

    # ---------------------------------------------------------------- geometry
    def check_machine(self, machine) -> None:
        if machine.num_nozzles != self.nozzles or machine.lines_per_rev != self.lines_per_rev:
            raise PatternError(f"{self.source}: this {self.kind} pattern was made for {self.machine_name} "
                               f"({self.nozzles} nozzles, {self.lines_per_rev} lines per revolution), but the "
                               f"machine is {machine.name} ({machine.num_nozzles} nozzles, {machine.lines_per_rev} "
                               f"lines); generate it for this machine: helixhost calibrate {self.kind} "
                               f"--machine {machine.name}")

    @property
    def revolutions(self) -> range:
        if len(self.marks["n0"]) == 0:
            return range(0, 0)
        return range(int(self.marks["n0"].min()), int(self.marks["n1"].max()))

    def envelope(self, machine) -> trimesh.Trimesh:
        """An annulus around every mark (radius and z): bounds and placement checks, never sliced."""
        m = self.marks
        r = machine.nozzle_radius_mm
        r0 = float(r[m["j0"]].min())
        r1 = max(float(r[m["j1"] - 1].max()), r0 + 1e-3)
        z0 = machine.z0_mm + int(m["n0"].min()) * machine.layer_mm
        z1 = machine.z0_mm + int(m["n1"].max()) * machine.layer_mm
        prof = np.array([[r0, z0], [r1, z0], [r1, z1], [r0, z1], [r0, z0]])
        ring = trimesh.creation.revolve(prof, sections=256)
        ring.merge_vertices()
        if ring.volume < 0:
            ring.invert()
        return ring

    def runs(self, machine, n: int):
        """CSR runs of revolution n (as HelixSlicer.runs): every mark printing in revolution n."""
        L, N = machine.lines_per_rev, machine.num_nozzles
        m = self.marks
        sel = np.flatnonzero((m["n0"] <= n) & (n < m["n1"]))
        thin = bool(len(sel)) and bool((m["fill"][sel] < 1.0).any())
        key = (L, N, sel.tobytes(), n % THIN_LAYERS if thin else -1)
        cache = self.__dict__.setdefault("_cache", {})
        if key in cache:                              # the same marks (and thinning layer) as before
            return tuple(x.copy() for x in cache[key])
        cols, us, vs, fills = [], [], [], []
        if len(sel):
            w = m["j1"][sel] - m["j0"][sel]
            j = np.repeat(m["j0"][sel] - np.cumsum(w) + w, w) + np.arange(int(w.sum()))
            mark = np.repeat(sel, w)
            off = machine.phi0_rad + machine.nozzle_phase_rad[j]
            k0 = np.ceil((np.radians(m["a0_deg"][mark]) - off) * L / (2 * math.pi) - 1e-9).astype(np.int64)
            k1 = np.ceil((np.radians(m["a1_deg"][mark]) - off) * L / (2 * math.pi) - 1e-9).astype(np.int64)
            k1 = np.minimum(k1, k0 + L)
            s = np.mod(k0, L)
            e = s + (k1 - k0)
            b = e > L                                  # split at the end of the revolution
            cols = [j, j[b]]
            us = [s, np.zeros(int(b.sum()), np.int64)]
            vs = [np.minimum(e, L), e[b] - L]
            fills = [m["fill"][mark], m["fill"][mark][b]]
            groups = [2 * mark, 2 * mark[b] + 1]         # a mark's pieces, before and after line L
        if not cols:
            return to_csr([], [], [], L, N)
        col = np.concatenate(cols)
        u = np.concatenate(us)
        v = np.concatenate(vs)
        f = np.concatenate(fills)
        grp = np.concatenate(groups)
        ok = v > u
        col, u, v, f, grp = col[ok], u[ok], v[ok], f[ok], grp[ok]
        full = f >= 1.0
        # overlapping marks in one column: union by a per-column sweep
        rows, ra, rb = transpose_runs(*union(col[full], u[full], v[full]))
        lines, starts, stops = [rows], [ra], [rb]
        if (~full).any():                            # thinned marks: a dense block per mark piece
            layer = (n % THIN_LAYERS) * L
            for g in np.unique(grp[~full]):
                sel_g = np.flatnonzero(grp == g)
                c, uu, vv = col[sel_g], u[sel_g], v[sel_g]
                c0, k0, k1 = int(c.min()), int(uu.min()), int(vv.max())
                ks = np.arange(k0, k1)[:, None]
                js = np.arange(c0, int(c.max()) + 1)
                lo = np.full(len(js), k1)
                hi = np.full(len(js), k0)
                lo[c - c0], hi[c - c0] = uu, vv
                blk = (ks >= lo[None, :]) & (ks < hi[None, :])
                blk &= _hash_unit(layer + ks, js[None, :]) < f[sel_g[0]]
                pad = np.zeros((blk.shape[0], blk.shape[1] + 2), np.int8)
                pad[:, 1:-1] = blk
                d = np.diff(pad, axis=1)
                r1, a1 = np.nonzero(d == 1)
                _, b1 = np.nonzero(d == -1)
                lines.append(r1 + k0)
                starts.append(a1 + c0)
                stops.append(b1 + c0)
        if len(lines) > 1:                           # union of full and thinned marks, per line
            ln, a, b = union(np.concatenate(lines), np.concatenate(starts), np.concatenate(stops))
            lines, starts, stops = [ln], [a], [b]
        out = to_csr(lines, starts, stops, L, N)
        if len(cache) > 16:
            cache.clear()
        cache[key] = tuple(x.copy() for x in out)
        return out


def is_pattern_file(path) -> bool:
    p = Path(path)
    if p.suffix.lower() not in (".yaml", ".yml") or not p.is_file():
        return False
    text = p.read_bytes().decode("utf-8", "replace")
    return re.search(r"^pattern:", text, re.M) is not None       # a top-level key (jobs have none such)


def prepare_pattern(path, machine):
    """helixhost.model.prepare for a pattern file: a PreparedModel whose mesh is the envelope."""
    try:
        pat = GridPattern.load(path)
        pat.check_machine(machine)
    except PatternError as e:
        raise MeshError(str(e)) from None
    env = pat.envelope(machine)
    env.metadata[META_KEY] = pat
    env.metadata["name"] = f"{pat.kind} pattern"
    r = machine.nozzle_radius_mm                  # the marks' own radii (the envelope's chords cut inside)
    rmin, rmax = float(r[pat.marks["j0"]].min()), float(r[pat.marks["j1"] - 1].max())
    b = env.bounds
    placed = [PlacedPart(1, f"{pat.kind} pattern", str(path), 1, rmin, rmax, float(b[0, 2]), float(b[1, 2]),
                         len(env.faces))]
    check_fit(placed, machine)
    report = RepairReport(source=str(path), extents_mm=tuple(float(x) for x in env.extents))
    return PreparedModel(env, report, placed, name=f"{Path(path).stem} ({pat.kind})")


def pattern_of(mesh, machine):
    """The GridPattern a mesh stands for (HelixSlicer's hook), checked against the machine (PatternError
    when it was made for another one; the slicer says it as its SlicerError); else None."""
    pat = getattr(mesh, "metadata", {}).get(META_KEY) if mesh is not None else None
    if pat is None:
        return None
    pat.check_machine(machine)
    return pat
