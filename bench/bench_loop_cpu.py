"""How much of the event loop the inkjet link and the drive client take per callback: wall time and the loop
thread's own CPU time (``time.thread_time``), per host coroutine, over one session against helixhost-sim
(a subprocess: its CPU is not the loop's): the link opened (HELLO), a job configured, its lines sent as far as
the driver's buffer takes them, the drive polled at 50 Hz, then both closed.

The loop watch (tests/loopwatch.py) caught 100-190 ms callbacks in ``link.configure``, ``frames.feed``,
``DriveClient._poll_loop``/``_exchange`` and ``InkjetLink._ticker`` on a PC at load 30. A callback's CPU time
counts neither the run queue nor the wait for the GIL (held by the link's reader and writer threads, which the
kernel may preempt while they hold it): when the CPU time stays in milliseconds where the wall time was 100 ms
or more, the time went to the load, not to per-byte Python work in the callback.

    python bench/bench_loop_cpu.py [--seconds 5] [--busy 0]

``--busy N`` runs N busy processes beside it. Last line: one JSON object (per callback name: count, max and
p99 wall ms, max and p99 CPU ms; the whole run's max).
"""
from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from helixhost import protocol as P  # noqa: E402
from helixhost.motion import DriveClient  # noqa: E402
from helixhost.wire.link import InkjetLink  # noqa: E402

_orig_run = asyncio.events.Handle._run
_rec: dict[str, list] = {}


def _name(handle) -> str:
    cb = getattr(handle, "_callback", None)
    task = getattr(cb, "__self__", None)
    if isinstance(task, asyncio.Task):
        return getattr(task.get_coro(), "__qualname__", "task")
    return getattr(cb, "__qualname__", type(cb).__name__)


def _timed(self):
    w0, c0 = time.perf_counter(), time.thread_time()
    try:
        return _orig_run(self)
    finally:
        _rec.setdefault(_name(self), []).append((time.perf_counter() - w0, time.thread_time() - c0))


def _busy():
    while True:
        pass


async def session(inkjet_url: str, drive_url: str, seconds: float) -> dict:
    link = InkjetLink(inkjet_url)
    info = await link.open()
    c0 = time.thread_time()
    drive = DriveClient(drive_url, "generic-cia402", poll_hz=50)     # the drive map's YAML parsed on the loop
    ctor_ms = (time.thread_time() - c0) * 1000
    await drive.connect()
    lines = min(int(info["buffer_lines"]) - 64, 4000)
    nozzles = min(64, int(info["max_nozzles"]))
    c0 = time.thread_time()
    conf = link.configure(job_id=1, nozzles=nozzles, bits_per_pixel=2, lines_per_rev=2000, start_line=0,
                         end_line=10 * 2000 - 1)
    conf_task = asyncio.ensure_future(conf)
    await asyncio.sleep(0)                 # configure's first step: the message built and queued
    configure_step_ms = (time.thread_time() - c0) * 1000
    await conf_task
    rng = np.random.default_rng(1)
    lv = np.zeros((lines, nozzles), np.uint8)
    lv[::3, : nozzles // 2] = rng.integers(0, 4, (len(lv[::3]), nozzles // 2))
    sent = 0
    t_end = time.monotonic() + seconds
    blocks = await asyncio.to_thread(list, P.encode_line_blocks(0, lv, 2, max_payload=min(1024, link.max_payload),
                                                                max_lines=256))   # the pipeline's work, not the link's
    for b in blocks:
        try:
            await asyncio.wait_for(link.send_block(b), max(0.1, t_end - time.monotonic()))
        except asyncio.TimeoutError:
            break
        sent += b.count
    await asyncio.sleep(max(0.0, t_end - time.monotonic()))
    polls = drive.polls
    await link.close()
    await drive.close()
    return {"lines_sent": sent, "polls": polls, "drive_client_ctor_cpu_ms": round(ctor_ms, 2),
            "configure_first_step_cpu_ms": round(configure_step_ms, 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--busy", type=int, default=0)
    a = ap.parse_args()
    busy = [mp.Process(target=_busy, daemon=True) for _ in range(a.busy)]
    for p in busy:
        p.start()
    sim = subprocess.Popen([sys.executable, "-m", "helixsim", "--modbus-port", "0", "--inkjet-port", "0",
                            "--control-port", "0", "--time-scale", "1"], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        ready = json.loads(sim.stdout.readline())
        asyncio.events.Handle._run = _timed
        out = asyncio.run(session(ready["inkjet_url"], f"tcp://127.0.0.1:{ready['modbus_port']}", a.seconds))
    finally:
        asyncio.events.Handle._run = _orig_run
        sim.terminate()
        sim.wait(10)
        for p in busy:
            p.terminate()
    per = {}
    for name, xs in sorted(_rec.items(), key=lambda kv: -max(c for _, c in kv[1])):
        w = np.array([x[0] for x in xs]) * 1000
        c = np.array([x[1] for x in xs]) * 1000
        per[name] = {"n": len(xs), "wall_max_ms": round(float(w.max()), 2), "wall_p99_ms": round(float(np.percentile(w, 99)), 2),
                     "cpu_max_ms": round(float(c.max()), 2), "cpu_p99_ms": round(float(np.percentile(c, 99)), 2)}
    for name, r in list(per.items())[:12]:
        print(f"{name:60s} {r}")
    allc = max(r["cpu_max_ms"] for r in per.values())
    allw = max(r["wall_max_ms"] for r in per.values())
    print(json.dumps({"busy": a.busy, "seconds": a.seconds, **out, "callbacks": sum(r["n"] for r in per.values()),
                      "cpu_max_ms": allc, "wall_max_ms": allw, "per_callback": per}))


if __name__ == "__main__":
    main()
