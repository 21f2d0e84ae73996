"""Nothing heavy on the loop, the daemon side (issue 20): the daemon-wide lag monitor (its histogram in
``/metrics``, "event loop blocked N ms" once per burst) and the elevated scheduling of the loop thread only."""
from __future__ import annotations

import asyncio
import json
import logging
import subprocess
import sys
import time

from prometheus_client.parser import text_string_to_metric_families

from helixhost.host.http.looplag import LoopMonitor
from test_api import KEY, _harness


def test_the_burst_is_logged_once(caplog):
    caplog.set_level(logging.WARNING, "helixhost.loop")
    m = LoopMonitor(warn_ms=100, quiet_s=5)
    t = 0.0
    for lag in (0.001, 0.3, 0.002, 0.25, 0.4, 0.003):          # one burst: three late wake-ups within 5 s
        t += 0.5
        m.observe(lag, t)
    assert [r.getMessage() for r in caplog.records] == [
        "event loop blocked 300 ms (something ran on the loop that belongs in a worker; the print's sender, "
        "acks and drive poll waited)"]
    m.observe(0.001, t + 6)                                      # on time for quiet_s: the burst ends
    assert "3 times in that burst, the worst 400 ms" in caplog.records[-1].getMessage()
    m.observe(0.2, t + 7)                                        # a new burst: logged again
    assert len(caplog.records) == 3 and "blocked 200 ms" in caplog.records[-1].getMessage()
    buckets, total, count = m.histogram()
    assert count == 8 and buckets[-1] == ("+Inf", 8) and abs(total - 1.157) < 1e-9
    assert dict(buckets)["0.1"] == 4 and dict(buckets)["0.25"] == 6 and m.blocked == 4 and m.bursts == 2


async def test_a_blocked_loop_shows_in_metrics_and_the_log(tmp_path, caplog):
    caplog.set_level(logging.WARNING, "helixhost.loop")
    h, ring = await _harness(tmp_path)
    try:
        import aiohttp
        async with aiohttp.ClientSession(h.url, headers={"X-Api-Key": KEY}) as s:
            await asyncio.sleep(0.3)                              # the monitor runs from the app's start
            time.sleep(0.35)                                      # a callback that holds the loop (the bug)
            await asyncio.sleep(0.2)
            time.sleep(0.35)                                      # the same burst
            await asyncio.sleep(0.2)
            async with s.get("/metrics") as r:
                text = await r.text()
        fam = {f.name: f for f in text_string_to_metric_families(text)}
        h_ = fam["helixhost_event_loop_lag_seconds"]
        assert h_.type == "histogram"
        samples = {(x.name, x.labels.get("le")): x.value for x in h_.samples}
        count = samples[("helixhost_event_loop_lag_seconds_count", None)]
        assert samples[("helixhost_event_loop_lag_seconds_bucket", "+Inf")] == count >= 3
        assert count - samples[("helixhost_event_loop_lag_seconds_bucket", "0.25")] >= 2     # the two blocks
        assert fam["helixhost_event_loop_blocked"].samples[0].value >= 2
        blocked = [r for r in caplog.records if "event loop blocked" in r.getMessage()]
        assert len(blocked) == 1, [r.getMessage() for r in blocked]                  # once for the burst
    finally:
        await h.api.engine.close()
        await h.server.close()
        h.store.close()
        logging.getLogger("helixhost").removeHandler(ring)


def test_only_the_loop_thread_is_elevated():
    """In a fresh interpreter (the test's own threads stay as they are): the loop thread asks for SCHED_RR (or
    a nice), and a thread it starts afterwards, as the store's and pictures' workers are, has normal
    scheduling. Where the OS refuses (no privilege), the answer says so and nothing changes."""
    code = """
import asyncio, json, threading
from helixhost.host.scheduling import describe, elevate, worker_executor
async def main():
    got = elevate("auto", 10, -5)
    loop = asyncio.get_running_loop()
    loop.set_default_executor(worker_executor())
    worker = await asyncio.to_thread(describe)
    plain = []
    t = threading.Thread(target=lambda: plain.append(describe())); t.start(); t.join()
    print(json.dumps({"loop": got, "now": describe(), "worker": worker, "thread": plain[0]}))
asyncio.run(main())
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["loop"]["policy"] == d["now"]["policy"] and d["loop"]["asked"] == "auto"
    if d["now"]["policy"] == "SCHED_RR":
        assert d["now"]["priority"] == 10
    else:                                                       # refused: it says why
        assert "refused" in d["loop"]["note"] or d["now"]["nice"] <= -5, d
    for who in ("worker", "thread"):
        assert d[who]["policy"] == "SCHED_OTHER" and d[who]["nice"] >= 0, (who, d)
