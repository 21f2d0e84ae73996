"""Models and jobs: load meshes, repair what is safe to repair, place parts in machine coordinates.

The slicer counts ray crossings by winding, so every mesh handed on from here is
closed (every edge shared by exactly two faces) and consistently oriented with
outward normals (positive volume per body).  What cannot be repaired safely is
refused with a :class:`MeshError` that names the file, what is wrong and what to do.

Public API (see docs/CONTRACTS.md)::

    load_mesh(path, units="mm") -> LoadedMesh(mesh, report)
    Job.load(path) / Job.from_dict(d, base_dir)
    prepare(model, machine, units="mm") -> PreparedModel(mesh, report, parts)

Machine coordinates: millimetres, z axis = arm axis, z = 0 at the machine's z reference.
"""
from __future__ import annotations

import logging
import math
import os
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from ..config import ConfigError, Section, load_yaml
from . import pattern                   # print-grid calibration jobs (their PreparedModel)
from .builtin import propeller, propeller_design
from .machine import Machine
from .mesh_warning import MeshWarning   # defined apart for the CLI (no trimesh to import it)
from .prepared import (TOL_MM, MeshError, PlacedPart, PlacementError, PreparedModel,  # noqa: F401 (public here)
                       RepairReport, check_fit, xy_radius_range)
from .shrink import apply_scale, bleed_warnings

log = logging.getLogger(__name__)

#: scale factor from each accepted unit to millimetres (aliases map to the same factor)
UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "inch": 25.4}
_UNIT_ALIASES = {"millimetre": "mm", "millimeter": "mm", "centimetre": "cm", "centimeter": "cm",
                 "metre": "m", "meter": "m", "in": "inch", "inches": "inch", '"': "inch"}
MESH_SUFFIXES = (".stl", ".obj", ".ply", ".3mf", ".off", ".glb", ".gltf")

#: a model whose largest extent is below this (mm) probably is in metres or inches
MIS_SCALE_SMALL_MM = 1.5
#: fallback for "larger than any machine" when no profile can be read
_FALLBACK_LARGEST_MM = 3000.0
#: holes whose fill area is at most this fraction of their body's area are "small" (filled)
SMALL_HOLE_AREA_FRACTION = 0.01
SMALL_HOLE_MAX_EDGES = 128
#: an open body is a stray fragment when it has at most this fraction of the faces of the
#: largest closed body (or its bounding box diagonal is at most this fraction of that body's)
STRAY_FACE_FRACTION = 0.01
STRAY_SIZE_FRACTION = 0.05


def normalize_units(units: str, where: str = "") -> str:
    """Canonical unit name ('mm', 'cm', 'm', 'inch') or a MeshError listing the accepted ones."""
    u = str(units).strip().lower()
    u = _UNIT_ALIASES.get(u, u)
    if u not in UNITS:
        pre = f"{where}: " if where else ""
        raise MeshError(f"{pre}unknown units {units!r}; use one of: {', '.join(UNITS)} (mm is the default)")
    return u


@dataclass
class LoadedMesh:
    mesh: trimesh.Trimesh
    report: RepairReport

    def __iter__(self):            # allow ``mesh, report = load_mesh(...)``
        return iter((self.mesh, self.report))


