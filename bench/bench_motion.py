"""Benchmark: the drive client's sustained poll rate against helixhost-sim, and the delay from a
position change in the drive to the host seeing it (median, p99) at the default and the max poll rate.

    python bench/bench_motion.py [--seconds S] [--changes N] [--drive-map NAME]

The simulated drive runs as its own process (helixhost-sim), as a real drive would; a position
change is an injected encoder jump, stamped by the sim with time.monotonic() (one clock for every
process on Linux), and seen when the first poll sample reflecting it arrives. Last line: JSON.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine_info import machine_info  # noqa: E402
from _rig import sim_control_async  # noqa: E402

from helixhost.motion import DriveClient  # noqa: E402


def pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q / 100 * (len(xs) - 1))))]


async def poll_rate(mport, mapname, seconds, runs=3):
    rates = []
    for _ in range(runs):
        c = DriveClient(f"tcp://127.0.0.1:{mport}", mapname, poll_hz=0)
        await c.connect()
        await c.close()                       # no background poll: time back-to-back status reads
        await c._open()
        c.connected = True
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            await c.read_status()
            n += 1
        rates.append(n / (time.perf_counter() - t0))
        c._client.close()
    return statistics.median(rates), len(c._status_blocks)


async def latency(mport, cport, mapname, poll_hz, changes):
    c = DriveClient(f"tcp://127.0.0.1:{mport}", mapname, poll_hz=poll_hz, jump_tolerance_turns=None)
    await c.connect()
    delays = []
    try:
        for i in range(changes):
            before = c.state.position_counts
            sign = 1 if i % 2 == 0 else -1
            ans = await sim_control_async(cport, op="inject", target="drive", fault="encoder_glitch",
                                          counts=sign * 1000)
            t_change = ans["result"]["t_wall"]
            s = await c.wait_for(lambda s: s.t_host > t_change and abs(s.position_counts - before) >= 500, 2.0,
                                 "the position change")
            delays.append(s.t_host - t_change)
            # land the next change at a spread of phases of the poll period (uniform over one period)
            await asyncio.sleep(((i * 0.618034) % 1.0) * (1.0 / poll_hz if poll_hz else 0.002))
    finally:
        await c.close()
    return delays


async def main_async(a):
    exe = shutil.which("helixhost-sim")
    cmd = ([exe] if exe else [sys.executable, "-m", "helixsim"]) + [
        "--modbus-port", "0", "--control-port", "0", "--drive-map", a.drive_map, "--comm-timeout", "0"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        ready = json.loads(p.stdout.readline())
        mport, cport = ready["modbus_port"], ready["control_port"]
        rate, reads = await poll_rate(mport, a.drive_map, a.seconds)
        print(f"status block poll ({reads} Modbus read(s) per sample, {a.drive_map}): "
              f"{rate:.0f} samples/s (median of 3 x {a.seconds} s)")
        out = {"poll_rate_hz": round(rate, 1), "reads_per_sample": reads}
        for label, hz in (("default_50hz", 50), ("max_rate", 0)):
            d = await latency(mport, cport, a.drive_map, hz, a.changes)
            med, p99 = statistics.median(d) * 1e3, pct(d, 99) * 1e3
            print(f"position change -> host sees it, poll {label}: median {med:.2f} ms, p99 {p99:.2f} ms "
                  f"({len(d)} changes)")
            out[f"latency_{label}_median_ms"] = round(med, 3)
            out[f"latency_{label}_p99_ms"] = round(p99, 3)
    finally:
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(10)
    info = machine_info()
    print(f"machine: {info['platform']}, {info['cpu_count']} cpus, {info['cpu_model']}")
    out.update(machine=info, drive_map=a.drive_map)
    print(json.dumps(out))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--changes", type=int, default=100)
    ap.add_argument("--drive-map", default="generic-cia402")
    asyncio.run(main_async(ap.parse_args()))


if __name__ == "__main__":
    main()
