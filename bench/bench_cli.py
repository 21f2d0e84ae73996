"""CLI start-up cost: CPU seconds of ``helixhost --help``, ``helixhost job list`` and ``helixhost slice --help``,
this tree against a baseline tree, in the same run (issue 25: the CLI imported aiohttp and numpy before parsing
its arguments, ~0.9 s of CPU for ``--help``).

Each command runs as a fresh interpreter, ``python -c "from helixhost.cli import main; ..."`` with the tree's
folder holding ``helixhost`` first on ``sys.path``; its CPU is ``resource.getrusage(RUSAGE_CHILDREN)``
(user + system) around the subprocess, the figure the median of ``--runs`` runs; the two trees alternate run by
run, so both see the same load. The baseline tree is put on the path through a temporary folder holding a
symlink ``helixhost -> BASELINE/helixhost`` (the baseline's checkout is read-only and may hold more than the
package). ``job list`` runs with ``HELIXHOST_URL`` pointing at a closed port on 127.0.0.1 and an API key set:
it imports, reads the settings, tries the daemon and prints the error an operator without a daemon sees (no
daemon is needed, and both trees pay the same refused connect).

    python bench/bench_cli.py [--runs 7] [--baseline /work/wt/baseline]

Goal: ``--help`` <= 0.25 s of CPU. Last line: one JSON object of named figures.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = {"help": ["--help"], "job_list": ["job", "list"], "slice_help": ["slice", "--help"]}
BOOT = "import sys; sys.path.insert(0, sys.argv.pop(1)); from helixhost.cli import main; sys.exit(main())"


def closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def cpu_of(src: str, argv: list[str], env: dict) -> tuple[float, int]:
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    p = subprocess.run([sys.executable, "-c", BOOT, src, *argv], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                       env=env, timeout=120)
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime), p.returncode


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7, help="runs per command and tree (median; default 7)")
    ap.add_argument("--baseline", type=Path, default=Path("/work/wt/baseline"),
                    help="baseline source tree (its helixhost/ folder is used; default /work/wt/baseline)")
    a = ap.parse_args(argv)
    env = dict(os.environ, HELIXHOST_URL=f"http://127.0.0.1:{closed_port()}", HELIXHOST_API_KEY="bench-cli-no-key",
               PYTHONDONTWRITEBYTECODE="1")
    env.pop("PYTHONPATH", None)
    trees = {"this": str(ROOT)}
    with tempfile.TemporaryDirectory(prefix="bench_cli_") as tmp:
        if (a.baseline / "helixhost").is_dir():
            os.symlink(a.baseline.resolve() / "helixhost", Path(tmp) / "helixhost")
            trees["baseline"] = tmp
        else:
            print(f"no baseline tree at {a.baseline}: measuring this tree only", file=sys.stderr)
        for src in trees.values():           # warm the page cache and the bytecode caches once, not measured
            for args in COMMANDS.values():
                cpu_of(src, args, env)
        samples = {(t, c): [] for t in trees for c in COMMANDS}
        rcs = {}
        for _ in range(a.runs):
            for c, args in COMMANDS.items():
                for t, src in trees.items():
                    s, rc = cpu_of(src, args, env)
                    samples[t, c].append(s)
                    rcs[t, c] = rc
    out = {"runs": a.runs}
    for (t, c), v in samples.items():
        med = statistics.median(v)
        key = f"{c}_cpu_s" if t == "this" else f"baseline_{c}_cpu_s"
        out[key] = round(med, 3)
        print(f"{t:8s} helixhost {' '.join(COMMANDS[c]):14s} CPU median {med:.3f} s (min {min(v):.3f}, max "
              f"{max(v):.3f}, exit {rcs[t, c]})")
    for c in COMMANDS:
        if f"baseline_{c}_cpu_s" in out and out[f"{c}_cpu_s"] > 0:
            out[f"{c}_speedup"] = round(out[f"baseline_{c}_cpu_s"] / out[f"{c}_cpu_s"], 1)
    out["help_goal_met"] = out["help_cpu_s"] <= 0.25
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
