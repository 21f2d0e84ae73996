"""Corrections from the operator's readings: ``helixhost calibrate apply KIND --machine NAME ...``.

Every kind turns readings into changes of the machine profile, then :func:`plan` makes the new profile
text (the file's comments and layout are kept: only the changed values are edited, and the edit is
checked by parsing it back; where that is not possible the profile is written out plainly), validates it
like any profile (``Machine.from_dict``: typed, bounded, unknown keys refused) and shows it as a unified
diff.  :func:`write` stores it and appends the old values, the readings and the whole old file to a dated
history beside the profile (``<name>.history.yaml``).

A job already printing never changes: the daemon reads the profile once when it starts, and every job's
slicing workers get their own copy of it (``RevolutionPipeline`` passes ``machine.to_dict()`` when the job
starts), so a written profile takes effect for jobs started after the daemon is restarted.
"""
from __future__ import annotations

import copy
import datetime as _dt
import difflib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from ..config import ConfigError

__all__ = ["Change", "Plan", "nozzle_check", "head_align", "density_ladder", "coupon_fit", "plan", "write",
           "history_path", "CouponFit"]


@dataclass
class Change:
    path: tuple            # ("binder_fill",), ("heads", 1, "phase_deg"), ("compensation", "scale_xy"), ...
    old: object
    new: object

    @property
    def key(self) -> str:
        out = ""
        for p in self.path:
            out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
        return out


@dataclass
class Plan:
    profile: Path
    kind: str
    changes: list
    old_text: str
    new_text: str
    readings: dict
    notes: list = field(default_factory=list)
    kept_layout: bool = True
    fit: dict | None = None

    @property
    def diff(self) -> str:
        return "".join(difflib.unified_diff(self.old_text.splitlines(True), self.new_text.splitlines(True),
                                            fromfile=str(self.profile), tofile=f"{self.profile} (new)"))


# ---------------------------------------------------------------------------- kinds -> changes
def nozzle_check(machine, missing=(), restored=()) -> list[Change]:
    N = machine.num_nozzles
    bad = [j for j in list(missing) + list(restored) if not 0 <= j < N]
    if bad:
        raise ConfigError(f"nozzle numbers {bad} are outside 0..{N - 1} of {machine.name}: read them off the "
                          f"nozzle-check sheet (head first + 10 * group + step)")
    both = set(missing) & set(restored)
    if both:
        raise ConfigError(f"nozzles {sorted(both)} are both --missing and --restored: give each once")
    old = sorted(machine.nozzles_out)
    new = sorted((set(old) | set(missing)) - set(restored))
    return [Change(("nozzles_out",), old, new)] if new != old else []


def head_align(machine, readings) -> list[Change]:
    """readings: [(seam, angle_index, radius_index)] from the head-align sheet (seams counted from 1).

    The vernier at a seam measures the outer head against the inner one as printed, so a correction of a
    head carries on to every head outside it: the heads' corrections are summed outwards from head 0."""
    from .jobs import seams
    sm = {s["seam"]: s for s in seams(machine)}
    L = machine.lines_per_rev
    dphi = {h.index: 0.0 for h in machine.heads}
    dr = {h.index: 0.0 for h in machine.heads}
    seen = set()
    for seam, ai, ri in readings:
        if seam not in sm:
            raise ConfigError(f"seam {seam} does not exist on {machine.name}: seams are "
                              f"{', '.join(map(str, sm)) or '(none: one head)'}, counted from the axis outwards")
        if seam in seen:
            raise ConfigError(f"seam {seam} is given twice: give one reading per seam")
        seen.add(seam)
        ov = sm[seam]["overlap_nozzles"]
        if not -10 <= ai <= 10 or not -ov <= ri <= 10:
            raise ConfigError(f"seam {seam}: angle index {ai} / radius index {ri} outside the printed range "
                              f"(angle -10..10, radius {-ov}..10); if the best is at an end, apply it and print "
                              f"head-align again")
        outer = sm[seam]["outer"]
        dphi[outer] = -ai * 360.0 / L
        dr[outer] = -ri * machine.heads[outer].pitch_mm
    order = sorted(machine.heads, key=lambda h: h.radius_mm)
    out = []
    acc_phi = acc_r = 0.0
    raw_heads = machine.to_dict().get("heads", [])
    for h in order:
        acc_phi += dphi[h.index]
        acc_r += dr[h.index]
        raw = raw_heads[h.index]
        if acc_phi:
            old = float(raw.get("phase_deg", 0.0))
            out.append(Change(("heads", h.index, "phase_deg"), old, round(old + acc_phi, 6)))
        if acc_r:
            old = float(raw["radius_mm"])
            out.append(Change(("heads", h.index, "radius_mm"), old, round(old + acc_r, 5)))
    return out


