"""``helixhost`` command line: a thin dispatcher over :mod:`helixhost.commands`."""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

from . import __version__
from .commands import COMMANDS


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="helixhost",
                                description="Print host for a continuous helix binder-jet 3D printer.")
    p.add_argument("--version", action="version", version=f"helixhost {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"helixhost.commands.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"helixhost.commands.{name}":
                continue   # command not built yet
            raise
        mod.register(sub)
    for sp in sub.choices.values():      # module docstrings serve as descriptions: no ``markup`` for the operator
        _plain(sp)
    return p


def _plain(parser: argparse.ArgumentParser) -> None:
    if parser.description:
        parser.description = parser.description.replace("``", "")
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for sp in a.choices.values():
                _plain(sp)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from .config import ConfigError
    from .extras import MissingExtra
    import warnings
    try:   # model warnings reach the operator through logging and the repair report; once is enough
        from .geometry.mesh_warning import MeshWarning     # not .model: no trimesh/scipy for every command
        warnings.simplefilter("ignore", MeshWarning)
    except ImportError:
        pass
    try:
        return int(args.func(args) or 0)
    except ConfigError as e:
        print(f"helixhost: configuration error: {e}", file=sys.stderr)
        return 2
    except MissingExtra as e:        # a feature of an optional extra on a plain install: what to install
        print(f"helixhost: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("helixhost: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
