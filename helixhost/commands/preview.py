"""``helixhost preview MODEL_OR_JOB --machine NAME --out FILE.png``: one overview picture to check
before printing: the helical slices in 3-D, labelled with model, machine, revolutions and z range."""
from __future__ import annotations

import sys
import time
from pathlib import Path

from .slice import CliError, add_model_args, guarded, load_model, parse_revs

PROG = "helixhost preview"


def register(subparsers) -> None:
    p = subparsers.add_parser("preview", help="render an overview picture of the sliced model",
                              description=__doc__)
    add_model_args(p)
    p.add_argument("--out", "-o", required=True, metavar="FILE.png", help="picture to write (.png)")
    p.add_argument("--size", default="1200x900", metavar="WxH", help="picture size (default 1200x900)")
    p.add_argument("--max-revs", type=int, default=40, help="revolutions drawn at most (evenly spread)")
    p.set_defaults(func=run)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise CliError(f"--size {text!r} is not WxH in pixels (e.g. --size 1200x900)") from None
    if not (200 <= w <= 8000 and 200 <= h <= 8000):
        raise CliError(f"--size {text!r} is out of range; width and height must be 200..8000 pixels")
    return w, h


def _preview(args) -> int:
    from ..geometry.images import preview_image
    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise CliError(f"--out {out} must end in .png")
    if out.is_dir():
        raise CliError(f"--out {out} is a folder; give a file name ending in .png")
    size = _size(args.size)
    if not 1 <= args.max_revs <= 1000:
        raise CliError(f"--max-revs {args.max_revs} is out of range 1..1000")
    t0 = time.perf_counter()
    machine, pm, slicer = load_model(args)
    revs = parse_revs(args.revs, slicer.revolutions)
    im = preview_image(slicer, revs=revs, size=size, max_revs=args.max_revs, name=pm.name, machine=machine)
    out.parent.mkdir(parents=True, exist_ok=True)
    im.save(out)
    print(f"preview of {pm.name} on {machine.name}: revolutions {revs.start}..{revs.stop - 1}, "
          f"z {pm.z_range_mm[0]:.2f}..{pm.z_range_mm[1]:.2f} mm -> {out} ({time.perf_counter() - t0:.2f} s)")
    for line in pm.report.lines():
        print(f"  {line}")
    return 0


def run(args) -> int:
    return guarded(PROG, _preview, args)
