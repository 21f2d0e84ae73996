"""How late the daemon's event loop runs under API and dashboard traffic (issue 20, deliverable 2):
``python bench/bench_api_loop.py [--seconds 20] [--clients 4]``.

Starts ``helixhost serve`` (a real process; no machine attached, so no print: this is the API's share of the
loop), then for ``--seconds`` runs ``--clients`` clients that each loop over what a dashboard and a plant's
tools ask for (status, jobs, files, history, logs, metrics, the OpenAPI document, a job's preview PNG and
estimate, an upload) with two WebSocket listeners open. The figures come from the daemon's own lag monitor
(``/metrics``: ``helixhost_event_loop_lag_seconds``, sampled every 50 ms) and its log. Last line: JSON.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import select
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine_info import machine_info  # noqa: E402


def start(tmp: Path):
    import socket
    ports = []
    for _ in range(2):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    cfg = tmp / "settings.yaml"
    cfg.write_text(f"server: {{log_file: daemon.log}}\ninkjet: {{url: 'socket://127.0.0.1:{ports[0]}'}}\n"
                   f"drive: {{url: 'tcp://127.0.0.1:{ports[1]}'}}\n")
    p = subprocess.Popen([sys.executable, "-m", "helixhost.cli", "serve", "--config", str(cfg), "--port", "0",
                          "--data-dir", str(tmp / "data")], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if select.select([p.stdout], [], [], 0.5)[0]:
            line = p.stdout.readline().decode()
            m = re.match(r"helixhost: listening on http://127\.0\.0\.1:(\d+)", line)
            if m:
                return p, int(m.group(1))
    p.kill()
    raise SystemExit("the daemon did not start")


def histogram(text: str) -> tuple[list[tuple[float, float]], float, float]:
    b = [(float("inf") if le == "+Inf" else float(le), float(v)) for le, v in
         re.findall(r'helixhost_event_loop_lag_seconds_bucket\{le="([^"]+)"\} (\S+)', text)]
    count = float(re.search(r"^helixhost_event_loop_lag_seconds_count (\S+)", text, re.M).group(1))
    blocked = float(re.search(r"^helixhost_event_loop_blocked_total (\S+)", text, re.M).group(1))
    return b, count, blocked


def quantile(b, count, q) -> float:
    """The upper bound of the bucket holding the q-quantile (ms)."""
    for le, v in b:
        if v >= q * count:
            return le * 1000.0
    return float("inf")


async def traffic(port: int, key: str, seconds: float, clients: int) -> dict:
    import aiohttp
    import trimesh
    base = f"http://127.0.0.1:{port}"
    hdr = {"X-Api-Key": key}
    n = {"requests": 0, "errors": 0, "ws_messages": 0}
    stl = trimesh.creation.box((10.0, 10.0, 10.0)).export(file_type="stl")
    async with aiohttp.ClientSession(base, headers=hdr) as s:
        async with s.post("/api/jobs", json={"file": "builtin:propeller"}) as r:
            jid = (await r.json())["job"]["id"]
        t_end = time.monotonic() + seconds

        async def listener():
            async with s.ws_connect("/websocket") as ws:
                while time.monotonic() < t_end:
                    try:
                        await ws.receive(timeout=1.0)
                        n["ws_messages"] += 1
                    except asyncio.TimeoutError:
                        pass

        async def client(i):
            paths = ["/api/printer", "/api/jobs", "/api/files", "/api/history", "/api/logs?lines=200", "/metrics",
                     "/api/openapi.json", f"/api/jobs/{jid}", f"/api/jobs/{jid}/preview.png",
                     f"/api/jobs/{jid}/estimate?preflight=0", "upload"]
            k = i
            while time.monotonic() < t_end:
                p = paths[k % len(paths)]
                k += 1
                if p == "upload":
                    form = aiohttp.FormData()
                    form.add_field("file", stl, filename=f"box{i}.stl")
                    req = s.post("/api/files", data=form)
                else:
                    req = s.get(p)
                async with req as r:
                    await r.read()
                    n["requests"] += 1
                    n["errors"] += r.status >= 500
        await asyncio.gather(listener(), listener(), *(client(i) for i in range(clients)))
        async with s.get("/metrics") as r:
            text = await r.text()
    return {**n, "metrics": text}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--clients", type=int, default=4)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-api-loop-"))
    p, port = start(tmp)
    try:
        key = (tmp / "data" / "api_key").read_text().strip()
        time.sleep(2.0)                                   # the engine's first connect attempts settle
        before = histogram(__import__("urllib.request").request.urlopen(
            __import__("urllib.request").request.Request(f"http://127.0.0.1:{port}/metrics",
                                                         headers={"X-Api-Key": key})).read().decode())
        got = asyncio.run(traffic(port, key, a.seconds, a.clients))
    finally:
        p.terminate()
        p.wait(30)
    b, count, blocked = histogram(got["metrics"])
    d = [(le, v - v0) for (le, v), (_, v0) in zip(b, before[0])]
    dc, db = count - before[1], blocked - before[2]
    log = (tmp / "data" / "daemon.log").read_text()
    sched = re.search(r"scheduling of the event loop thread: ([^\n]*)", log)
    out = {"seconds": a.seconds, "clients": a.clients, "requests": got["requests"], "errors_5xx": got["errors"],
           "ws_messages": got["ws_messages"], "lag_samples": int(dc),
           "lag_p50_ms_le": quantile(d, dc, 0.5), "lag_p99_ms_le": quantile(d, dc, 0.99),
           "lag_max_ms_le": quantile(d, dc, 1.0), "late_50ms": int(dc - dict(d)[0.05]),
           "blocked_100ms": int(db), "blocked_log_lines": log.count("event loop blocked"),
           "scheduling": sched.group(1) if sched else None, "machine": machine_info()}
    print(f"{got['requests']} requests in {a.seconds:g} s from {a.clients} clients + 2 WebSockets; loop lag "
          f"p50 <= {out['lag_p50_ms_le']:g} ms, p99 <= {out['lag_p99_ms_le']:g} ms, max <= {out['lag_max_ms_le']:g} "
          f"ms; {out['late_50ms']} samples over 50 ms, {out['blocked_100ms']} over 100 ms")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