# ---------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------
def _check_stl(p: Path, data: bytes) -> None:
    """Clear errors for empty and truncated STL files (trimesh would load garbage or raise oddly)."""
    if len(data) >= 84 and len(data) == 84 + 50 * struct.unpack("<I", data[80:84])[0] and len(data) > 84:
        return                                              # a complete binary STL
    head = data[:512].lstrip().lower()
    is_ascii = head.startswith(b"solid") and (b"facet" in data[:4096].lower() or b"endsolid" in data.lower())
    if is_ascii:
        if b"vertex" not in data.lower():
            raise MeshError(f"{p}: ASCII STL file holds no triangles (empty model); export the model again")
        return
    if len(data) < 84:
        raise MeshError(f"{p}: binary STL is truncated: {len(data)} bytes, shorter than the 84-byte header; "
                        f"the file was cut off: copy or export it again")
    n = struct.unpack("<I", data[80:84])[0]
    have = (len(data) - 84) // 50
    if n == 0:
        raise MeshError(f"{p}: binary STL holds no triangles (empty model); export the model again")
    if have < n:
        raise MeshError(f"{p}: binary STL is truncated: its header announces {n} triangles but the file "
                        f"holds data for only {have} ({len(data)} bytes, needs {84 + 50 * n}); the file was "
                        f"cut off: copy or export it again")


def _read(path: str | os.PathLike) -> trimesh.Trimesh:
    p = Path(path)
    if not p.exists():
        raise MeshError(f"{p}: file not found; check the path (relative paths are taken from "
                        f"{Path.cwd()})")
    if p.is_dir():
        raise MeshError(f"{p}: is a folder, not a mesh file; give an .stl/.obj/.ply/.3mf file")
    try:
        data = p.read_bytes()
    except OSError as e:
        raise MeshError(f"{p}: cannot read: {e.strerror or e}") from None
    if not data.strip():
        raise MeshError(f"{p}: file is empty (0 triangles); export the model again")
    suffix = p.suffix.lower()
    if suffix == ".stl":
        _check_stl(p, data)
    elif suffix not in MESH_SUFFIXES:
        raise MeshError(f"{p}: unsupported file type {p.suffix or '(no extension)'!r}; give a mesh file "
                        f"({', '.join(MESH_SUFFIXES)}) or a job file (.yaml)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            loaded = trimesh.load(str(p), force=None, process=False)
    except ImportError as e:
        raise MeshError(f"{p}: reading {suffix} files needs the Python package {e.name or 'lxml'!r}, which is "
                        f"not installed: pip install {e.name or 'lxml'} (or convert the file to STL)") from None
    except Exception as e:  # trimesh raises many kinds of errors on bad input
        raise MeshError(f"{p}: not a readable {suffix.lstrip('.').upper()} mesh ({type(e).__name__}: "
                        f"{str(e)[:200]}); check that the file is a mesh and not damaged") from None
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)] if loaded.geometry else []
        if not geoms:
            raise MeshError(f"{p}: file holds no triangle meshes (empty scene); export the model again")
        loaded = trimesh.util.concatenate(geoms)
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshError(f"{p}: holds a {type(loaded).__name__}, not a triangle mesh; export a surface "
                        f"mesh (STL, OBJ, PLY, 3MF)")
    if len(loaded.faces) == 0:
        raise MeshError(f"{p}: mesh holds no triangles (empty model); export the model again")
    return loaded


# ---------------------------------------------------------------------------------------------
# repair
# ---------------------------------------------------------------------------------------------
def _open_edge_count(faces: np.ndarray) -> int:
    """Edges used by exactly one face. faces: (F, 3) int."""
    if len(faces) == 0:
        return 0
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return int((counts == 1).sum())


def _edge_counts(faces: np.ndarray) -> tuple[int, int]:
    """(open edges: used once, non-manifold edges: used 3+ times). faces: (F, 3) int."""
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return int((counts == 1).sum()), int((counts > 2).sum())


def _boundary_loops(faces: np.ndarray) -> list[list[int]] | None:
    """Closed loops of boundary edges, each in the direction the adjacent faces traverse them.

    Returns None when the boundary is not a set of simple loops (a vertex with several
    outgoing boundary edges): filling is then not safe.
    """
    directed = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    srt = np.sort(directed, axis=1)
    _, inv, counts = np.unique(srt, axis=0, return_inverse=True, return_counts=True)
    b = directed[counts[inv.ravel()] == 1]
    if len(b) == 0:
        return []
    nxt: dict[int, int] = {}
    for a, c in b.tolist():
        if a in nxt:
            return None
        nxt[a] = c
    loops, seen = [], set()
    for start in nxt:
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen:
            seen.add(v)
            loop.append(v)
            v = nxt.get(v)
            if v is None:
                return None
        if v != start:
            return None
        loops.append(loop)
    return loops


