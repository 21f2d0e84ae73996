"""``helixhost check-driver URL [--drive URL --drive-map NAME] [--yes]``: the conformance suite for an inkjet
driver board (``firmware_protocol/PROTOCOL.md``). Prints a pass/fail table with the spec section of each check.

Exit status: 0 every applicable check passed; 1 a check failed; 2 none failed but checks were skipped (those
that fire lines need ``--drive``: the suite turns the lead screw slowly forward, after you confirm or with
``--yes``); 3 the port could not be opened.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

PROG = "helixhost check-driver"


def register(subparsers) -> None:
    # no import of the suite here: it pulls numpy and the codecs, and every `helixhost --help` builds this parser
    p = subparsers.add_parser("check-driver", help="conformance suite for an inkjet driver board",
                              description=__doc__)
    p.add_argument("url", metavar="URL", help="the driver: socket://HOST:PORT or a serial device (/dev/ttyACM0, "
                                              "/dev/pts/N)")
    p.add_argument("--baudrate", type=int, default=3_000_000, help="serial baud rate (default 3000000)")
    p.add_argument("--drive", metavar="URL", help="the lead-screw drive (tcp://HOST:PORT or rtu://DEVICE?baudrate=N) "
                                                  "to move the encoder for the firing checks")
    p.add_argument("--drive-map", default="generic-cia402", metavar="NAME", help="drive map (config/drives)")
    p.add_argument("--jog-rps", type=float, default=0.05, help="lead-screw speed of the firing checks, turns/s "
                                                               "(default 0.05)")
    p.add_argument("--time-scale", type=float, default=1.0, help="simulated seconds per wall second of a "
                                                                 "helixhost-sim drive (1 for hardware)")
    p.add_argument("--lines-per-rev", type=int, default=10_000, help="lines_per_rev of the test jobs")
    p.add_argument("--yes", action="store_true", help="do not ask before turning the lead screw")
    p.add_argument("--only", metavar="CHECK[,CHECK]", help="run only these checks (the names of the result table's first column, "
                                                          "e.g. hello,status; an unknown name lists them all)")
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    p.set_defaults(func=run)


def _err(msg: str) -> int:
    print(f"{PROG}: {msg}", file=sys.stderr)
    return 3


def run(args) -> int:
    from ..qualify.driver import CHECK_NAMES, DriverSuite, exit_code, table
    from ..qualify.rawlink import RawLinkError
    only = None
    if args.only:
        only = [c.strip() for c in args.only.split(",") if c.strip()]
        bad = [c for c in only if c not in CHECK_NAMES]
        if bad:
            print(f"{PROG}: --only: unknown check(s) {', '.join(bad)}; known: {', '.join(CHECK_NAMES)}",
                  file=sys.stderr)
            return 2
    if not (0 < args.jog_rps <= 1.0):
        print(f"{PROG}: --jog-rps {args.jog_rps} must be in (0, 1] turns/s (slow: the arm moves)", file=sys.stderr)
        return 2
    if not (100 <= args.lines_per_rev <= 1_000_000):
        print(f"{PROG}: --lines-per-rev {args.lines_per_rev} must be 100..1000000", file=sys.stderr)
        return 2

    def confirm() -> bool:
        if args.yes:
            return True
        if not sys.stdin.isatty():
            print(f"{PROG}: the firing checks turn the lead screw at {args.jog_rps} turns/s; not asking without a "
                  f"terminal: pass --yes to allow it (skipping them now)", file=sys.stderr)
            return False
        a = input(f"The firing checks turn the lead screw of {args.drive} forward at {args.jog_rps} turns/s for about "
                  f"15 s. Is the machine clear and the print head safe to fire? [y/N] ")
        return a.strip().lower() in ("y", "yes")

    suite = DriverSuite(args.url, baudrate=args.baudrate, drive_url=args.drive, drive_map=args.drive_map,
                        lines_per_rev=args.lines_per_rev, jog_rps=args.jog_rps, time_scale=args.time_scale,
                        log=lambda s: print(s, file=sys.stderr, flush=True))
    try:
        import asyncio      # here, not at the top: every `helixhost --help` imports this module
        results = asyncio.run(suite.run(only, confirm))
    except RawLinkError as e:
        return _err(str(e))
    print(table(results))
    if args.json:
        Path(args.json).write_text(json.dumps({"url": args.url, "drive": args.drive,
                                               "results": [r.as_dict() for r in results]}, indent=1))
    return exit_code(results)
