"""The machine profile's consumables and service sections (issue 23): ``recoating:``, ``head_health:`` and
``maintenance:``.  Parsed here (typed, bounded, unknown keys refused, errors naming file and key) and used by
:mod:`helixhost.host.materials`, :mod:`helixhost.host.headhealth` and :mod:`helixhost.host.maintenance`.

    recoating:                      # sand spread per revolution = annulus area x layer_mm x overfill
      overfill: 1.15                # the recoater spreads this much more than one layer's volume
      r_inner_mm: 15                # the spread annulus (default: the printable annulus)
      r_outer_mm: 85
      bulk_density_g_cm3: 1.45      # sand is counted in kg
      activator_ml_per_kg: 2.0      # activator premixed into the sand (ml per kg of sand)
    head_health:
      warn_below: 7                 # a head scoring below this warns at job start
      redistribute_limit: 0.03      # fraction of a head's nozzles out past which density compensation
                                    # (neighbours taking the out nozzles' drops) is called over its limit
    maintenance:
      - {item: head-wipe, every: {drops: 5.0e8, days: 1}}
      - {item: head-replace, head: 0, every: {drops: 2.0e11}, blocking: true}
      - {item: screw-lube, every: {revolutions: 200000, days: 90}}
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from ..config import Section

DUE_KEYS = ("drops", "hours", "revolutions", "jobs", "days")


@dataclass(frozen=True)
class Recoating:
    overfill: float = 1.15
    r_inner_mm: float | None = None
    r_outer_mm: float | None = None
    bulk_density_g_cm3: float = 1.45
    activator_ml_per_kg: float = 0.0

    @classmethod
    def from_section(cls, s: Section) -> "Recoating":
        r = cls(overfill=s.getfloat("overfill", 1.15, minval=1.0, maxval=3.0),
                r_inner_mm=s.getfloat("r_inner_mm", None, minval=0.0) if s.has("r_inner_mm") else None,
                r_outer_mm=s.getfloat("r_outer_mm", None, above=0.0) if s.has("r_outer_mm") else None,
                bulk_density_g_cm3=s.getfloat("bulk_density_g_cm3", 1.45, above=0.1, maxval=5.0),
                activator_ml_per_kg=s.getfloat("activator_ml_per_kg", 0.0, minval=0.0, maxval=100.0))
        if r.r_inner_mm is not None and r.r_outer_mm is not None and r.r_outer_mm <= r.r_inner_mm:
            raise s.error("r_outer_mm", f"{r.r_outer_mm} must be beyond r_inner_mm {r.r_inner_mm}")
        return r

    def sand_mm3_per_rev(self, machine) -> float:
        ri = machine.r_min_mm if self.r_inner_mm is None else self.r_inner_mm
        ro = machine.r_max_mm if self.r_outer_mm is None else self.r_outer_mm
        return math.pi * (ro * ro - ri * ri) * machine.layer_mm * self.overfill

    def sand_kg_per_rev(self, machine) -> float:
        return self.sand_mm3_per_rev(machine) * 1e-3 * self.bulk_density_g_cm3 * 1e-3


@dataclass(frozen=True)
class HeadHealthLimits:
    warn_below: float = 7.0
    redistribute_limit: float = 0.03

    @classmethod
    def from_section(cls, s: Section) -> "HeadHealthLimits":
        return cls(warn_below=s.getfloat("warn_below", 7.0, minval=0.0, maxval=10.0),
                   redistribute_limit=s.getfloat("redistribute_limit", 0.03, above=0.0, maxval=1.0))


@dataclass(frozen=True)
class MaintenanceItem:
    item: str
    every: dict = field(default_factory=dict)      # {drops|hours|revolutions|jobs|days: amount}
    head: int | None = None                        # drops/hours of this head only (head wipe, replacement)
    blocking: bool = False                         # overdue refuses a job start (else it warns)
    description: str = ""


def maintenance_items(secs: list, nheads: int) -> tuple:
    out, seen = [], set()
    for s in secs:
        name = s.getstr("item")
        if not name.replace("-", "").replace("_", "").isalnum():
            raise s.error("item", f"{name!r}: an item name is letters, digits, '-' and '_' (it is typed on the CLI)")
        if name in seen:
            raise s.error("item", f"{name!r} is listed twice")
        seen.add(name)
        ev = s.getsection("every")
        every = {k: ev.getfloat(k, above=0.0) for k in DUE_KEYS if ev.has(k)}
        ev.check_unused()
        if not every:
            raise s.error("every", f"item {name!r} is due by nothing: give one of {', '.join(DUE_KEYS)}")
        head = s.getint("head", minval=0, maxval=max(nheads - 1, 0)) if s.has("head") else None
        out.append(MaintenanceItem(item=name, every=every, head=head, blocking=s.getbool("blocking", False),
                                   description=s.getstr("description", "")))
    return tuple(out)


def parse(sec: Section, nheads: int) -> dict:
    """The three sections of a profile (defaults where absent)."""
    return {"recoating": Recoating.from_section(sec.getsection("recoating", {})),
            "head_health": HeadHealthLimits.from_section(sec.getsection("head_health", {})),
            "maintenance": maintenance_items(sec.getsections("maintenance", []), nheads)}
