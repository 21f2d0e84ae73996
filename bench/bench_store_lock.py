"""Event-loop stall while another process holds the job store locked (issue 12, s12h).

The print path journals the driver's confirmed line every 0.1 s (PrintController.JOURNAL_PERIOD_S). Here an
asyncio loop does the same for ``--seconds`` while a separate process holds the SQLite file in BEGIN EXCLUSIVE
for ``--lock-s`` (1.5 s by default), and a 5 ms timer task on the loop measures the gaps between its ticks
(what the link's and the drive's tasks would see). Three writers, same run, same database:

- ``direct``: ``store.journal_write`` on the loop, the store's 30 s busy timeout (before s12e);
- ``guard``: ``StoreGuard`` on the loop, 100 ms busy timeout per attempt, retried every 0.5 s (s12e);
- ``writer``: ``StoreWriter``, the writes handed to its thread, the loop never waits on SQLite (s12h);
- ``nolock``: the writer with no lock held (the timer's noise floor on this machine).

Figures per writer: worst gap and p99 gap of the 5 ms timer (ms), median over ``--repeat`` runs, and whether
the last journal line reached the store once the lock was gone. LAST line: one JSON object.

    python bench/bench_store_lock.py [--lock-s 1.5] [--repeat 3]
"""
from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine_info import machine_info  # noqa: E402

from helixhost.host.printing.storeguard import StoreGuard  # noqa: E402
from helixhost.host.printing.storewriter import StoreWriter  # noqa: E402
from helixhost.host.store import JobStore  # noqa: E402

LOCKER = """
import sqlite3, sys, time
c = sqlite3.connect(sys.argv[1], isolation_level=None, timeout=10)
c.execute("BEGIN EXCLUSIVE")
print("locked", flush=True)
time.sleep(float(sys.argv[2]))
c.execute("ROLLBACK")
c.close()
"""


def start_locker(path, lock_s: float) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", LOCKER, str(path), str(lock_s)], stdout=subprocess.PIPE, text=True)
    p.stdout.readline()          # "locked"
    return p


async def one(kind: str, store: JobStore, jid: int, lock_s: float, seconds: float) -> dict:
    gaps: list[float] = []
    stop = asyncio.Event()

    async def probe():
        t = time.monotonic()
        while not stop.is_set():
            await asyncio.sleep(0.005)
            now = time.monotonic()
            gaps.append(now - t)
            t = now

    if kind == "nolock":             # the noise floor: the writer with no lock at all
        kind, lock_s = "writer", 0.0
    if kind == "writer":
        w = StoreWriter(store, lines_per_rev=7154)
        write = w.journal
    elif kind == "guard":
        g = StoreGuard(store)
        write = g.journal
    else:
        def write(j, line):
            store.journal_write(j, line)
    task = asyncio.get_running_loop().create_task(probe())
    t0 = time.monotonic()
    locker = None
    line = 0
    while time.monotonic() - t0 < seconds:
        if locker is None and lock_s > 0 and time.monotonic() - t0 > 0.5:
            locker = await asyncio.to_thread(start_locker, store.path, lock_s)
        line += 700
        write(jid, line)
        await asyncio.sleep(0.1)
    if locker is not None:
        locker.wait(30)
    # after the lock: the last line must reach the store
    if kind == "writer":
        await w.settle(5.0)
        w.close()
    elif kind == "guard":
        for _ in range(20):
            if g.flush():
                break
            await asyncio.sleep(0.5)
    stop.set()
    await task
    gaps.sort()
    return {"worst_ms": round(1000 * gaps[-1], 1), "p99_ms": round(1000 * gaps[int(0.99 * (len(gaps) - 1))], 1),
            "written": store.journal_read(jid) == line}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lock-s", type=float, default=1.5)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    print(json.dumps(machine_info()))
    res: dict[str, list[dict]] = {"direct": [], "guard": [], "writer": [], "nolock": []}
    with tempfile.TemporaryDirectory() as tmp:
        store = JobStore(Path(tmp) / "jobs.db", files_dir=Path(tmp) / "files")
        jid = store.create_job(store.add_file("a.stl", b"solid a\nendsolid a\n"))["id"]
        for i in range(a.repeat):
            for kind in res:                    # interleaved: the machine's load hits all three alike
                r = asyncio.run(one(kind, store, jid, a.lock_s, a.seconds))
                res[kind].append(r)
                print(f"run {i + 1} {kind:7s} worst {r['worst_ms']:7.1f} ms  p99 {r['p99_ms']:6.1f} ms  "
                      f"written after the lock: {r['written']}")
        store.close()
    out = {"lock_s": a.lock_s, "repeat": a.repeat}
    for kind, rs in res.items():
        out[f"{kind}_worst_ms"] = statistics.median(r["worst_ms"] for r in rs)
        out[f"{kind}_p99_ms"] = statistics.median(r["p99_ms"] for r in rs)
        out[f"{kind}_written"] = all(r["written"] for r in rs)
    out["guard_over_writer_worst"] = round(out["guard_worst_ms"] / max(out["writer_worst_ms"], 0.1), 1)
    out["direct_over_writer_worst"] = round(out["direct_worst_ms"] / max(out["writer_worst_ms"], 0.1), 1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
