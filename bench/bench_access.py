"""What access control costs a request (issue 15): ``python bench/bench_access.py [--quick]``.

Figures (medians): one scrypt key check (what a request would cost without the verified-key cache),
``KeyRing.verify`` of a cached key (one SQLite lookup + sha256), and end to end on a real aiohttp server
on 127.0.0.1: ``GET /api/version`` (open route, same middlewares) vs ``GET /api/jobs`` with a key, the
difference being the authentication. Last line: one JSON object of named figures.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine_info import machine_info  # noqa: E402


def med(xs):
    return statistics.median(xs)


async def main(quick: bool) -> dict:
    import aiohttp
    from aiohttp.test_utils import TestServer

    from helixhost.host.access import KeyRing, add_key, check_secret
    from helixhost.api import make_app
    from helixhost.machine import Machine
    from helixhost.settings import Settings
    from helixhost.store import JobStore

    n = 5 if quick else 20
    tmp = Path(tempfile.mkdtemp(prefix="bench-access-"))
    store = JobStore(tmp / "db.sqlite")
    secret, row = add_key(store, "bench", "viewer")
    scrypt_s = []
    for _ in range(n):
        t = time.perf_counter()
        assert check_secret(secret, row["hash"])
        scrypt_s.append(time.perf_counter() - t)
    ring = KeyRing(store)
    assert await ring.verify(secret) is not None            # first check: scrypt, then cached
    cached_s = []
    for _ in range(n * 50):
        t = time.perf_counter()
        await ring.verify(secret)
        cached_s.append(time.perf_counter() - t)

    settings = Settings.from_dict({"server": {"data_dir": str(tmp), "api_key": "bench-legacy-key-0123"},
                                   "inkjet": {"url": "socket://127.0.0.1:9"}, "drive": {"url": "tcp://127.0.0.1:9"}},
                                  source="<bench>")
    app = make_app(settings, store, "bench-legacy-key-0123", machine=Machine.load("helix-mini"))
    srv = TestServer(app, host="127.0.0.1", port=0)
    await srv.start_server()
    url = str(srv.make_url("/")).rstrip("/")
    rounds = 3 if quick else 7
    per = 100 if quick else 300
    open_ms, keyed_ms = [], []
    async with aiohttp.ClientSession(url) as s:
        for _ in range(rounds):                 # interleaved rounds: both see the same machine load
            for path, hdr, out in (("/api/version", {}, open_ms), ("/api/jobs", {"X-Api-Key": secret}, keyed_ms)):
                t = time.perf_counter()
                for _ in range(per):
                    async with s.get(path, headers=hdr) as r:
                        assert r.status == 200
                        await r.read()
                out.append((time.perf_counter() - t) / per * 1000)
    await srv.close()
    store.close()
    return {"scrypt_check_ms": round(med(scrypt_s) * 1000, 2), "cached_verify_us": round(med(cached_s) * 1e6, 1),
            "scrypt_vs_cached_x": round(med(scrypt_s) / med(cached_s)), "open_request_ms": round(med(open_ms), 3),
            "keyed_request_ms": round(med(keyed_ms), 3),
            "auth_overhead_ms": round(med(keyed_ms) - med(open_ms), 3)}


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    info = machine_info()
    print("machine:", json.dumps(info))
    fig = asyncio.run(main(a.quick))
    for k, v in fig.items():
        print(f"{k:>22}: {v}")
    print(json.dumps(fig))
