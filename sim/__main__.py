"""``helixhost-sim``: the simulated machine in one process, one asyncio loop, one SimClock.

    helixhost-sim --modbus-port P [--drive-map NAME] [--time-scale X]
                  [--inkjet-port P | --inkjet-pty] [--record DIR] [--control-port P]
                  [--buffer-lines N] [--comm-timeout S] [--protocol-version 1.0|1.1|1.2]

The DriveSim is the Encoder of the inkjet driver (``helixsim.inkjet.InkjetSim``, when present).
When everything listens, one JSON line goes to stdout:
``{"ready": true, "modbus_port": P | null, "drive_url": "tcp://127.0.0.1:P" | "rtu:///dev/pts/M?baudrate=B", "inkjet_url": "socket://127.0.0.1:P" | "/dev/pts/N" | null, "inkjet_link": PATH | null,
"control_port": P | null, "pid": N, "drive_map": NAME, "time_scale": X}``.  SIGTERM / SIGINT (or the
control port's shutdown) stop it cleanly with exit status 0.
"""
from __future__ import annotations

import argparse
import asyncio
import inspect
import json
import logging
import os
import signal
import sys

from .clock import SimClock


def _port(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"port must be a number 0..65535, got {s!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0..65535 (0 = any free port), got {v}")
    return v


