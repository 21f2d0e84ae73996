"""``helixhost slice MODEL_OR_JOB --machine NAME --out DIR [--revs A:B] [--units U]``

Slices a model (mesh file, job .yaml or ``builtin:propeller``) and writes, per revolution n,
``rev_NNNNN.png`` (the flattened 1-bit image: x = line, y = 0 at the outermost nozzle, black =
binder) and ``rev_NNNNN_disk.png`` (the projection disk, downscaled).  Prints a summary.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

PROG = "helixhost slice"


class CliError(Exception):
    """A bad argument: the message says what to do."""


def add_model_args(p) -> None:
    p.add_argument("model", metavar="MODEL_OR_JOB",
                   help="mesh file (STL, OBJ, PLY, 3MF), job file (.yaml) or builtin:propeller")
    p.add_argument("--machine", "-m", default="helix-mini",
                   help="machine profile name or .yaml path (default: helix-mini)")
    p.add_argument("--units", "-u", default="mm",
                   help="units of a bare mesh file: mm (default), cm, m, inch")
    p.add_argument("--revs", metavar="A:B", default=None,
                   help="revolutions A to B-1 (like a Python slice; A: and :B allowed; a single N = just N); "
                        "default: all that hold material")


def parse_revs(text: str | None, available: range) -> range:
    """'A:B' / 'A:' / ':B' / 'N' -> a range clipped to ``available``; CliError when it holds nothing."""
    if text is None:
        return available
    t = text.strip()
    try:
        if ":" in t:
            a, b = t.split(":", 1)
            lo = int(a) if a.strip() else available.start
            hi = int(b) if b.strip() else available.stop
        else:
            lo = int(t)
            hi = lo + 1
    except ValueError:
        raise CliError(f"--revs {text!r} is not A:B with whole numbers (e.g. --revs 0:10)") from None
    if hi <= lo:
        raise CliError(f"--revs {text!r} is empty: B must be larger than A (A:B means A to B-1)")
    r = range(max(lo, available.start), min(hi, available.stop))
    if len(r) == 0:
        if not len(available):
            raise CliError(f"the model covers no print sample at all (no revolution holds material): it is "
                           f"smaller than the machine's print grid or outside its annulus; check --units "
                           f"(a model in metres or inches needs --units m / --units inch)")
        raise CliError(f"--revs {text!r} holds no material; the model's revolutions are "
                       f"{available.start}:{available.stop}")
    return r


def load_model(args):
    """(machine, prepared model, slicer) for the CLI; raises the library's errors as they are."""
    from ..geometry.machine import Machine
    from ..geometry.model import prepare
    from ..geometry.slicer import HelixSlicer
    machine = Machine.load(args.machine)
    pm = prepare(args.model, machine, units=args.units)
    slicer = HelixSlicer(pm.mesh, machine)
    slicer.name = pm.name
    return machine, pm, slicer


def one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


def guarded(prog: str, func, args) -> int:
    """Run func(args); print a one-line error (no traceback) for bad input and return 2."""
    from ..config import ConfigError
    from ..geometry.model import MeshError, PlacementError
    try:
        from ..geometry.slicer import SlicerError
    except ImportError:                      # pragma: no cover - the slicer always ships
        SlicerError = MeshError
    try:
        return func(args)
    except CliError as e:
        print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
    except MeshError as e:
        print(f"{prog}: error: bad model: {one_line(e)}", file=sys.stderr)
    except PlacementError as e:
        print(f"{prog}: error: model {args.model} {one_line(e)}", file=sys.stderr)
    except ConfigError as e:
        print(f"{prog}: error: configuration: {one_line(e)}", file=sys.stderr)
    except SlicerError as e:
        print(f"{prog}: error: cannot slice: {one_line(e)}", file=sys.stderr)
    except OSError as e:
        print(f"{prog}: error: {e.strerror or e}: {e.filename or ''}; check the output path and its "
              f"permissions", file=sys.stderr)
    return 2


def register(subparsers) -> None:
    p = subparsers.add_parser("slice", help="slice a model into per-revolution images",
                              description=__doc__.split("\n\n")[1] if __doc__ else None)
    add_model_args(p)
    p.add_argument("--out", "-o", required=True, metavar="DIR", help="folder for the images (created)")
    p.add_argument("--disk-size", type=int, default=1024, metavar="PX",
                   help="size of the projection disk images in pixels (0: none; default 1024)")
    p.set_defaults(func=run)


def _slice(args) -> int:
    from tqdm import tqdm
    from ..geometry.images import write_revolution
    if args.disk_size < 0 or args.disk_size > 8192:
        raise CliError(f"--disk-size {args.disk_size} is out of range; use 0 (no disk images) .. 8192")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out} exists and is not a folder; give a folder for the images")
    t0 = time.perf_counter()
    machine, pm, slicer = load_model(args)
    t_load = time.perf_counter() - t0
    revs = parse_revs(args.revs, slicer.revolutions)
    out.mkdir(parents=True, exist_ok=True)
    t1 = time.perf_counter()
    t_slice = t_write = 0.0
    covered = 0
    bar = tqdm(revs, desc="slicing", unit="rev", file=sys.stderr, disable=len(revs) < 5, leave=False)
    for n in bar:
        ts = time.perf_counter()
        cov = slicer.coverage(n)
        t_slice += time.perf_counter() - ts
        covered += int(cov.sum())
        tw = time.perf_counter()
        write_revolution(out, n, cov, machine, disk_size=args.disk_size)
        t_write += time.perf_counter() - tw
    bar.close()
    total = time.perf_counter() - t0
    zlo, zhi = pm.z_range_mm
    print(f"sliced {pm.name} for {machine.summary()}")
    for line in pm.report.lines():
        print(f"  {line}")
    print(f"  model z {zlo:.2f}..{zhi:.2f} mm: revolutions {slicer.revolutions.start}.."
          f"{slicer.revolutions.stop - 1} ({len(slicer.revolutions)}); wrote {revs.start}..{revs.stop - 1} "
          f"({len(revs)}) to {out}")
    per = t_slice / max(len(revs), 1)
    print(f"  time {total:.2f} s: load+repair {t_load:.2f} s, slicing {t_slice:.2f} s ({per * 1000:.1f} ms/rev vs "
          f"{machine.rev_period_s * 1000:.0f} ms/rev of printing), writing images {t_write:.2f} s; "
          f"{covered:,} (line, nozzle) samples covered")
    return 0


def run(args) -> int:
    return guarded(PROG, _slice, args)
