"""Benchmark: is a drive called lost while it answers, on a busy PC? The drive client at its defaults
(drive.timeout_s 0.5, drive.max_failed_polls 3, 50 Hz) polls helixhost-sim's drive (its own process, 1 s
Modbus watchdog) while it turns, with N busy processes beside it, and then also with its event loop blocked
for ``--stall-ms`` at random moments (what a job start did to the daemon's loop, issue 20).

    python bench/bench_drive_watch.py [--seconds 30] [--busy 4] [--stall-ms 700] [--stalls 15]

Counted per run: polls, failed polls, link_lost events (the criterion in use: max_failed_polls in a row, or two
in a row and no good answer for link_timeout_s), how often the old criterion (one failed poll and no good
answer for link_timeout_s) would have called it lost, and the drive's own faults (the simulator's record).
Last line: JSON.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine_info import machine_info  # noqa: E402
from bench_motion import control  # noqa: E402  (the control-port client, one copy)

from helixhost.host.settings import DriveSettings  # noqa: E402
from helixhost.motion import DriveClient  # noqa: E402


def _spin():
    while True:
        pass


async def run(mport, cport, seconds, stall_ms, stalls):
    d = DriveSettings()
    c = DriveClient(f"tcp://127.0.0.1:{mport}", poll_hz=d.poll_hz, timeout_s=d.timeout_s,
                    max_failed_polls=d.max_failed_polls, rtu_retries=d.rtu_retries)
    lost, old_would = [], [0]
    c.add_listener(lambda e: lost.append(e) if e["type"] == "link_lost" else None)
    orig = c._poll_failed

    def shadow(why):                       # the old criterion, judged at the same failure
        if c.connected and (c._consecutive_fail + 1 >= c.max_failed_polls
                            or time.monotonic() - c._last_good > c.link_timeout_s):
            old_would[0] += 1
        orig(why)
    c._poll_failed = shadow
    await c.connect()
    await c.fault_reset()
    await c.enable()
    await c.set_velocity(0.5, wait=True)
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    # spread out, a random moment in each slot: two stalls back to back would starve the drive's 1 s watchdog
    # (that is the loop's own fix, not the watchdog's settings)
    gap = (seconds - 2.0) / max(1, stalls)
    plan = [1.0 + i * gap + random.uniform(0, max(0.0, gap - stall_ms / 1000 - 0.3)) for i in range(stalls)] \
        if stall_ms else []
    for t in plan:
        loop.call_at(t0 + t, time.sleep, stall_ms / 1000)   # the loop blocked, as a blocking call does
    polls0 = c.polls
    await asyncio.sleep(seconds)
    out = {"polls": c.polls - polls0, "failed_polls": c.failed_polls, "link_lost": len(lost),
           "old_criterion_would_lose": old_would[0], "stalls": len(plan)}
    if c.connected:
        await c.stop()
        await c.disable()
    await c.close()
    drv = (await control(cport, {"op": "status"}))["drive"]
    out["drive_faults"] = int(drv["fault"])
    out["drive_error_code"] = drv["error_code"]
    await control(cport, {"op": "reset"})
    return out


async def main_async(a):
    exe = shutil.which("helixhost-sim")
    cmd = ([exe] if exe else [sys.executable, "-m", "helixsim"]) + [
        "--modbus-port", "0", "--control-port", "0", "--comm-timeout", "1.0"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, start_new_session=True)
    busy = [mp.Process(target=_spin, daemon=True) for _ in range(a.busy)]
    for b in busy:
        b.start()
    out = {"busy_processes": a.busy, "seconds": a.seconds, "stall_ms": a.stall_ms}
    try:
        ready = json.loads(p.stdout.readline())
        mport, cport = ready["modbus_port"], ready["control_port"]
        for label, stall, n in (("busy", 0, 0), ("busy_and_stalls", a.stall_ms, a.stalls)):
            r = await run(mport, cport, a.seconds, stall, n)
            print(f"{label}: {r}")
            out.update({f"{label}_{k}": v for k, v in r.items()})
    finally:
        for b in busy:
            b.terminate()
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(10)
    info = machine_info()
    out["machine"] = info
    out["loadavg_1m"] = os.getloadavg()[0]
    print(json.dumps(out))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--busy", type=int, default=4)
    ap.add_argument("--stall-ms", type=float, default=700.0)
    ap.add_argument("--stalls", type=int, default=15)
    asyncio.run(main_async(ap.parse_args()))


if __name__ == "__main__":
    main()
