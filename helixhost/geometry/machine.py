"""Machine profiles: the geometry and print parameters of one helix printer.

A profile is ``config/machines/<name>.yaml``. It is validated on load: a wrong
type, a value out of range or an unknown key is a :class:`ConfigError` naming
the file, the key and the allowed range.

Geometry (the contract every other module relies on)
----------------------------------------------------
The arm turns and rises with the lead screw: after ``t`` turns (a real number,
counted from the machine's z reference) the arm is at angle
``phi0 + 2*pi*frac(t)`` and height ``z0 + s*t``.  Revolution ``n`` is
``floor(t)``; line ``k`` of it (``0 <= k < L``) fires at ``t = n + k/L``.

Nozzle ``j`` (``0 <= j < N``, all heads in arm order from the inside out) sits
at radius ``nozzle_radius_mm[j]``, angular offset ``nozzle_phase_rad[j]`` and
vertical offset ``nozzle_dz_mm[j]`` from the arm's reference, so at line ``k``
of revolution ``n`` it puts its drop at

    angle  = phi0 + 2*pi*k/L + nozzle_phase_rad[j]
    height = z0 + (n + k/L)*s + nozzle_dz_mm[j]
    radius = nozzle_radius_mm[j]
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from ..config import ConfigError, Section, load_yaml_section, resolve_profile, available_profiles


@dataclass(frozen=True)
class Head:
    """One print head: a straight row of nozzles along the arm's radius."""
    index: int
    nozzles: int
    pitch_mm: float
    radius_mm: float          # radius of its first (innermost) nozzle
    phase_rad: float          # angular offset from the arm reference (trailing rows > 0)
    dz_mm: float              # vertical offset from the arm reference
    first: int                # index of its first nozzle in the machine's nozzle arrays

    @property
    def last_radius_mm(self) -> float:
        return self.radius_mm + (self.nozzles - 1) * self.pitch_mm

    @property
    def stop(self) -> int:
        return self.first + self.nozzles


@dataclass(frozen=True)
class Compensation:
    """The profile's ``compensation:`` section (helixhost.geometry.bleed documents the rule).

    bleed: binder wicks this far into the sand, so the printed part is eroded by it on the print grid;
    scale: parts are scaled about their own centre before slicing (cure shrink).  Defaults change nothing."""
    bleed_xy_mm: float = 0.0
    bleed_z_mm: float = 0.0
    scale_xy: float = 1.0
    scale_z: float = 1.0

    @property
    def bleeds(self) -> bool:
        return self.bleed_xy_mm > 0.0 or self.bleed_z_mm > 0.0

    @property
    def scales(self) -> bool:
        return self.scale_xy != 1.0 or self.scale_z != 1.0

    @classmethod
    def from_section(cls, c: Section) -> "Compensation":
        return cls(bleed_xy_mm=c.getfloat("bleed_xy_mm", 0.0, minval=0.0, maxval=5.0),
                   bleed_z_mm=c.getfloat("bleed_z_mm", 0.0, minval=0.0, maxval=5.0),
                   scale_xy=c.getfloat("scale_xy", 1.0, minval=0.8, maxval=1.25),
                   scale_z=c.getfloat("scale_z", 1.0, minval=0.8, maxval=1.25))


