"""``helixhost calibrate``: calibration jobs and corrections from their readings (issue 14).

    helixhost calibrate nozzle-check|head-align|density-ladder|coupon --machine NAME --out DIR
    helixhost calibrate apply nozzle-check   --machine NAME --missing 17,403 [--restored 5] [--write]
    helixhost calibrate apply head-align     --machine NAME --seam 1:-2:1 [--seam 2:0:0] [--write]
    helixhost calibrate apply density-ladder --machine NAME (--step I [--job FILE] | --fill X) [--write]
    helixhost calibrate apply coupon         --machine NAME plate_x=60.3 hole_4=3.7 ... [--write]

``apply`` shows the change as a diff of the profile and validates it; ``--write`` stores it, with the old
values in ``<profile>.history.yaml`` beside it.
"""
from __future__ import annotations

import argparse
import sys

KINDS = ("nozzle-check", "head-align", "density-ladder", "coupon")


def _ints(s: str) -> list[int]:
    try:
        return [int(x) for x in s.replace(" ", "").split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r}: give nozzle numbers separated by commas, e.g. 17,403") from None


def _seam(s: str) -> tuple[int, int, int]:
    try:
        a, b, c = (int(x) for x in s.split(":"))
        return a, b, c
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r}: give SEAM:ANGLE_INDEX:RADIUS_INDEX, e.g. 1:-2:1") from None


def register(sub) -> None:
    p = sub.add_parser("calibrate", help="calibration jobs (nozzle check, head alignment, density ladder, coupon) "
                                         "and corrections from their readings",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ks = p.add_subparsers(dest="kind", metavar="KIND")
    for k in KINDS:
        q = ks.add_parser(k, help=f"write the {k} job and its sheet")
        q.add_argument("--machine", default="helix-mini", help="machine profile name or .yaml path")
        q.add_argument("--out", default=f"calibration-{k}", help="output folder (default calibration-KIND)")
        q.set_defaults(func=run_generate)
    a = ks.add_parser("apply", help="enter readings: compute, show and (with --write) store the new profile values")
    ak = a.add_subparsers(dest="apply_kind", metavar="KIND")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--machine", default="helix-mini", help="machine profile name or .yaml path (the file written)")
    common.add_argument("--write", action="store_true", help="store the change (default: only show it)")
    q = ak.add_parser("nozzle-check", parents=[common], help="nozzles seen missing -> nozzles_out")
    q.add_argument("--missing", type=_ints, default=[], help="nozzle numbers whose dash is missing")
    q.add_argument("--restored", type=_ints, default=[], help="nozzles working again (leave nozzles_out)")
    q = ak.add_parser("head-align", parents=[common], help="best vernier / block index per seam -> phase_deg, radius_mm")
    q.add_argument("--seam", type=_seam, action="append", default=[], metavar="SEAM:ANGLE:RADIUS")
    q = ak.add_parser("density-ladder", parents=[common], help="the chosen ladder block -> binder_fill")
    q.add_argument("--step", type=int, default=None, help="block number, 1 = the leanest (with the pin)")
    q.add_argument("--fill", type=float, default=None, help="or the binder fill itself")
    q.add_argument("--job", default=None, help="the density-ladder.yaml that was printed (its fills)")
    q = ak.add_parser("coupon", parents=[common], help="caliper values -> bleed and scale (least squares)")
    q.add_argument("readings", nargs="*", metavar="NAME=MM")
    q.add_argument("--features", default=None, help="coupon-features.yaml of the printed coupon (default: the "
                                                    "standard coupon)")
    for q in ak.choices.values():
        q.set_defaults(func=run_apply)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    a.set_defaults(func=lambda args: (a.print_help(), 2)[1])


def run_generate(args) -> int:
    from ..calibration.jobs import generate
    from ..geometry.machine import Machine
    machine = Machine.load(args.machine)
    try:
        job = generate(args.kind, machine, args.out)
    except ValueError as e:
        print(f"helixhost calibrate {args.kind}: {e}", file=sys.stderr)
        return 2
    print(f"{args.kind} for {machine.name}: job {job.job_file} (print it like any job: helixhost job submit "
          f"{job.job_file} --start)")
    print(f"sheet: {job.sheet_txt} and {job.sheet_png}")
    print()
    print(job.sheet_txt.read_text(), end="")
    return 0


def _readings(items) -> dict:
    out = {}
    for it in items:
        name, sep, val = it.partition("=")
        if not sep:
            raise ValueError(f"{it!r}: give NAME=MM, e.g. plate_x=60.31")
        try:
            out[name.strip()] = float(val)
        except ValueError:
            raise ValueError(f"{it!r}: {val!r} is not a number of millimetres") from None
    return out


def run_apply(args) -> int:
    from ..calibration import apply as ap
    from ..config import ConfigError
    from ..geometry.machine import Machine
    machine = Machine.load(args.machine)
    kind = args.apply_kind
    notes, fit = [], None
    try:
        if kind == "nozzle-check":
            if not args.missing and not args.restored:
                raise ConfigError("give --missing N,N,... (and/or --restored N,...) as read off the nozzle check")
            readings = {"missing": args.missing, "restored": args.restored}
            changes = ap.nozzle_check(machine, args.missing, args.restored)
        elif kind == "head-align":
            if not args.seam:
                raise ConfigError("give --seam SEAM:ANGLE_INDEX:RADIUS_INDEX for each seam, read off the head-align print")
            readings = {"seams": [list(s) for s in args.seam]}
            changes = ap.head_align(machine, args.seam)
        elif kind == "density-ladder":
            readings = {"step": args.step, "fill": args.fill, "job": args.job}
            changes, notes = ap.density_ladder(machine, args.step, args.fill, args.job)
        else:
            readings = _readings(args.readings)
            if not readings:
                raise ConfigError("give the caliper readings as NAME=MM (names on the coupon sheet)")
            feats = None
            if args.features:
                import yaml
                from pathlib import Path
                raw = yaml.safe_load(Path(args.features).read_text())
                feats = {k: (float(v["nominal_mm"]), v["kind"], v["axis"], v.get("where", "")) for k, v in raw.items()}
            changes, notes, fit = ap.coupon(machine, readings, feats)
        pl = ap.plan(machine, kind, changes, readings, notes, fit)
    except (ConfigError, ValueError) as e:
        print(f"helixhost calibrate apply {kind}: {e}", file=sys.stderr)
        return 2
    for n in pl.notes:
        print(n)
    if not pl.changes:
        print(f"{pl.profile}: nothing to change")
        return 0
    for c in pl.changes:
        print(f"  {c.key}: {c.old} -> {c.new}")
    print(pl.diff, end="")
    if not pl.kept_layout:
        print("(the profile's layout could not be edited in place: it is written out plainly; the old file is kept "
              "in the history)")
    if not args.write:
        print(f"validated; not written (add --write to store it in {pl.profile})")
        return 0
    ap.write(pl)
    print(f"written {pl.profile}; old values in {ap.history_path(pl.profile)}. Jobs already printing keep the "
          f"profile they started with; the daemon reads it when it starts (restart it to use the new values)")
    if kind == "nozzle-check":                   # each head's health history (issue 23)
        from ..host.headhealth import record_from_cli
        print(record_from_cli(machine, pl.changes[0].new))
    return 0
