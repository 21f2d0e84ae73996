"""Benchmark: the status poll rate DriveClient reaches over Modbus RTU at 115200 and 19200 baud, and
whether the configured poll rate (settings drive.poll_hz, default 50 Hz) fits.

    python bench/bench_rtu.py [--seconds S] [--poll-hz HZ]

The simulated drive runs as its own process (helixhost-sim --modbus-rtu-pty --rtu-baudrate B): its
line model paces every frame at the baud rate with t3.5 between frames, half duplex, as an RS-485 bus.
One status poll is three read requests (statusword, position, velocity). Per baud rate: polls/s with
poll_hz=0 (as fast as the line answers), repeated, median; the wire-time floor per poll from the line's
own byte count; and the rate reached when asking for --poll-hz. Last line: one JSON object.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine_info import machine_info  # noqa: E402
from _rig import sim_control_async  # noqa: E402

from helixhost.motion import DriveClient  # noqa: E402


def flush_stale(url: str) -> None:
    """A client closed mid-request leaves the late reply in the tty; RTU has no transaction id, so the next
    client would take it for its own answer. Drop it, as a real integration must on re-open."""
    import os
    import termios
    time.sleep(0.1)
    fd = os.open(url[len("rtu://"):].split("?")[0], os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        termios.tcflush(fd, termios.TCIOFLUSH)
    finally:
        os.close(fd)


async def rate(url: str, poll_hz: float, seconds: float) -> float:
    flush_stale(url)
    c = DriveClient(url, "generic-cia402", poll_hz=poll_hz, timeout_s=0.5)
    await c.connect()
    try:
        await asyncio.sleep(0.3)
        p0, t0 = c.status()["polls"], time.monotonic()
        await asyncio.sleep(seconds)
        return (c.status()["polls"] - p0) / (time.monotonic() - t0)
    finally:
        await c.close()


async def one_baud(baud: int, seconds: float, poll_hz: float, repeats: int) -> dict:
    import socket
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    cport = s.getsockname()[1]
    s.close()
    p = subprocess.Popen([sys.executable, "-m", "helixsim", "--modbus-rtu-pty", "--rtu-baudrate", str(baud),
                          "--control-port", str(cport), "--comm-timeout", "0"], stdout=subprocess.PIPE, text=True)
    try:
        ready = json.loads(p.stdout.readline())
        url = ready["drive_url"]
        fast = []
        for _ in range(repeats):
            st0 = (await sim_control_async(cport, op="status"))["rtu"]
            r = await rate(url, 0, seconds)
            st1 = (await sim_control_async(cport, op="status"))["rtu"]
            fast.append(r)
        frames = (st1["frames"]["to_drive"] - st0["frames"]["to_drive"])
        nbytes = sum(st1["bytes"].values()) - sum(st0["bytes"].values())
        # floor per poll: 3 request/reply pairs of wire time + 6 silences of t3.5
        per_poll_bytes = nbytes / max(1, frames) * 3
        floor_s = per_poll_bytes * st1["char_s"] + 6 * st1["t35_s"]
        asked = await rate(url, poll_hz, seconds)
        # what the client itself says of the line at connect (absent in trees before rtuline.fit_poll_hz)
        c = DriveClient(url, "generic-cia402", poll_hz=poll_hz, timeout_s=0.5)
        await c.connect()
        fit = c.status().get("poll_fit")
        await c.close()
        return {"baud": baud, "max_polls_per_s": statistics.median(fast), "runs": fast,
                "wire_floor_polls_per_s": 1.0 / floor_s, "asked_hz": poll_hz, "reached_at_asked_hz": asked,
                "fits": asked >= 0.95 * poll_hz, "poll_fit": fit}
    finally:
        p.terminate()
        p.wait(10)


async def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--poll-hz", type=float, default=50.0, help="the configured poll rate (settings drive.poll_hz)")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    print("machine:", json.dumps(machine_info()))
    out = {}
    for baud in (115200, 19200):
        r = await one_baud(baud, a.seconds, a.poll_hz, a.repeats)
        print(f"{baud:>7} baud: max {r['max_polls_per_s']:.1f} polls/s (runs {', '.join(f'{x:.1f}' for x in r['runs'])}), "
              f"wire floor {r['wire_floor_polls_per_s']:.1f}/s; asked {a.poll_hz:g} Hz -> {r['reached_at_asked_hz']:.1f} Hz "
              f"({'fits' if r['fits'] else 'DOES NOT FIT'})")
        out[f"rtu_{baud}_max_polls_per_s"] = round(r["max_polls_per_s"], 1)
        out[f"rtu_{baud}_wire_floor_polls_per_s"] = round(r["wire_floor_polls_per_s"], 1)
        out[f"rtu_{baud}_reached_hz"] = round(r["reached_at_asked_hz"], 1)
        out[f"rtu_{baud}_fits_{a.poll_hz:g}hz"] = r["fits"]
        fit = r["poll_fit"]
        if fit:
            print(f"{'':>13}client's line budget: {fit['poll_ms']} ms a poll, line max {fit['line_max_hz']} Hz, "
                  f"polls at {fit['polling_hz']:.1f} Hz ({'clamped, warned' if fit['clamped'] else 'fits'})")
            out[f"rtu_{baud}_model_max_hz"] = fit["line_max_hz"]
            out[f"rtu_{baud}_clamped_to_hz"] = round(fit["polling_hz"], 1) if fit["clamped"] else None
    print(json.dumps(out))


if __name__ == "__main__":
    asyncio.run(main())