def _fill_small_holes(body: trimesh.Trimesh) -> tuple[trimesh.Trimesh, int, int]:
    """Fan-fill boundary loops whose fill is small against the body's area. -> (body, holes, faces)."""
    loops = _boundary_loops(body.faces)
    if not loops:
        return body, 0, 0
    verts = body.vertices
    area = float(body.area)
    new_v, new_f = [], []
    nv = len(verts)
    for loop in loops:
        if len(loop) > SMALL_HOLE_MAX_EDGES:
            continue
        pts = verts[loop]                                   # (m, 3)
        c = pts.mean(axis=0)
        a = pts
        b = np.roll(pts, -1, axis=0)
        fill_area = 0.5 * np.linalg.norm(np.cross(a - c, b - c), axis=1).sum()
        if area <= 0 or fill_area > SMALL_HOLE_AREA_FRACTION * area:
            continue
        idx = np.asarray(loop)
        # boundary edge a->b is used by a face as a->b, so the fill face must use b->a
        tri = np.column_stack([np.roll(idx, -1), idx, np.full(len(idx), nv + len(new_v))])
        new_v.append(c)
        new_f.append(tri)
    if not new_f:
        return body, 0, 0
    v = np.vstack([verts, np.asarray(new_v)])
    f = np.vstack([body.faces] + new_f)
    return trimesh.Trimesh(v, f, process=False), len(new_f), int(sum(len(t) for t in new_f))