def density_ladder(machine, step: int | None = None, fill: float | None = None, job=None) -> tuple[list[Change], list[str]]:
    notes = []
    if (step is None) == (fill is None):
        raise ConfigError("give the ladder block you picked (--step I, counted from 1 at the pin) or the fill itself "
                          "(--fill X), one of them")
    if step is not None:
        if job is not None:
            from ..geometry.pattern import GridPattern
            pat = GridPattern.load(job)
            if pat.kind != "density-ladder":
                raise ConfigError(f"{job}: is a {pat.kind} pattern, not a density ladder")
            fills = list(pat.info["fills"])
        else:
            from .jobs import ladder_fills
            fills = ladder_fills(machine)
            notes.append(f"fills of the default ladder for binder_fill {machine.binder_fill}: {fills} "
                         f"(give --job FILE if the ladder was printed from another profile)")
        if not 1 <= step <= len(fills):
            raise ConfigError(f"--step {step}: the ladder has blocks 1..{len(fills)}")
        fill = fills[step - 1]
    if not 0 < fill <= 1:
        raise ConfigError(f"binder fill {fill} out of range: > 0 and <= 1")
    old = machine.binder_fill
    return ([Change(("binder_fill",), old, round(float(fill), 4))] if round(fill, 4) != old else []), notes


@dataclass
class CouponFit:
    axis: str
    n: int
    scale_measured: float       # g: printed size / nominal, as printed with the current profile
    bleed_excess_mm: float      # e: how far surfaces still sit outwards (+) / inwards (-) per side
    scale_se: float
    bleed_se: float
    rms_mm: float
    max_mm: float
    worst: str
    residuals: dict

    def line(self) -> str:
        q = (f"{self.n} readings, residual RMS {self.rms_mm:.3f} mm, max {self.max_mm:.3f} mm ({self.worst})"
             if self.n > 2 else f"{self.n} readings: exactly determined, no check of the fit (measure more)")
        return (f"{self.axis}: printed/nominal {self.scale_measured:.5f} +- {self.scale_se:.5f}, surfaces "
                f"{self.bleed_excess_mm:+.3f} +- {self.bleed_se:.3f} mm per side; {q}")


def coupon_fit(readings: dict, features: dict, axis: str) -> CouponFit | None:
    """Least squares M = g * D + 2 * sigma * e over the readings of one axis (sigma +1 outer, -1 inner)."""
    rows = [(name, features[name]) for name in readings if features[name][2] == axis]
    if not rows:
        return None
    D = np.array([f[0] for _, f in rows])
    sg = np.array([1.0 if f[1] == "outer" else -1.0 for _, f in rows])
    M = np.array([readings[name] for name, _ in rows])
    A = np.stack([D, 2 * sg], axis=1)
    if len(rows) < 2 or np.linalg.matrix_rank(A) < 2:
        raise ConfigError(f"coupon {axis}: need at least two readings of different sizes (or an outer and an inner "
                          f"feature) to tell scale from bleed; got {', '.join(n for n, _ in rows)}")
    sol, *_ = np.linalg.lstsq(A, M, rcond=None)
    res = M - A @ sol
    dof = len(rows) - 2
    s2 = float(res @ res / dof) if dof > 0 else 0.0
    cov = s2 * np.linalg.inv(A.T @ A)
    wi = int(np.argmax(np.abs(res)))
    return CouponFit(axis, len(rows), float(sol[0]), float(sol[1]), float(math.sqrt(cov[0, 0])),
                     float(math.sqrt(cov[1, 1])), float(math.sqrt(np.mean(res ** 2))), float(abs(res[wi])),
                     rows[wi][0], {n: round(float(r), 4) for (n, _), r in zip(rows, res)})


