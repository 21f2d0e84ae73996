"""``helixhost --help`` and a sub-command's ``--help`` build the whole parser without importing numpy or aiohttp
(issue 25: those two made every invocation cost ~0.9 s of CPU). A structural claim, checked in a fresh interpreter
by what it has imported; the time itself is bench/bench_cli.py's."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

HEAVY = ("numpy", "aiohttp", "trimesh", "scipy", "PIL", "numba")
PROBE = ("import sys, json, contextlib, io\n"
         "from helixhost.cli import main\n"
         "with contextlib.redirect_stdout(io.StringIO()) as out:\n"
         "    try:\n"
         "        rc = main(sys.argv[1:])\n"
         "    except SystemExit as e:\n"
         "        rc = e.code\n"
         "print(json.dumps({'rc': rc, 'out': out.getvalue(), 'mods': sorted(sys.modules)}))\n")


def _run(*argv: str) -> dict:
    r = subprocess.run([sys.executable, "-c", PROBE, *argv], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("argv", [["--help"], ["job", "--help"], ["job", "list", "--help"], ["slice", "--help"],
                                  ["keys", "add", "--help"], ["check-driver", "--help"]], ids=" ".join)
def test_help_imports_no_heavy_module(argv):
    got = _run(*argv)
    assert got["rc"] == 0 and "usage: helixhost" in got["out"]
    heavy = [m for m in got["mods"] if m.split(".")[0] in HEAVY]
    assert heavy == [], f"helixhost {' '.join(argv)} imported {heavy[:5]}"


def test_help_lists_every_command():
    from helixhost.commands import COMMANDS
    out = _run("--help")["out"]
    for name in COMMANDS:
        assert name.replace("_", "-") in out, name


def test_keys_roles_are_the_access_layers():
    from helixhost.commands.keys import ROLES
    from helixhost.host.access import ROLES as ACCESS_ROLES
    assert ROLES == ACCESS_ROLES