def repair_mesh(mesh: trimesh.Trimesh, report: RepairReport, where: str) -> trimesh.Trimesh:
    """Repair what is safe; raise MeshError for what is not. Returns a closed, outward-oriented mesh."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    report.faces_in += len(f)
    # faces referencing NaN / inf vertices
    bad_v = ~np.isfinite(v).all(axis=1)
    if bad_v.any():
        bad_f = bad_v[f].any(axis=1)
        report.removed_nan_faces += int(bad_f.sum())
        f = f[~bad_f]
        if len(f) == 0:
            raise MeshError(f"{where}: every triangle has NaN or infinite coordinates; the file is "
                            f"damaged: export the model again")
    m = trimesh.Trimesh(v, f, process=False)
    m.remove_unreferenced_vertices()
    nv = len(m.vertices)
    m.merge_vertices()
    report.merged_vertices += nv - len(m.vertices)
    # degenerate faces: repeated vertex indices always go; zero-area faces go unless they close the surface
    faces = m.faces
    rep = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    scale = float(np.ptp(m.vertices, axis=0).max()) or 1.0
    zero = ~m.nondegenerate_faces(height=1e-9 * scale) & ~rep
    keep = ~rep
    if zero.any():
        if _open_edge_count(faces[keep & ~zero]) <= _open_edge_count(faces[keep]):
            keep &= ~zero
            report.removed_degenerate_faces += int(zero.sum())
        else:
            report.kept_zero_area_faces += int(zero.sum())
    report.removed_degenerate_faces += int(rep.sum())
    if not keep.all():
        m.update_faces(keep)
    uniq = m.unique_faces()
    if not uniq.all():
        report.removed_duplicate_faces += int((~uniq).sum())
        m.update_faces(uniq)
    m.remove_unreferenced_vertices()
    if len(m.faces) == 0:
        raise MeshError(f"{where}: every triangle is degenerate (zero area); the file is damaged: "
                        f"export the model again")

    bodies = m.split(only_watertight=False, repair=False)
    if len(bodies) > 1 and all(len(b.faces) <= 2 for b in bodies) and len(bodies) >= 8:
        raise MeshError(f"{where}: triangle soup: {len(bodies)} disconnected triangles that form no "
                        f"closed surface; the slicer needs a closed surface: export a solid (watertight) "
                        f"mesh from your CAD tool")
    fixed = []
    for b in bodies:
        before = b.faces.copy()
        trimesh.repair.fix_winding(b)
        flipped = int((b.faces != before).any(axis=1).sum())
        if flipped:
            report.fixed_winding_faces += flipped
            report.fixed_winding_bodies += 1
        if not b.is_watertight:
            b2, holes, hf = _fill_small_holes(b)
            if holes and b2.is_watertight:
                report.filled_holes += holes
                report.filled_hole_faces += hf
                b = b2
        fixed.append(b)
    closed = [b for b in fixed if b.is_watertight]
    open_ = [b for b in fixed if not b.is_watertight]
    if closed and open_:
        big = max(closed, key=lambda b: len(b.faces))
        diag = float(np.linalg.norm(big.extents))
        stray = [b for b in open_ if len(b.faces) <= STRAY_FACE_FRACTION * len(big.faces)
                 or float(np.linalg.norm(b.extents)) <= STRAY_SIZE_FRACTION * diag]
        if stray:
            report.dropped_fragments += len(stray)
            report.dropped_fragment_faces += int(sum(len(b.faces) for b in stray))
            ids = {id(b) for b in stray}
            open_ = [b for b in open_ if id(b) not in ids]
    if open_:
        n_open = sum(_edge_counts(b.faces)[0] for b in open_)
        n_nm = sum(_edge_counts(b.faces)[1] for b in open_)
        what = f"{n_open} open edges" + (f" and {n_nm} non-manifold edges" if n_nm else "")
        raise MeshError(f"{where}: {what} remain after repair in {len(open_)} bodies (of {len(fixed)}); "
                        f"the slicer needs a closed surface: close the holes in your CAD tool or a mesh "
                        f"repair tool (e.g. Meshmixer, PrusaSlicer's repair) and export a watertight mesh")
    for b in closed:
        if not b.is_winding_consistent:
            raise MeshError(f"{where}: a body's winding cannot be made consistent (it is not orientable); "
                            f"repair the mesh in your CAD tool")
        if b.volume < 0:
            b.invert()
            report.inverted_bodies += 1
    out = closed[0] if len(closed) == 1 else trimesh.util.concatenate(closed)
    out = trimesh.Trimesh(out.vertices, out.faces, process=False)
    report.bodies += len(closed)
    report.faces_out += len(out.faces)
    return out


# ---------------------------------------------------------------------------------------------
# scale checks
# ---------------------------------------------------------------------------------------------
_largest_cache: list[float] = []


def largest_machine_mm() -> float:
    """The largest extent any shipped machine can print (diameter or height), mm."""
    if not _largest_cache:
        best = 0.0
        try:
            for name in Machine.available():
                try:
                    mm = Machine.load(name)
                    best = max(best, 2 * mm.r_max_mm, mm.build_height_mm)
                except Exception:  # a broken profile must not break loading meshes
                    continue
        except Exception:
            pass
        _largest_cache.append(best or _FALLBACK_LARGEST_MM)
    return _largest_cache[0]


def scale_warnings(extents_mm: np.ndarray, units: str) -> list[str]:
    """Warnings for a model that looks mis-scaled, each saying which units option fixes it."""
    big = float(np.max(extents_mm))
    raw = big / UNITS[units]
    out = []
    if big < MIS_SCALE_SMALL_MM:
        cands = [u for u in ("m", "cm", "inch") if UNITS[u] > UNITS[units]]
        sugg = ", ".join(f"units={u!r} makes it {raw * UNITS[u]:.4g} mm" for u in cands)
        out.append(f"model is only {big:.4g} mm at its largest (read as {units}); it is probably in "
                   f"metres or inches: {sugg}")
    largest = largest_machine_mm()
    if big > largest:
        cands = [u for u in ("mm", "cm", "inch") if UNITS[u] < UNITS[units]]
        sugg = (": " + ", ".join(f"units={u!r} makes it {raw * UNITS[u]:.4g} mm" for u in cands)) if cands \
            else "; check the export units of your CAD tool"
        out.append(f"model is {big:.4g} mm at its largest (read as {units}), larger than any machine "
                   f"({largest:.4g} mm); it is probably in a smaller unit{sugg}")
    return out


def _warn(msg: str) -> None:
    log.warning(msg)
    warnings.warn(msg, MeshWarning, stacklevel=3)


def load_mesh(path: str | os.PathLike, units: str = "mm") -> LoadedMesh:
    """Load a mesh file (STL ASCII/binary, OBJ, PLY, 3MF; a scene is concatenated) in millimetres.

    ``units`` is the unit the file is in ("mm", "cm", "m", "inch"); it is scaled to mm.
    The mesh is repaired where safe (see :class:`RepairReport`) or refused with :class:`MeshError`.
    A mis-scaled look gives a warning (in ``report.warnings``, the log and ``warnings``).
    Coordinates are kept as in the file (scaled); placement is :func:`prepare`'s job.
    """
    p = Path(path)
    u = normalize_units(units, str(p))
    raw = _read(p)
    report = RepairReport(source=str(p), units=u, scale=UNITS[u])
    mesh = repair_mesh(raw, report, str(p))
    if UNITS[u] != 1.0:
        mesh.apply_scale(UNITS[u])
    ext = np.asarray(mesh.extents, dtype=float)
    report.extents_mm = tuple(float(x) for x in ext)
    for w in scale_warnings(ext, u):
        w = f"{p}: {w}"
        report.warnings.append(w)
        _warn(w)
    return LoadedMesh(mesh, report)


# ---------------------------------------------------------------------------------------------
# jobs
# ---------------------------------------------------------------------------------------------
@dataclass
class Part:
    """One entry of a job's ``parts`` list."""
    file: Path
    units: str = "mm"
    translate_mm: tuple | None = None       # (x, y, z): xy centre at (x, y), bottom at z (machine frame);
                                            # None: centre on +x at mid-annulus, bottom at z0
    rotate_deg: tuple = (0.0, 0.0, 0.0)     # about the part's own centre, x then y then z, before translation
    copies: int = 1
    copy_pitch_deg: float | None = None     # None: 360 / copies
    mark: object = None                     # geometry.marks.MarkSpec: the serial cut into each copy (issue 22)

    @property
    def pitch_deg(self) -> float:
        return self.copy_pitch_deg if self.copy_pitch_deg is not None else 360.0 / self.copies