def _positive(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {s!r}") from None
    if not v > 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be > 0, got {s}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="helixhost-sim", description="The simulated helix printer: a CiA 402 "
                                "servo drive on Modbus TCP and the inkjet driver, on one simulated clock.")
    p.add_argument("--modbus-port", type=_port, default=None,
                   help="Modbus TCP port on 127.0.0.1 (0 = any); required unless --modbus-rtu-pty")
    p.add_argument("--modbus-rtu-pty", action="store_true",
                   help="serve the drive as Modbus RTU on a pty pair through a paced line (helixsim.rtu); "
                        "the ready line's drive_url is rtu:///dev/pts/M?baudrate=B")
    p.add_argument("--rtu-baudrate", type=int, default=115200, help="RTU line baud rate (default 115200)")
    p.add_argument("--drive-map", default="generic-cia402", help="drive map name or .yaml path")
    p.add_argument("--time-scale", type=_positive, default=1.0, help="simulated seconds per wall second")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--inkjet-port", type=_port, help="inkjet driver on TCP 127.0.0.1:P (socket:// url)")
    g.add_argument("--inkjet-pty", action="store_true", help="inkjet driver on a pseudo-terminal")
    p.add_argument("--inkjet-link", metavar="PATH",
                   help="with --inkjet-pty: keep PATH a symlink to the pty's slave, also across an unplug/replug "
                        "(control op unplug), as a udev rule keeps /dev/serial/by-id/...; the ready line's inkjet_link")
    p.add_argument("--record", metavar="DIR", help="the inkjet driver records fired lines into DIR")
    p.add_argument("--control-port", type=_port, help="JSON-lines control port on 127.0.0.1 (0 = any)")
    p.add_argument("--buffer-lines", type=int, default=None, help="inkjet driver line buffer size")
    p.add_argument("--drive-turns", type=float, default=0.0, metavar="T",
                   help="the drive's position at power-up, turns (an absolute multi-turn encoder that kept it "
                        "across a power cycle; default 0)")
    p.add_argument("--comm-timeout", type=float, default=1.0,
                   help="drive's Modbus comm watchdog in wall seconds (0 = off); default 1.0")
    p.add_argument("--protocol-version", choices=["1.0", "1.1", "1.2"], default=None,
                   help="the inkjet driver's firmware protocol; 1.0 = no drop tile, codec 1 only 1.1 = no idle STATUS period (default 1.2)")
    p.add_argument("--break", dest="breaks", action="append", default=[], metavar="NAME",
                   help="test switch: break ONE behaviour of the inkjet driver (repeatable); names: "
                        "see helixsim.inkjet.BREAKS (e.g. nak, host_lost, credits)")
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def _load_inkjet():
    try:
        from . import inkjet  # noqa: F401  (written by the data-path engineer)
    except ImportError as e:
        return None, str(e)
    return getattr(inkjet, "InkjetSim", None), None


async def run(args) -> int:
    from helixhost.config import ConfigError
    from .control import ControlServer
    from .drive import DriveSim

    clock = SimClock(args.time_scale)
    try:
        drive = DriveSim(clock, args.drive_map, comm_timeout_s=args.comm_timeout, start_turns=args.drive_turns)
    except ConfigError as e:
        print(f"helixhost-sim: {e}", file=sys.stderr)
        return 2
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    closers = []
    rtu_line = None
    drive_url = None
    if args.modbus_port is None and not args.modbus_rtu_pty:
        print("helixhost-sim: give --modbus-port P (Modbus TCP) or --modbus-rtu-pty (Modbus RTU)", file=sys.stderr)
        return 2
    if args.modbus_port is not None and args.modbus_rtu_pty:
        print("helixhost-sim: --modbus-port and --modbus-rtu-pty exclude each other: the drive has one link",
              file=sys.stderr)
        return 2
    try:
        if args.modbus_rtu_pty:
            from .rtu import RtuPtyLine
            try:
                rtu_line = RtuPtyLine(args.rtu_baudrate)
            except ValueError as e:
                print(f"helixhost-sim: --rtu-baudrate: {e}", file=sys.stderr)
                return 2
            drive_path, host_path = rtu_line.open()
            closers.append(rtu_line.close)
            await drive.serve_rtu(drive_path, args.rtu_baudrate)
            closers.append(drive.close)
            drive_url = f"rtu://{host_path}?baudrate={args.rtu_baudrate}"
        try:
            modbus_port = None if args.modbus_port is None else await drive.serve("127.0.0.1", args.modbus_port)
        except (OSError, RuntimeError) as e:
            print(f"helixhost-sim: cannot serve Modbus TCP on 127.0.0.1:{args.modbus_port}: {e}; "
                  f"pick a free port", file=sys.stderr)
            return 2
        if args.modbus_port is not None:
            closers.append(drive.close)
            drive_url = f"tcp://127.0.0.1:{modbus_port}"
        inkjet = None
        inkjet_url = None
        cable = None
        if args.inkjet_link and not args.inkjet_pty:
            print("helixhost-sim: --inkjet-link needs --inkjet-pty (it names the pty's slave)", file=sys.stderr)
            return 2
        if args.inkjet_port is not None or args.inkjet_pty:
            cls, why = _load_inkjet()
            if cls is None:
                print(f"helixhost-sim: no inkjet driver available ({why}); running the drive only",
                      file=sys.stderr)
            else:
                kw = {"record_dir": args.record}
                if args.breaks:
                    kw["breaks"] = tuple(args.breaks)
                if args.buffer_lines is not None:
                    kw["buffer_lines"] = args.buffer_lines
                if args.protocol_version is not None:
                    kw["version"] = tuple(int(x) for x in args.protocol_version.split("."))
                try:
                    inkjet = cls(clock, drive, **kw)
                except ValueError as e:
                    print(f"helixhost-sim: {e}", file=sys.stderr)
                    return 2
                if args.inkjet_pty:
                    inkjet_url = inkjet.open_pty()
                    if inspect.isawaitable(inkjet_url):
                        inkjet_url = await inkjet_url
                    from .cable import PtyCable
                    cable = PtyCable(inkjet, args.inkjet_link)
                else:
                    r = await inkjet.serve_tcp("127.0.0.1", args.inkjet_port)
                    port = r if isinstance(r, int) and r > 0 else args.inkjet_port
                    inkjet_url = f"socket://127.0.0.1:{port}"
                if hasattr(inkjet, "close"):
                    closers.append(inkjet.close)
                if cable is not None:
                    closers.append(cable.close)
        control_port = None
        if args.control_port is not None:
            ctl = ControlServer(drive, inkjet, on_shutdown=stop.set)
            ctl.rtu = rtu_line
            ctl.cable = cable
            control_port = await ctl.serve("127.0.0.1", args.control_port)
            closers.append(ctl.close)
        print(json.dumps({"ready": True, "modbus_port": modbus_port, "inkjet_url": inkjet_url,
                          "inkjet_link": cable.link if cable is not None else None,
                          "control_port": control_port, "drive_url": drive_url,
                          "rtu": rtu_line.status() if rtu_line is not None else None, "pid": os.getpid(), "drive_map": drive.map.name,
                          "time_scale": clock.time_scale, "breaks": sorted(args.breaks)}), flush=True)
        await stop.wait()
    finally:
        for c in reversed(closers):
            try:
                r = c()
                if inspect.isawaitable(r):
                    await asyncio.wait_for(r, 3.0)
            except Exception as e:  # shutting down: report, keep closing the rest
                print(f"helixhost-sim: while stopping: {type(e).__name__}: {e}", file=sys.stderr)
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level), stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        rc = asyncio.run(run(args))
    except KeyboardInterrupt:
        rc = 0
    raise SystemExit(rc)


if __name__ == "__main__":
    main()
