"""What a prepared model is: the repair report, the placed parts, the fit check, their errors.

Everything that hands a model to the slicer builds these: :func:`helixhost.geometry.model.prepare` (meshes
and jobs) and :func:`helixhost.geometry.pattern.prepare_pattern` (print-grid calibration jobs). They live
below both, so neither needs the other (``model`` re-exports every name here: its public API is unchanged).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import trimesh

__all__ = ["TOL_MM", "MeshError", "PlacementError", "RepairReport", "PlacedPart", "PreparedModel",
           "xy_radius_range", "check_fit"]

#: placement tolerance, mm (float noise must not make a part "0.0 mm below z0")
TOL_MM = 1e-6


class MeshError(ValueError):
    """A mesh file cannot be used: the message names the file, what is wrong and what to do."""


class PlacementError(ValueError):
    """A part does not fit the machine: the message names the part and by how much it misses."""


# ---------------------------------------------------------------------------------------------
# repair report
# ---------------------------------------------------------------------------------------------
@dataclass
class RepairReport:
    """What was read and what was changed, with counts. ``str(report)`` is a readable summary."""
    source: str = ""
    units: str = "mm"
    scale: float = 1.0                 # factor applied to reach millimetres
    faces_in: int = 0
    faces_out: int = 0
    bodies: int = 0                    # closed bodies kept
    merged_vertices: int = 0           # duplicate vertices welded (normal for STL, not a repair)
    removed_nan_faces: int = 0
    removed_degenerate_faces: int = 0
    kept_zero_area_faces: int = 0      # zero-area faces that close the surface (harmless)
    removed_duplicate_faces: int = 0
    fixed_winding_faces: int = 0       # faces flipped to make winding consistent
    fixed_winding_bodies: int = 0
    inverted_bodies: int = 0           # bodies with negative volume turned inside out
    filled_holes: int = 0
    filled_hole_faces: int = 0
    dropped_fragments: int = 0         # small open bodies next to a large closed one
    dropped_fragment_faces: int = 0
    extents_mm: tuple = ()
    warnings: list = field(default_factory=list)

    @property
    def repaired(self) -> bool:
        """True when anything beyond the normal vertex welding was changed."""
        return any((self.removed_nan_faces, self.removed_degenerate_faces, self.removed_duplicate_faces,
                    self.fixed_winding_faces, self.inverted_bodies, self.filled_holes,
                    self.dropped_fragments))

    def repairs(self) -> list[str]:
        """One line per repair done (empty when the mesh was clean)."""
        out = []
        if self.removed_nan_faces:
            out.append(f"removed {self.removed_nan_faces} faces with NaN/infinite vertices")
        if self.removed_degenerate_faces:
            out.append(f"removed {self.removed_degenerate_faces} degenerate (zero-area) faces")
        if self.removed_duplicate_faces:
            out.append(f"removed {self.removed_duplicate_faces} duplicate faces")
        if self.fixed_winding_faces:
            out.append(f"fixed winding of {self.fixed_winding_faces} faces in {self.fixed_winding_bodies} "
                       f"bodies")
        if self.inverted_bodies:
            out.append(f"inverted {self.inverted_bodies} inside-out bodies (negative volume) so normals "
                       f"point outward")
        if self.filled_holes:
            out.append(f"filled {self.filled_holes} small holes with {self.filled_hole_faces} faces")
        if self.dropped_fragments:
            out.append(f"dropped {self.dropped_fragments} stray open fragments "
                       f"({self.dropped_fragment_faces} faces)")
        return out

    def lines(self) -> list[str]:
        src = f"{self.source}: " if self.source else ""
        ext = " x ".join(f"{e:.3g}" for e in self.extents_mm) if self.extents_mm else "?"
        head = (f"{src}{self.faces_in} faces in, {self.faces_out} out, {self.bodies} closed bodies, "
                f"{ext} mm" + (f" (units {self.units}, x{self.scale:g})" if self.scale != 1.0 else ""))
        reps = self.repairs()
        body = [f"  repaired: {r}" for r in reps] if reps else ["  no repairs needed"]
        return [head] + body + [f"  warning: {w}" for w in self.warnings]

    def __str__(self) -> str:
        return "\n".join(self.lines())

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["extents_mm"] = list(self.extents_mm)
        d["warnings"] = list(self.warnings)
        d["repairs"] = self.repairs()
        return d

    def add(self, other: "RepairReport") -> None:
        """Accumulate another report's counts into this one (for a job's combined report)."""
        for k in ("faces_in", "faces_out", "bodies", "merged_vertices", "removed_nan_faces",
                  "removed_degenerate_faces", "kept_zero_area_faces", "removed_duplicate_faces",
                  "fixed_winding_faces", "fixed_winding_bodies", "inverted_bodies", "filled_holes",
                  "filled_hole_faces", "dropped_fragments", "dropped_fragment_faces"):
            setattr(self, k, getattr(self, k) + getattr(other, k))
        self.warnings.extend(other.warnings)


@dataclass
class PlacedPart:
    """One placed copy of one part (machine coordinates)."""
    index: int              # 1-based, over all copies of all parts
    label: str              # "bracket.stl copy 3"
    source: str
    copy: int               # 1-based copy number
    r_min_mm: float         # closest approach of the part to the axis (0 when the axis pierces it)
    r_max_mm: float
    z_min_mm: float
    z_max_mm: float
    faces: int
    mark: object = None     # the job part's mark (geometry.marks.MarkSpec) or None (issue 22)


@dataclass
class PreparedModel:
    """The model ready for slicing: the concatenation of all placed parts, mm, machine frame."""
    mesh: trimesh.Trimesh
    report: RepairReport
    parts: list
    name: str = "model"
    part_meshes: list = field(default_factory=list)   # one placed mesh per entry of ``parts`` (jobs)

    @property
    def z_range_mm(self) -> tuple[float, float]:
        b = self.mesh.bounds
        return float(b[0, 2]), float(b[1, 2])


def xy_radius_range(mesh: trimesh.Trimesh) -> tuple[float, float]:
    """(min, max) distance of the mesh's xy projection from the z axis, exactly.

    The minimum is over the projected triangles (not only the vertices): 0 when the axis
    passes through a projected triangle, else the smallest distance from the origin to
    any triangle edge.  Vectorised over faces: triangles (F, 3, 2).
    """
    tri = np.asarray(mesh.vertices)[mesh.faces][:, :, :2]            # (F, 3, 2)
    rmax = float(np.sqrt((tri.reshape(-1, 2) ** 2).sum(axis=1)).max())
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]

    def cross(u, v):
        return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
    d1, d2, d3 = cross(b - a, -a), cross(c - b, -b), cross(a - c, -c)
    has_neg = (d1 < 0) | (d2 < 0) | (d3 < 0)
    has_pos = (d1 > 0) | (d2 > 0) | (d3 > 0)
    area2 = np.abs(cross(b - a, c - a))
    if np.any(~(has_neg & has_pos) & (area2 > 0)):
        return 0.0, rmax

    def seg_dist(p, q):                                                # distance origin -> segment pq
        d = q - p
        L2 = (d ** 2).sum(axis=1)
        t = np.where(L2 > 0, np.clip(-(p * d).sum(axis=1) / np.where(L2 > 0, L2, 1), 0, 1), 0)
        x = p + t[:, None] * d
        return np.sqrt((x ** 2).sum(axis=1))
    rmin = float(np.minimum(np.minimum(seg_dist(a, b), seg_dist(b, c)), seg_dist(c, a)).min())
    return rmin, rmax


def check_fit(placed: list[PlacedPart], machine) -> None:
    """Raise PlacementError naming every part that leaves the annulus or the build height."""
    r_lo, r_hi = machine.r_min_mm, machine.r_max_mm
    z_lo, z_hi = machine.z0_mm, machine.z0_mm + machine.build_height_mm
    probs = []
    for p in placed:
        who = f"part {p.index} ({p.label})"
        if p.r_max_mm > r_hi + TOL_MM:
            probs.append(f"{who} reaches radius {p.r_max_mm:.1f} mm, {p.r_max_mm - r_hi:.1f} mm beyond the "
                         f"outermost nozzle at {r_hi:.1f} mm")
        if p.r_min_mm < r_lo - TOL_MM:
            probs.append(f"{who} comes within {p.r_min_mm:.1f} mm of the axis, {r_lo - p.r_min_mm:.1f} mm "
                         f"inside the innermost nozzle at {r_lo:.1f} mm")
        if p.z_min_mm < z_lo - TOL_MM:
            probs.append(f"{who} goes down to z {p.z_min_mm:.1f} mm, {z_lo - p.z_min_mm:.1f} mm below the "
                         f"z reference at {z_lo:.1f} mm")
        if p.z_max_mm > z_hi + TOL_MM:
            probs.append(f"{who} reaches z {p.z_max_mm:.1f} mm, {p.z_max_mm - z_hi:.1f} mm above the top of "
                         f"the build volume at {z_hi:.1f} mm")
    if probs:
        width = r_hi - r_lo
        raise PlacementError(f"does not fit {machine.name} (printable radius {r_lo:.1f}..{r_hi:.1f} mm, "
                             f"{width:.1f} mm wide; height {machine.build_height_mm:g} mm): "
                             + "; ".join(probs)
                             + ". Move the part (translate_mm in a job file), scale it, check its units, "
                               "or use a larger machine")