@dataclass
class Job:
    """A job file: several parts placed in machine coordinates.

    YAML::

        name: brackets
        machine: helix-mini          # optional profile name
        parts:
          - file: bracket.stl        # relative to the job file
            units: mm                # mm (default), cm, m, inch
            translate_mm: [50, 0, 0] # where the part goes, machine frame: its xy centre at (x, y), its
                                     # bottom at z; default [mid-annulus radius, 0, z0]
            rotate_deg: [0, 0, 90]   # about the part's own centre, applied before translation
            copies: 3                # placed around the z axis
            copy_pitch_deg: 120      # default 360/copies
    """
    name: str
    parts: list
    machine: str | None = None
    source: str = "<dict>"

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Job":
        p = Path(path)
        if not p.exists():
            raise ConfigError(f"{p}: job file not found; check the path")
        data = load_yaml(p)
        return cls.from_dict(data, p.parent, source=str(p), default_name=p.stem)

    @classmethod
    def from_dict(cls, d: dict, base_dir: str | os.PathLike = ".", source: str = "<job>",
                  default_name: str = "job") -> "Job":
        sec = Section(d, source)
        name = sec.getstr("name", default_name)
        machine = sec.getstr("machine", None)
        psecs = sec.getsections("parts", minlen=1, maxlen=1000)
        parts = []
        base = Path(base_dir)
        for ps in psecs:
            f = ps.getstr("file")
            fp = Path(f)
            if not fp.is_absolute() and not f.startswith("builtin:"):
                fp = base / fp
            units = ps.getstr("units", "mm")
            try:
                units = normalize_units(units)
            except MeshError as e:
                raise ps.error("units", str(e)) from None
            tr = ps.getfloatlist("translate_mm", None, minval=-1e6, maxval=1e6, minlen=3, maxlen=3)
            rot = ps.getfloatlist("rotate_deg", [0.0, 0.0, 0.0], minval=-3600.0, maxval=3600.0,
                                  minlen=3, maxlen=3)
            copies = ps.getint("copies", 1, minval=1, maxval=1000)
            pitch = ps.getfloat("copy_pitch_deg", None, minval=-360.0, maxval=360.0)
            from .marks import parse_mark     # issue 22: the serial cut into the part
            mark = parse_mark(ps.getsection("mark")) if "mark" in ps.data else None
            parts.append(Part(fp, units, tuple(tr) if tr is not None else None, tuple(rot), copies, pitch, mark))
        sec.check_unused()
        return cls(name=name, parts=parts, machine=machine, source=source)


