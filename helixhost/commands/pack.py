"""``helixhost pack PART [PART ...] --machine NAME [--copies N] [--gap MM] [--rotate none|z|free] --out job.yaml``

Arranges the parts in the machine's printable annulus as low as possible (then in the smallest
sweep), at least ``--gap`` mm apart by true surface distance, none interlocked, and writes an
ordinary job file (file, translate_mm, rotate_deg per copy) for ``slice``, ``preview`` and the
daemon, plus a picture of the packed build next to it (``job.png``).  ``PART`` is a mesh file or
``builtin:propeller``, optionally ``PART:N`` for N copies and ``PART:N:UNITS`` (mm, cm, m, inch).
"""
from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path

from .slice import CliError, guarded

PROG = "helixhost pack"


def register(subparsers) -> None:
    p = subparsers.add_parser("pack", help="pack parts into the build volume and write a job file",
                              description=__doc__.split("\n\n")[1] if __doc__ else None)
    p.add_argument("parts", nargs="+", metavar="PART", help="mesh file, PART:N (N copies) or PART:N:UNITS")
    p.add_argument("--machine", "-m", default="helix-mini", help="machine profile name or .yaml path")
    p.add_argument("--copies", "-n", type=int, default=1, help="copies of each PART without :N (default 1)")
    p.add_argument("--units", "-u", default="mm", help="units of parts without :N:UNITS (default mm)")
    p.add_argument("--gap", type=float, default=3.0, help="least distance between parts, mm (default 3)")
    p.add_argument("--rotate", choices=["none", "z", "free"], default="z",
                   help="none: keep the files' orientation; z: also turn about the vertical (default); "
                        "free: any 3-D orientation")
    p.add_argument("--cell", type=float, default=None, help="packing grid, mm (default: from the machine)")
    p.add_argument("--name", default=None, help="job name (default: the output file's name)")
    p.add_argument("--partial", action="store_true",
                   help="write the job with the parts that fit when not all do (default: refuse)")
    p.add_argument("--out", "-o", required=True, metavar="JOB.yaml", help="job file to write")
    p.set_defaults(func=run)


def _pack(args) -> int:
    from tqdm import tqdm
    from ..geometry.machine import Machine
    from ..planning.pack import PackCancelled, PackError, pack, pack_picture, parse_part_arg, write_job
    out = Path(args.out)
    if out.suffix.lower() not in (".yaml", ".yml"):
        raise CliError(f"--out {out} must end in .yaml (a job file)")
    if out.is_dir():
        raise CliError(f"--out {out} is a folder; give a job file name ending in .yaml")
    if not 1 <= args.copies <= 1000:
        raise CliError(f"--copies {args.copies} is out of range 1..1000")
    try:
        specs = [parse_part_arg(a, args.copies, args.units) for a in args.parts]
        machine = Machine.load(args.machine)
        total = sum(s.copies for s in specs)
        # Ctrl-C asks the packer to stop between parts (its cancel event), not with a KeyboardInterrupt raised
        # wherever the main thread is: trimesh's lazy optional imports catch BaseException, and a Ctrl-C that
        # landed in one was lost (CI: the pack ran to its end and exited 2). A second Ctrl-C interrupts at once.
        # Installed before the progress bar shows: once "packing" is on the screen, Ctrl-C cancels.
        cancel = threading.Event()

        def on_sigint(signum, frame):
            cancel.set()
            signal.signal(signal.SIGINT, signal.default_int_handler)
        old = signal.signal(signal.SIGINT, on_sigint)
        bar = None
        try:
            bar = tqdm(total=total, desc="packing", unit="part", file=sys.stderr, disable=total < 5, leave=False)

            def progress(done, n, label):
                bar.update(done - bar.n)
            if cancel.is_set():                 # asked before the first part
                raise PackCancelled("packing cancelled")
            res = pack(specs, machine, gap_mm=args.gap, rotate=args.rotate, cell_mm=args.cell,
                       progress=progress, cancel=cancel, name=args.name or out.stem)
            if cancel.is_set():                 # asked after the last part's check: still nothing written
                raise PackCancelled("packing cancelled")
        finally:
            signal.signal(signal.SIGINT, old)
            if bar is not None:
                bar.close()
    except PackError as e:
        raise CliError(str(e)) from None
    except (KeyboardInterrupt, PackCancelled):
        print(f"{PROG}: cancelled; nothing written", file=sys.stderr)
        return 130
    s = res.summary()
    if res.unplaced and not args.partial:
        print(f"{PROG}: error: {len(res.unplaced)} of {total} parts do not fit {machine.name} "
              f"(annulus {machine.r_min_mm:.1f}..{machine.r_max_mm:.1f} mm, height {machine.build_height_mm:g} mm) "
              f"with a {args.gap:g} mm gap: {', '.join(res.unplaced)}. Pack fewer copies, a smaller gap, "
              f"--rotate free, a larger machine, or write what fits with --partial; nothing written",
              file=sys.stderr)
        return 2
    write_job(res, out)
    pic = pack_picture(res, out.with_suffix(".png"))
    print(f"packed {s['parts']} parts into {machine.name} in {s['seconds']:.1f} s: height {s['height_mm']:.1f} mm "
          f"(volume lower bound {s['volume_lower_bound_mm']:.1f} mm), density {s['density']:.3f}, "
          f"gap {s['gap_mm']:g} mm, rotate {s['rotate']} -> {out}, {pic}")
    if res.unplaced:
        print(f"  did not fit (left out): {', '.join(res.unplaced)}")
    return 0


def run(args) -> int:
    args.model = " ".join(args.parts)
    return guarded(PROG, _pack, args)