@dataclass
class Machine:
    name: str
    description: str
    layer_mm: float            # s: lead of the lead screw, z rise per revolution
    z0_mm: float
    phi0_rad: float
    lines_per_rev: int         # L
    line_rate_hz: float        # lines per second at full print speed
    bits_per_pixel: int        # 1, 2 or 4
    build_height_mm: float
    drop_volumes_pl: tuple     # drop volume of each level, level 0 = no drop
    heads: tuple
    nozzles_out: tuple = ()    # indices of disabled nozzles
    binder_fill: float = 0.75  # binder per area: fraction of one largest drop per pitch x pitch cell
    seam_policy: str = "feather"  # head overlaps: "feather" (linear cross-fade) or "hard" (split at the middle)
    source: str = ""
    compensation: Compensation = Compensation()   # bleed and shrink (profile section ``compensation:``)
    service: dict = field(repr=False, default=None)   # recoating, head_health, maintenance (geometry.service, issue 23)
    nozzle_radius_mm: np.ndarray = field(repr=False, default=None)
    nozzle_phase_rad: np.ndarray = field(repr=False, default=None)
    nozzle_dz_mm: np.ndarray = field(repr=False, default=None)
    nozzle_head: np.ndarray = field(repr=False, default=None)
    _raw: dict = field(repr=False, default=None)

    # -- loading ---------------------------------------------------------------
    @classmethod
    def load(cls, name_or_path: str | os.PathLike = "helix-mini") -> "Machine":
        """Load a shipped profile by name (``helix-ref``, ``helix-mini``) or a YAML file by path."""
        path = resolve_profile("machines", name_or_path)
        sec = load_yaml_section(path)
        m = cls.from_section(sec)
        m.source = str(path)
        return m

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> "Machine":
        return cls.from_section(Section(data, source))

    @classmethod
    def from_section(cls, sec: Section) -> "Machine":
        name = sec.getstr("name")
        description = sec.getstr("description", "")
        layer = sec.getfloat("layer_mm", minval=0.01, maxval=10.0)
        z0 = sec.getfloat("z0_mm", 0.0, minval=-1000.0, maxval=1000.0)
        phi0 = math.radians(sec.getfloat("phi0_deg", 0.0, minval=-360.0, maxval=360.0))
        rate = sec.getfloat("line_rate_hz", minval=1.0, maxval=1_000_000.0)
        bpp = sec.getchoice("bits_per_pixel", [1, 2, 4])
        height = sec.getfloat("build_height_mm", minval=0.1, maxval=100_000.0)
        vols = sec.getfloatlist("drop_volumes_pl", minval=0.0, maxval=10_000.0,
                                minlen=2 ** bpp, maxlen=2 ** bpp)
        if vols[0] != 0.0 or any(b <= a for a, b in zip(vols, vols[1:])):
            raise sec.error("drop_volumes_pl", f"must start at 0 (no drop) and strictly increase, "
                                               f"one volume per level (2**bits_per_pixel = {2 ** bpp}); got {vols}")
        heads_sec = sec.getsections("heads", minlen=1, maxlen=64)
        heads = []
        first = 0
        for i, h in enumerate(heads_sec):
            n = h.getint("nozzles", minval=1, maxval=65536)
            pitch = h.getfloat("pitch_mm", minval=0.001, maxval=50.0)
            r = h.getfloat("radius_mm", minval=0.0, maxval=100_000.0)
            ph = math.radians(h.getfloat("phase_deg", 0.0, minval=-180.0, maxval=180.0))
            dz = h.getfloat("dz_mm", 0.0, minval=-100.0, maxval=100.0)
            heads.append(Head(i, n, pitch, r, ph, dz, first))
            first += n
        for a, b in zip(heads, heads[1:]):
            if b.radius_mm < a.radius_mm:
                raise heads_sec[b.index].error("radius_mm", f"heads must be listed from the inside out: "
                                                            f"head {b.index} starts at {b.radius_mm} mm, inside "
                                                            f"head {a.index} at {a.radius_mm} mm")
        N = first
        r_out = max(h.last_radius_mm for h in heads)
        min_pitch = min(h.pitch_mm for h in heads)
        raw_L = sec.get("lines_per_rev", "auto")
        if raw_L == "auto":
            L = int(math.ceil(2 * math.pi * r_out / min_pitch - 1e-9))
        else:
            L = sec.getint("lines_per_rev", minval=8, maxval=10_000_000)
        if L < 8 or L > 10_000_000:
            raise sec.error("lines_per_rev", f"derived value {L} out of range 8..10000000")
        outs = sec.getintlist("nozzles_out", [], minval=0, maxval=max(N - 1, 0))
        fill = sec.getfloat("binder_fill", 0.75, above=0.0, maxval=1.0)
        seam = sec.getstr("seam_policy", "feather", choices=["feather", "hard"])
        comp = Compensation.from_section(sec.getsection("compensation", {}))
        from .service import parse as service_sections
        svc = service_sections(sec, len(heads))
        sec.check_unused()

        radius = np.concatenate([h.radius_mm + h.pitch_mm * np.arange(h.nozzles) for h in heads])
        phase = np.concatenate([np.full(h.nozzles, h.phase_rad) for h in heads])
        dz = np.concatenate([np.full(h.nozzles, h.dz_mm) for h in heads])
        head_of = np.concatenate([np.full(h.nozzles, h.index, dtype=np.int32) for h in heads])
        m = cls(name=name, description=description, layer_mm=layer, z0_mm=z0, phi0_rad=phi0,
                lines_per_rev=L, line_rate_hz=rate, bits_per_pixel=bpp, build_height_mm=height,
                drop_volumes_pl=tuple(vols), heads=tuple(heads), nozzles_out=tuple(sorted(set(outs))),
                binder_fill=fill, seam_policy=seam, compensation=comp, service=svc,
                source=sec.source, nozzle_radius_mm=radius, nozzle_phase_rad=phase, nozzle_dz_mm=dz,
                nozzle_head=head_of, _raw=dict(sec.data))
        for a in (radius, phase, dz, head_of):
            a.setflags(write=False)
        return m

    @staticmethod
    def available() -> list[str]:
        return available_profiles("machines")

    # -- derived figures ---------------------------------------------------------
    @property
    def num_nozzles(self) -> int:
        return int(self.nozzle_radius_mm.shape[0])

    @property
    def r_min_mm(self) -> float:
        return float(self.nozzle_radius_mm.min())

    @property
    def r_max_mm(self) -> float:
        return float(self.nozzle_radius_mm.max())

    @property
    def levels(self) -> int:
        return 2 ** self.bits_per_pixel

    @property
    def rev_period_s(self) -> float:
        """Seconds per revolution at full line rate (the real-time budget of one revolution)."""
        return self.lines_per_rev / self.line_rate_hz

    @property
    def revolutions_total(self) -> int:
        """Revolutions from z0 to the top of the build volume."""
        return int(math.floor(self.build_height_mm / self.layer_mm))

    @property
    def nozzle_enabled(self) -> np.ndarray:
        m = np.ones(self.num_nozzles, dtype=bool)
        if self.nozzles_out:
            m[list(self.nozzles_out)] = False
        return m

    def line_angle_rad(self, k) -> np.ndarray:
        """Arm reference angle at line k (any revolution)."""
        return self.phi0_rad + 2 * math.pi * np.asarray(k) / self.lines_per_rev

    def line_z_mm(self, n, k) -> np.ndarray:
        """Arm reference height at line k of revolution n."""
        return self.z0_mm + (np.asarray(n) + np.asarray(k) / self.lines_per_rev) * self.layer_mm

    def turns_to_position(self, turns: float) -> tuple[int, int, float, float]:
        """Multi-turn lead-screw position -> (revolution, line, angle_rad, z_mm)."""
        n = math.floor(turns)
        frac = turns - n
        k = min(int(frac * self.lines_per_rev), self.lines_per_rev - 1)
        ang = (self.phi0_rad + 2 * math.pi * frac) % (2 * math.pi)
        return n, k, ang, self.z0_mm + self.layer_mm * turns

    def to_dict(self) -> dict:
        d = dict(self._raw) if self._raw else {}
        return d

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    def summary(self) -> str:
        return (f"{self.name}: {len(self.heads)} heads, {self.num_nozzles} nozzles, "
                f"r {self.r_min_mm:.2f}..{self.r_max_mm:.2f} mm, L={self.lines_per_rev} lines/rev, "
                f"s={self.layer_mm} mm, {self.line_rate_hz:g} Hz ({self.rev_period_s:.3f} s/rev), "
                f"{self.bits_per_pixel} bpp")
