"""``helixhost check-drive URL --map NAME [--yes]``: commission a lead-screw servo drive against its drive map
(``firmware_protocol/DRIVES.md``): the map, the CiA 402 state machine, then (after you confirm, or ``--yes``) a slow
jog that measures word order, direction, scaling, following error, quick stop and the communication watchdog.
Corrections of the map are printed as a diff.

Exit status: 0 all checks passed; 1 a check failed (see the diff); 2 motion checks skipped (not confirmed);
3 the map could not be loaded.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

PROG = "helixhost check-drive"


def register(subparsers) -> None:
    p = subparsers.add_parser("check-drive", help="commission a servo drive against its drive map",
                              description=__doc__)
    p.add_argument("url", metavar="URL", help="the drive: tcp://HOST:PORT or rtu://DEVICE?baudrate=N")
    p.add_argument("--map", required=True, metavar="NAME", help="drive map name (config/drives) or .yaml path")
    p.add_argument("--jog-rps", type=float, default=0.1, help="jog speed in lead-screw turns/s (default 0.1)")
    p.add_argument("--jog-s", type=float, default=2.0, help="jog duration in seconds (default 2)")
    p.add_argument("--watchdog-wait", type=float, default=3.0, help="seconds the host stays quiet for the "
                                                                    "watchdog check (default 3)")
    p.add_argument("--time-scale", type=float, default=1.0, help="simulated seconds per wall second of a "
                                                                 "helixhost-sim drive (1 for hardware)")
    p.add_argument("--yes", action="store_true", help="do not ask before moving the lead screw")
    p.add_argument("--json", metavar="FILE", help="also write the findings and the diff as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..config import ConfigError
    from ..qualify.drive import DriveCommissioning, exit_code, table
    if not 0 < args.jog_rps <= 1.0:
        print(f"{PROG}: --jog-rps {args.jog_rps} must be in (0, 1] turns/s (a slow jog)", file=sys.stderr)
        return 2
    if not 0.5 <= args.jog_s <= 30:
        print(f"{PROG}: --jog-s {args.jog_s} must be 0.5..30 s", file=sys.stderr)
        return 2
    try:
        comm = DriveCommissioning(args.url, args.map, jog_rps=args.jog_rps, jog_s=args.jog_s,
                                  watchdog_wait_s=args.watchdog_wait, time_scale=args.time_scale,
                                  log=lambda s: print(s, file=sys.stderr, flush=True))
    except (ConfigError, OSError) as e:
        print(f"{PROG}: cannot load the drive map {args.map!r}: {e}", file=sys.stderr)
        return 3

    def confirm() -> bool:
        if args.yes:
            return True
        if not sys.stdin.isatty():
            print(f"{PROG}: the motion checks turn the lead screw; not asking without a terminal: pass --yes "
                  f"(skipping them now)", file=sys.stderr)
            return False
        a = input(f"The next checks move the lead screw (at most {args.jog_rps} turns/s for {args.jog_s:g} s, then a "
                  f"quick stop) and leave the drive enabled for {args.watchdog_wait:g} s without commands. Is the "
                  f"machine clear? [y/N] ")
        return a.strip().lower() in ("y", "yes")

    import asyncio      # here, not at the top: every `helixhost --help` imports this module
    findings = asyncio.run(comm.run(confirm))
    print(table(findings))
    d = comm.diff()
    if d:
        print("\nsuggested map changes:\n" + d)
    if args.json:
        Path(args.json).write_text(json.dumps({"url": args.url, "map": str(comm.path),
                                               "findings": [f.as_dict() for f in findings], "diff": d}, indent=1))
    return exit_code(findings)