# ---------------------------------------------------------------------------------------------
# placement
# ---------------------------------------------------------------------------------------------
def _rotation(rot_deg, center) -> np.ndarray:
    rx, ry, rz = (math.radians(x) for x in rot_deg)
    R = (trimesh.transformations.rotation_matrix(rz, [0, 0, 1])
         @ trimesh.transformations.rotation_matrix(ry, [0, 1, 0])
         @ trimesh.transformations.rotation_matrix(rx, [1, 0, 0]))
    T = trimesh.transformations.translation_matrix(center)
    return T @ R @ np.linalg.inv(T)


def _place_at(mesh: trimesh.Trimesh, where) -> None:
    """Move (in place) so that the bounding box's xy centre is at where[:2] and its bottom at where[2]."""
    b = mesh.bounds
    cx, cy = 0.5 * (b[0, 0] + b[1, 0]), 0.5 * (b[0, 1] + b[1, 1])
    mesh.apply_translation([where[0] - cx, where[1] - cy, where[2] - b[0, 2]])


def _placed(index, label, source, copy, mesh) -> PlacedPart:
    rmin, rmax = xy_radius_range(mesh)
    b = mesh.bounds
    return PlacedPart(index, label, source, copy, rmin, rmax, float(b[0, 2]), float(b[1, 2]),
                      len(mesh.faces))


def _machine(machine):
    if machine is None:
        return Machine.load("helix-mini")
    if isinstance(machine, (str, os.PathLike)):
        return Machine.load(machine)
    return machine


