"""The built-in demo model: the paper's propeller, made by our own code.

A cylindrical hub with a conical bore (narrow at the bottom, wide at the top, so a
helical slice through it is a spiral, as in the paper's Fig. 15) and three twisted
blades, united with manifold3d booleans.  Watertight, outward-oriented, deterministic.

Design size (helix-mini, nozzle radii 20..80 mm): overall diameter 54 mm, height 12 mm,
centred on +x at radius 50 mm, bottom at z0.  For another machine the model is scaled
to 0.9 of its annulus width (and to fit its build height) and centred at mid-annulus.
"""
from __future__ import annotations

import math

import numpy as np
import trimesh

DIAMETER_MM = 54.0
HEIGHT_MM = 12.0
HUB_RADIUS_MM = 8.0
BORE_BOTTOM_RADIUS_MM = 2.5
BORE_TOP_RADIUS_MM = 5.5
BLADES = 3
BLADE_CHORD_MM = 9.0
BLADE_THICKNESS_MM = 1.6
BLADE_PITCH_ROOT_DEG = 50.0     # blade angle to the hub's plane at the root ...
BLADE_PITCH_TIP_DEG = 18.0      # ... and at the tip: the twist


def _blade(r0: float, r1: float, zc: float, sections: int = 24) -> trimesh.Trimesh:
    """One twisted blade along +x from radius r0 to r1, centred at height zc.

    Each cross-section at radius r is a rounded-off rectangle (chord x thickness) in the y-z
    plane, turned about the x axis by the local pitch angle, which falls linearly from root to
    tip.  The chord tapers to 60 % at the tip.  Lofted as a closed tube with end caps.
    Vertices (sections*P + 2, 3), faces wound outward.
    """
    P = 16                                               # points per cross-section (superellipse)
    t = np.linspace(0, 2 * math.pi, P, endpoint=False)
    c, s = np.cos(t), np.sin(t)
    ex = 0.25                                            # superellipse exponent: boxy, rounded edges
    u = np.sign(c) * np.abs(c) ** ex                     # chord direction, -1..1
    w = np.sign(s) * np.abs(s) ** ex                     # thickness direction, -1..1
    rs = np.linspace(r0, r1, sections)
    f = (rs - r0) / (r1 - r0)
    pitch = np.radians(BLADE_PITCH_ROOT_DEG + (BLADE_PITCH_TIP_DEG - BLADE_PITCH_ROOT_DEG) * f)
    chord = BLADE_CHORD_MM * (1.0 - 0.4 * f)
    yy = 0.5 * chord[:, None] * u[None, :]               # (S, P)
    zz = 0.5 * BLADE_THICKNESS_MM * w[None, :] * np.ones_like(yy)
    cp, sp = np.cos(pitch)[:, None], np.sin(pitch)[:, None]
    y = yy * cp - zz * sp
    z = yy * sp + zz * cp + zc
    x = np.broadcast_to(rs[:, None], y.shape)
    verts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    S = sections
    i = np.arange(S - 1)[:, None] * P
    j = np.arange(P)[None, :]
    a = i + j
    b = i + (j + 1) % P
    quads_a = np.stack([a, b, a + P], axis=-1).reshape(-1, 3)
    quads_b = np.stack([b, b + P, a + P], axis=-1).reshape(-1, 3)
    root = len(verts)
    tip = root + 1
    verts = np.vstack([verts, [[r0, 0.0, zc]], [[r1, 0.0, zc]]])
    cap0 = np.stack([np.full(P, root), (np.arange(P) + 1) % P, np.arange(P)], axis=-1)
    last = (S - 1) * P
    cap1 = np.stack([np.full(P, tip), last + np.arange(P), last + (np.arange(P) + 1) % P], axis=-1)
    m = trimesh.Trimesh(verts, np.vstack([quads_a, quads_b, cap0, cap1]), process=True)
    if m.volume < 0:
        m.invert()
    return m


def _frustum(r_bottom: float, r_top: float, z0: float, z1: float, segments: int = 64) -> trimesh.Trimesh:
    """Closed truncated cone about the z axis from z0 (radius r_bottom) to z1 (radius r_top)."""
    a = np.linspace(0, 2 * math.pi, segments, endpoint=False)
    bot = np.column_stack([r_bottom * np.cos(a), r_bottom * np.sin(a), np.full(segments, z0)])
    top = np.column_stack([r_top * np.cos(a), r_top * np.sin(a), np.full(segments, z1)])
    verts = np.vstack([bot, top, [[0, 0, z0]], [[0, 0, z1]]])
    i = np.arange(segments)
    n = (i + 1) % segments
    side = np.vstack([np.column_stack([i, n, i + segments]), np.column_stack([n, n + segments, i + segments])])
    cb = np.column_stack([np.full(segments, 2 * segments), n, i])
    ct = np.column_stack([np.full(segments, 2 * segments + 1), i + segments, n + segments])
    m = trimesh.Trimesh(verts, np.vstack([side, cb, ct]), process=True)
    if m.volume < 0:
        m.invert()
    return m


def propeller_design() -> trimesh.Trimesh:
    """The propeller at design size, hub axis on z through the origin, bottom at z = 0."""
    hub = _frustum(HUB_RADIUS_MM, HUB_RADIUS_MM, 0.0, HEIGHT_MM, segments=96)
    zc = 0.5 * HEIGHT_MM
    blades = []
    for b in range(BLADES):
        bl = _blade(HUB_RADIUS_MM - 1.0, 0.5 * DIAMETER_MM - 0.2, zc)
        bl.apply_transform(trimesh.transformations.rotation_matrix(2 * math.pi * b / BLADES, [0, 0, 1]))
        blades.append(bl)
    solid = trimesh.boolean.union([hub] + blades, engine="manifold")
    # the bore passes the whole hub: extend it a little beyond bottom and top (same cone)
    e = 0.5
    slope = (BORE_TOP_RADIUS_MM - BORE_BOTTOM_RADIUS_MM) / HEIGHT_MM
    bore = _frustum(BORE_BOTTOM_RADIUS_MM - e * slope, BORE_TOP_RADIUS_MM + e * slope, -e, HEIGHT_MM + e,
                    segments=96)
    out = trimesh.boolean.difference([solid, bore], engine="manifold")
    out = trimesh.Trimesh(out.vertices, out.faces, process=True)
    if out.volume < 0:
        out.invert()
    return out


def propeller(machine=None) -> trimesh.Trimesh:
    """The built-in propeller placed for ``machine`` (a Machine, a profile name, or None = helix-mini).

    helix-mini: diameter <= 54 mm, height 12 mm, centred on +x at radius 50 mm, bottom at z0.
    Other machines: scaled to 0.9 x the annulus width (and at most 0.9 x the build height),
    centred on +x at mid-annulus radius, bottom at z0.  Deterministic: same input, same mesh.
    """
    from .machine import Machine
    if machine is None:
        machine = Machine.load("helix-mini")
    elif isinstance(machine, str):
        machine = Machine.load(machine)
    m = propeller_design()
    width = machine.r_max_mm - machine.r_min_mm
    scale = min(0.9 * width / DIAMETER_MM, 0.9 * machine.build_height_mm / HEIGHT_MM)
    if abs(scale - 1.0) < 0.05:
        scale = 1.0                    # keep the design size where it (nearly exactly) fits: helix-mini
    if scale != 1.0:
        m.apply_scale(scale)
    r_mid = 0.5 * (machine.r_min_mm + machine.r_max_mm)
    m.apply_translation([r_mid, 0.0, machine.z0_mm - float(m.bounds[0, 2])])
    m.metadata["name"] = "builtin:propeller"
    return m
