"""Shrink compensation where parts are placed, and the warnings of the bleed check (helixhost.model).

``compensation.scale_xy`` / ``scale_z`` scale each part about its own centre before it is placed: x and y
about the centre of its bounding box, z about its bottom, so the part stays where the job puts it (on the
floor at z0, or at its ``translate_mm`` height) instead of sinking through the floor.  A cured part
shrinks about its own centre too, so only its position differs, never its size.
"""
from __future__ import annotations

import numpy as np
import trimesh

__all__ = ["apply_scale", "bleed_warnings"]


def apply_scale(mesh: trimesh.Trimesh, machine) -> trimesh.Trimesh:
    """Scale ``mesh`` in place by the machine's compensation.scale_xy / scale_z (about its own centre)."""
    comp = getattr(machine, "compensation", None)
    if comp is None or not comp.scales:
        return mesh
    b = mesh.bounds
    cx, cy, z0 = 0.5 * (b[0, 0] + b[1, 0]), 0.5 * (b[0, 1] + b[1, 1]), b[0, 2]
    T = np.diag([comp.scale_xy, comp.scale_xy, comp.scale_z, 1.0])
    T[:3, 3] = [cx * (1 - comp.scale_xy), cy * (1 - comp.scale_xy), z0 * (1 - comp.scale_z)]
    mesh.apply_transform(T)
    return mesh


def bleed_warnings(placed, meshes, machine) -> list[str]:
    """One warning per placed part the bleed erases entirely (``placed``: helixhost.model.PlacedPart,
    ``meshes``: their meshes, same order).  Copies of one part are checked once."""
    comp = getattr(machine, "compensation", None)
    if comp is None or not comp.bleeds:
        return []
    from .bleed import vanishing_parts
    seen: dict = {}
    out = []
    for p, mesh in zip(placed, meshes):
        key = (p.source, len(mesh.faces), round(float(abs(mesh.volume)), 3))
        if key not in seen:
            seen[key] = vanishing_parts([(p.label, mesh)], comp.bleed_xy_mm, comp.bleed_z_mm)
        if seen[key]:
            out.append(f"part {p.index} ({p.label}) is thinner than twice the bleed (bleed_xy_mm "
                       f"{comp.bleed_xy_mm:g}, bleed_z_mm {comp.bleed_z_mm:g} in {machine.name}'s compensation): "
                       f"the bleed compensation erases it and it will not print; make it thicker than "
                       f"{2 * comp.bleed_xy_mm:g} mm sideways and {2 * comp.bleed_z_mm:g} mm in z, or leave it out")
    return out