def prepare(model: Any, machine, units: str = "mm") -> PreparedModel:
    """Load and place ``model`` for ``machine``; check that every part fits.

    model: a mesh file path, a job ``.yaml`` path, the word ``builtin:propeller``, a :class:`Job`,
    or a ``trimesh.Trimesh`` (taken as already in machine coordinates, mm: not moved, but checked
    and repaired like a file).  ``units`` applies to a bare mesh file.  A bare mesh file is placed
    with its xy centre on +x at mid-annulus radius, bottom at z0.
    Raises MeshError / PlacementError (ConfigError for a bad job file).
    """
    m = _machine(machine)
    if isinstance(model, PreparedModel):
        check_fit(model.parts, m)
        return model
    if isinstance(model, trimesh.Trimesh):
        report = RepairReport(source="<mesh>")
        mesh = repair_mesh(model.copy(), report, "<mesh>")
        apply_scale(mesh, m)                 # compensation.scale_xy/_z: shrink, about its centre
        report.extents_mm = tuple(float(x) for x in mesh.extents)
        label = str(model.metadata.get("name", "mesh"))
        placed = [_placed(1, label, "<mesh>", 1, mesh)]
        check_fit(placed, m)
        _bleed_warnings(placed, [mesh], m, report)
        return PreparedModel(mesh, report, placed, name=str(model.metadata.get("name", "mesh")))
    if isinstance(model, (str, os.PathLike)):
        s = str(model)
        if s.startswith("builtin:"):
            if s not in BUILTINS:
                raise MeshError(f"{s}: unknown built-in model; the built-in models are: {', '.join(BUILTINS)}")
            pm = prepare(propeller(m), m)
            pm.name = "builtin:propeller"
            pm.report.source = s
            return pm
        p = Path(s)
        if pattern.is_pattern_file(p):
            return pattern.prepare_pattern(p, m)
        if p.suffix.lower() in (".yaml", ".yml"):
            model = Job.load(p)
        else:
            model = Job(name=p.stem, parts=[Part(p, normalize_units(units, s))], source=s)
    if not isinstance(model, Job):
        raise TypeError(f"prepare() takes a path, a Job or a trimesh.Trimesh, not {type(model).__name__}")
    return _prepare_job(model, m)


BUILTINS = ("builtin:propeller",)


def _bleed_warnings(placed, meshes, machine, report) -> None:
    """Warn (report, log, MeshWarning) about parts the machine's bleed compensation erases."""
    for w in bleed_warnings(placed, meshes, machine):
        report.warnings.append(w)
        _warn(w)


def _load_builtin(name: str) -> LoadedMesh:
    """A built-in model at its design size (hub axis on z through the origin, bottom at z = 0)."""
    if name not in BUILTINS:
        raise MeshError(f"{name}: unknown built-in model; the built-in models are: {', '.join(BUILTINS)}")
    mesh = propeller_design()
    report = RepairReport(source=name, faces_in=len(mesh.faces), faces_out=len(mesh.faces), bodies=1,
                          extents_mm=tuple(float(x) for x in mesh.extents))
    return LoadedMesh(mesh, report)


def _prepare_job(job: Job, machine) -> PreparedModel:
    total = RepairReport(source=job.source)
    cache: dict = {}
    placed, meshes = [], []
    idx = 0
    for pi, part in enumerate(job.parts, 1):
        key = (str(part.file), part.units)
        if key not in cache:
            lm = _load_builtin(str(part.file)) if str(part.file).startswith("builtin:") \
                else load_mesh(part.file, part.units)
            cache[key] = lm
            total.add(lm.report)
        base = cache[key].mesh.copy()
        if any(part.rotate_deg):
            base.apply_transform(_rotation(part.rotate_deg, base.bounds.mean(axis=0)))
        apply_scale(base, machine)           # compensation.scale_xy/_z: shrink, about its centre
        _place_at(base, part.translate_mm if part.translate_mm is not None else
                  (0.5 * (machine.r_min_mm + machine.r_max_mm), 0.0, machine.z0_mm))
        for c in range(part.copies):
            idx += 1
            mc = base.copy()
            ang = math.radians(part.pitch_deg * c)
            if ang:
                mc.apply_transform(trimesh.transformations.rotation_matrix(ang, [0, 0, 1]))
            label = part.file.name + (f" copy {c + 1}" if part.copies > 1 else "")
            placed.append(_placed(idx, label, str(part.file), c + 1, mc))
            placed[-1].mark = part.mark
            meshes.append(mc)
    check_fit(placed, machine)
    _bleed_warnings(placed, meshes, machine, total)
    mesh = meshes[0] if len(meshes) == 1 else trimesh.util.concatenate(meshes)
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    total.extents_mm = tuple(float(x) for x in mesh.extents)
    return PreparedModel(mesh, total, placed, name=job.name, part_meshes=meshes)