def coupon(machine, readings: dict, features: dict | None = None) -> tuple[list[Change], list[str], dict]:
    from .jobs import coupon_features
    feats = features or coupon_features()
    unknown = [k for k in readings if k not in feats]
    if unknown:
        raise ConfigError(f"unknown coupon reading(s) {', '.join(unknown)}; the coupon's features are: "
                          f"{', '.join(feats)}")
    bad = [k for k, v in readings.items() if not (0.2 * feats[k][0] < v < 5 * feats[k][0])]
    if bad:
        raise ConfigError(f"coupon reading(s) {', '.join(f'{k}={readings[k]}' for k in bad)} are far from their "
                          f"nominal size ({', '.join(f'{k} {feats[k][0]}' for k in bad)} mm): measure in mm")
    c = machine.compensation
    changes, notes, fit = [], [], {}
    for axis, sk, bk in (("xy", "scale_xy", "bleed_xy_mm"), ("z", "scale_z", "bleed_z_mm")):
        f = coupon_fit(readings, feats, axis)
        if f is None:
            notes.append(f"{axis}: no readings, {sk} and {bk} left as they are")
            continue
        notes.append(f.line())
        s_old, b_old = getattr(c, sk), getattr(c, bk)
        s_new = s_old / f.scale_measured
        b_new = b_old + f.bleed_excess_mm * s_old / f.scale_measured
        if not 0.8 <= s_new <= 1.25:
            raise ConfigError(f"coupon {axis}: the fit asks for {sk} {s_new:.4f}, outside 0.8..1.25: check the "
                              f"readings (units, which feature is which: see the coupon sheet)")
        if b_new < 0:
            notes.append(f"{axis}: the surfaces sit {-b_new:.3f} mm inside the model even without bleed "
                         f"compensation; the compensation only erodes, so {bk} is set to 0 (check the sand's "
                         f"binder fill and the machine's drop volumes)")
            b_new = 0.0
        if b_new > 5.0:
            raise ConfigError(f"coupon {axis}: the fit asks for {bk} {b_new:.3f} mm (> 5): check the readings")
        fit[axis] = {"scale_measured": round(f.scale_measured, 6), "bleed_excess_mm": round(f.bleed_excess_mm, 4),
                     "rms_mm": round(f.rms_mm, 4), "max_mm": round(f.max_mm, 4), "readings": f.n,
                     "residuals_mm": f.residuals}
        for k, old, new, nd in ((sk, s_old, s_new, 5), (bk, b_old, b_new, 4)):
            if round(new, nd) != round(old, nd):
                changes.append(Change(("compensation", k), old, round(new, nd)))
    notes.append(f"bleed acts on the print grid: in xy it takes effect in steps of about one nozzle pitch "
                 f"({machine.heads[0].pitch_mm} mm), in z of one layer ({machine.layer_mm} mm) where it is below that")
    return changes, notes, fit


# ---------------------------------------------------------------------------- the profile file
def _fmt(v) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(float(f"{v:.10g}"))
    return str(v)


def _apply(data: dict, changes) -> dict:
    d = copy.deepcopy(data)
    for ch in changes:
        node = d
        for p in ch.path[:-1]:
            if isinstance(p, str) and p not in node:
                node[p] = {}
            node = node[p]
        node[ch.path[-1]] = ch.new
    return d


