"""``helixhost estimate JOB --machine NAME [--no-preflight] [--workers N] [--json]``

Print time (revolutions x L / line rate, plus the printer's ramps), binder in ml (exact, from the
drop levels the driver will fire and the profile's drop volumes), sand (annulus x height: bound in
the parts and loose), per part and in total.  The preflight slices every revolution first and
stops at the first one that cannot be printed, naming it and its parts.
"""
from __future__ import annotations

import json
import sys

from .slice import CliError, add_model_args, guarded

PROG = "helixhost estimate"


def register(subparsers) -> None:
    p = subparsers.add_parser("estimate", help="a job's printing time, binder and sand, after a whole-job preflight",
                              description=__doc__.split("\n\n")[1] if __doc__ else None)
    add_model_args(p)
    p.add_argument("--no-preflight", action="store_true", help="time and sand only (no slicing, no binder)")
    p.add_argument("--workers", type=int, default=2, help="preflight worker processes (default 2)")
    p.add_argument("--accel", type=float, default=None, metavar="RPS2",
                   help="arm acceleration, turns/s^2 (default: the daemon's print.accel_rps2 default)")
    p.add_argument("--json", action="store_true", help="one JSON object instead of text")
    p.set_defaults(func=run)


def _estimate(args) -> int:
    from tqdm import tqdm
    from ..planning.estimate import PreflightError, estimate
    if not 1 <= args.workers <= 64:
        raise CliError(f"--workers {args.workers} is out of range 1..64")
    if args.revs is not None:
        raise CliError("--revs does not apply: the estimate covers the whole job")
    bar = tqdm(total=0, desc="preflight", unit="rev", file=sys.stderr, disable=args.json, leave=False)

    def progress(done, total):
        bar.total = total
        bar.update(done - bar.n)
    try:
        est = estimate(args.model if args.units == "mm" else _with_units(args), args.machine,
                       preflight=not args.no_preflight, workers=args.workers, accel_rps2=args.accel,
                       progress=progress)
    except PreflightError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: cancelled", file=sys.stderr)
        return 130
    except ValueError as e:
        if type(e).__name__ in ("MeshError", "PlacementError", "ConfigError", "SlicerError"):
            raise
        raise CliError(str(e)) from None
    finally:
        bar.close()
    if args.json:
        print(json.dumps(est.to_dict()))
    else:
        print("\n".join(est.lines_text()))
    return 0


def _with_units(args):
    from ..geometry.model import Job, Part, normalize_units
    from pathlib import Path
    p = Path(args.model)
    if p.suffix.lower() in (".yaml", ".yml") or str(p).startswith("builtin:"):
        raise CliError("--units applies to a bare mesh file; a job file gives units per part")
    return Job(name=p.stem, parts=[Part(p, normalize_units(args.units, str(p)))], source=str(p))


def run(args) -> int:
    return guarded(PROG, _estimate, args)
