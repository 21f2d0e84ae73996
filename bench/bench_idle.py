"""Idle cost of the daemon: CPU % of one core of an idle ``helixhost serve``, not connected and connected.

A real daemon process (``python -m helixhost serve``) is started on a free port with nothing listening on
its inkjet/drive URLs (the PC booted before the machine) and measured for ``--seconds`` in ``--reps``
windows; then ``helixhost-sim`` is started on those ports, the daemon connects by itself, and it is
measured again. CPU is read from outside the code measured: ``/proc/<pid>/task/*/schedstat`` (exact run time of
every thread: the figure) and ``/proc/<pid>/stat`` (utime + stime, tick-sampled: a cross-check that
under-counts short periodic wake-ups). Figures are medians over the windows.

``--baseline-src DIR``: the same measurement, in the same run, of the daemon from another source tree
(e.g. ``git archive BASE helixhost | tar -x -C /tmp/base``: the
tree before the change), put first on PYTHONPATH; reported as ``baseline_*`` and a ratio.

    python bench/bench_idle.py [--seconds 10] [--reps 3] [--baseline-src /work/main]

Goal: idle daemon <= 0.5 % of a core, connected or not. Last line: one JSON object of named figures.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine_info import machine_info  # noqa: E402
from _rig import (Http, RigError, daemon_config, free_port, proc_cpu_s, run_s, start_daemon,  # noqa: E402
                  start_sim, stop)


def windows(pid: int, seconds: float, reps: int) -> tuple[list[float], list[float]]:
    """(exact %, tick-sampled %) of one core per window."""
    exact, ticks = [], []
    for _ in range(reps):
        r0, c0, t0 = run_s(pid), proc_cpu_s(pid), time.monotonic()
        time.sleep(seconds)
        dt = time.monotonic() - t0
        exact.append(100.0 * (run_s(pid) - r0) / dt)
        ticks.append(100.0 * (proc_cpu_s(pid) - c0) / dt)
    return exact, ticks


def measure(src: str | None, seconds: float, reps: int, tmp: Path, poll_hz: float = 50.0) -> dict:
    modbus, inkjet, control, http = free_port(), free_port(), free_port(), free_port()
    data = tmp / f"data-{http}"
    data.mkdir()
    cfg = daemon_config(data, http, f"socket://127.0.0.1:{inkjet}", modbus, poll_hz=poll_hz)
    daemon = start_daemon(cfg, src)          # nothing listens on its URLs yet: the PC booted before the machine
    api = Http(http)
    sim = None
    try:
        st = api.wait_state(("disconnected", "error"), 30)
        time.sleep(2.0)                       # past the first retries: the steady state
        res = {"disconnected": windows(daemon.pid, seconds, reps), "disconnected_state": st.get("state")}
        print(f"  {'baseline' if src else 'this tree'}: disconnected, state {st.get('state')!r}: "
              f"{str(st.get('message'))[:90]}")
        sim, _ = start_sim("--modbus-port", str(modbus), "--inkjet-port", str(inkjet), "--control-port", str(control),
                           stderr=None)
        if src:                               # the old daemon does not reconnect by itself: the operator resets
            status, out = api.call("POST", "/api/printer/reset", timeout=10)
            if status != 200:
                print(f"  baseline reset failed: {status} {out}")
        api.wait_state(("idle",), 60)
        time.sleep(2.0)
        res["connected"] = windows(daemon.pid, seconds, reps)
        return res
    finally:
        stop(daemon, sim)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="length of one measuring window (s)")
    ap.add_argument("--reps", type=int, default=3, help="windows per state (the median is reported)")
    ap.add_argument("--poll-hz", type=float, default=50.0, help="drive.poll_hz (the shipped config: 50)")
    ap.add_argument("--baseline-src", default=None, help="source tree of the daemon to compare against")
    a = ap.parse_args(argv)
    info = machine_info()
    print(f"machine: {info['platform']}, {info['cpu_count']} cores, {info['cpu_model']}, python {info['python']}")
    print(f"load average at start: {os.getloadavg()[0]:.2f}")
    figures: dict = {}
    with tempfile.TemporaryDirectory(prefix="bench-idle-") as d:
        runs = [("", None)] + ([("baseline_", a.baseline_src)] if a.baseline_src else [])
        for prefix, src in runs:
            r = measure(src, a.seconds, a.reps, Path(d), a.poll_hz)
            for k in ("disconnected", "connected"):
                exact, ticks = r[k]
                med, med_t = statistics.median(exact), statistics.median(ticks)
                figures[f"{prefix}idle_cpu_pct_{k}"] = round(med, 3)
                figures[f"{prefix}idle_cpu_pct_{k}_stat_ticks"] = round(med_t, 3)
                print(f"{prefix or 'this tree '}{k:>13}: median {med:.3f} % of a core  "
                      f"(windows {', '.join(f'{v:.3f}' for v in exact)}; {a.seconds:g} s each; "
                      f"/proc/pid/stat ticks: {med_t:.2f} %)")
    if a.baseline_src:
        for k in ("disconnected", "connected"):
            b = figures[f"baseline_idle_cpu_pct_{k}"]
            figures[f"ratio_{k}"] = round(figures[f"idle_cpu_pct_{k}"] / b, 3) if b > 0 else None
    figures.update(goal_pct=0.5, poll_hz=a.poll_hz, seconds=a.seconds, reps=a.reps, cpu_count=info["cpu_count"],
                   cpu_model=info["cpu_model"], load_avg=round(os.getloadavg()[0], 2))
    print(json.dumps(figures, sort_keys=True))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except RigError as e:
        sys.exit(f"bench_idle: {e}")