def _edit_text(text: str, changes) -> str | None:
    """The profile text with only the changed values edited; None where its layout is not the usual one."""
    lines = text.splitlines(True)
    for ch in changes:
        p = ch.path
        if len(p) == 1:
            rx = re.compile(rf"^({re.escape(p[0])}:[ \t]*)([^#\n]*?)([ \t]*(#.*)?)$")
            hits = [i for i, ln in enumerate(lines) if rx.match(ln.rstrip("\n"))]
            if len(hits) > 1:
                return None
            if not hits:
                if lines and not lines[-1].endswith("\n"):
                    lines[-1] += "\n"
                lines.append(f"{p[0]}: {_fmt(ch.new)}\n")
                continue
            i = hits[0]
            m = rx.match(lines[i].rstrip("\n"))
            if m.group(2).strip() in ("", "|", ">"):
                return None                                    # a block value: not edited in place
            lines[i] = f"{m.group(1)}{_fmt(ch.new)}{m.group(3)}\n"
        elif p[0] == "heads" and len(p) == 3:
            try:
                h0 = next(i for i, ln in enumerate(lines) if re.match(r"^heads:\s*(#.*)?$", ln))
            except StopIteration:
                return None
            items = [i for i in range(h0 + 1, len(lines)) if re.match(r"^\s+-\s*\{.*\}\s*(#.*)?$", lines[i])]
            if p[1] >= len(items):
                return None
            i = items[p[1]]
            rx = re.compile(rf"(\b{re.escape(p[2])}:\s*)([-+0-9.eE]+)")
            if rx.search(lines[i]):
                lines[i] = rx.sub(lambda m: m.group(1) + _fmt(ch.new), lines[i], count=1)
            else:
                lines[i] = re.sub(r"\}", f", {p[2]}: {_fmt(ch.new)}}}", lines[i], count=1)
        elif p[0] == "compensation" and len(p) == 2:
            top = [i for i, ln in enumerate(lines) if re.match(r"^compensation:", ln)]
            if len(top) > 1:
                return None
            if not top:
                if lines and not lines[-1].endswith("\n"):
                    lines[-1] += "\n"
                lines += ["compensation:           # bleed and shrink (helixhost calibrate apply coupon)\n"]
                top = [len(lines) - 1]
            i0 = top[0]
            if not re.match(r"^compensation:\s*(#.*)?$", lines[i0]):
                return None                                    # flow style: not edited in place
            j = i0 + 1
            found = None
            end = i0 + 1                                       # after the section's last line
            while j < len(lines) and (lines[j].startswith((" ", "\t")) or not lines[j].strip()):
                if re.match(rf"^\s+{re.escape(p[1])}:", lines[j]):
                    found = j
                if lines[j].strip():
                    end = j + 1
                j += 1
            if found is not None:
                m = re.match(r"^(\s+[A-Za-z_]+:[ \t]*)([^#\n]*?)([ \t]*(#.*)?)$", lines[found].rstrip("\n"))
                lines[found] = f"{m.group(1)}{_fmt(ch.new)}{m.group(3)}\n"
            else:
                lines.insert(end, f"  {p[1]}: {_fmt(ch.new)}\n")
        else:
            return None
    return "".join(lines)


def plan(machine, kind: str, changes, readings: dict, notes=(), fit=None) -> Plan:
    """The new profile (text, diff), validated; nothing is written."""
    from ..geometry.machine import Machine
    path = Path(machine.source)
    if not path.is_file():
        raise ConfigError(f"{machine.name}: its profile file {machine.source!r} is not a file; give --machine PATH")
    old_text = path.read_text(encoding="utf-8")
    data = yaml.safe_load(old_text)
    want = _apply(data, changes)
    new_text = _edit_text(old_text, changes) if changes else old_text
    kept = True
    if new_text is None or yaml.safe_load(new_text) != want:
        kept = False
        new_text = (f"# {path.name}: written by helixhost calibrate apply {kind} (the old file, with its comments, "
                    f"is in {history_path(path).name})\n" + yaml.safe_dump(want, sort_keys=False))
    Machine.from_dict(yaml.safe_load(new_text), source=f"{path} (new)")          # validated like any profile
    return Plan(path, kind, list(changes), old_text, new_text, dict(readings), list(notes), kept, fit)


def history_path(profile: Path) -> Path:
    return profile.with_name(profile.stem + ".history.yaml")


def write(pl: Plan, now: _dt.datetime | None = None) -> Path:
    """Write the new profile; the old values, the readings and the old file go to the dated history first."""
    if not pl.changes:
        return pl.profile
    now = now or _dt.datetime.now(_dt.timezone.utc)
    hp = history_path(pl.profile)
    hist = []
    if hp.exists():
        hist = yaml.safe_load(hp.read_text(encoding="utf-8")) or []
        if not isinstance(hist, list):
            raise ConfigError(f"{hp}: the calibration history is not a list; move it aside and apply again")
    hist.append({"date": now.strftime("%Y-%m-%dT%H:%M:%SZ"), "kind": pl.kind,
                 "readings": {str(k): v for k, v in pl.readings.items()},
                 "changes": [{"key": c.key, "old": c.old, "new": c.new} for c in pl.changes],
                 **({"fit": pl.fit} if pl.fit else {}),
                 "old_profile": pl.old_text})
    tmp = hp.with_suffix(".tmp")
    tmp.write_text("# calibration history of " + pl.profile.name + ": newest last\n"
                   + yaml.safe_dump(hist, sort_keys=False, allow_unicode=True), encoding="utf-8")
    tmp.replace(hp)
    tmp = pl.profile.with_suffix(".yaml.tmp")
    tmp.write_text(pl.new_text, encoding="utf-8")
    tmp.replace(pl.profile)
    return pl.profile
