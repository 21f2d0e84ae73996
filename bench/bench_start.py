"""Start latency: ``POST /api/jobs/{id}/start`` -> the first line the simulated driver fires, per profile.

A real simulator (``python -m helixsim``, TCP drive and TCP inkjet driver, time scale 1) and a real daemon
(``helixhost serve``) are started per (profile, load, tree); once the daemon is idle with the drop tile
uploaded at connect, ``--repeats`` jobs of ``builtin:propeller`` are queued and started one after the other.
For each start the time from sending ``POST .../start`` to:

* ``post``: the POST's answer;
* ``first``: the first fired line, by the simulator's own record (its control port, ``record.firings`` of
  the job's wire id going above 0; polled every 10 ms from this process);

then the job is aborted and the next one started. The daemon's log is read for a device called lost during
the starts (``lost the link to the drive`` / ``driver_lost``) and counted (goal 0).

Loads: ``idle``, and ``busy``: 4 processes ``python -c 'while 1: pass'`` beside it (``--busy N``).

The baseline tree (``--baseline DIR``, default ``/work/wt/baseline``) runs in the same run, alternated with
this tree per (profile, load): a temp dir holding ``helixhost -> DIR/helixhost`` and ``helixsim -> DIR/sim``
goes first on the daemon's and the simulator's ``PYTHONPATH``.

    python bench/bench_start.py [--repeats 3] [--profiles helix-mini,helix-ref] [--loads idle,busy]
                                [--baseline /work/wt/baseline | --baseline ''] [--busy 4] [--links tcp,rtu]

Goals (issue 20): first line <= 2 s on helix-mini, <= 3 s on helix-ref idle, <= 5 s with 4 busy processes;
0 devices lost. Figures are medians (and maxima) over the repeats. Last line: one JSON object of named figures.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine_info import machine_info  # noqa: E402

KEY = "bench-start-key-0123456789"
HERE = Path(__file__).resolve().parents[1]
LOST = re.compile(r"lost the link to the drive|driver_lost|inkjet driver lost|called lost", re.I)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Http:
    def __init__(self, port: int):
        self.base = f"http://127.0.0.1:{port}"

    def call(self, method: str, path: str, body=None, timeout: float = 60.0):
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base + path, method=method, data=data,
                                     headers={"X-Api-Key": KEY, "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:
                return r.status, json.loads(r.read() or b"{}")
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read() or b"{}")


class Control:
    """The simulator's control port (JSON lines), one connection."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        self.f = self.sock.makefile("rwb")

    def status(self) -> dict:
        self.f.write(b'{"op": "status"}\n')
        self.f.flush()
        return json.loads(self.f.readline())

    def close(self) -> None:
        try:
            self.f.close()
            self.sock.close()
        except OSError:
            pass


def wait_for(pred, timeout: float, what: str, period: float = 0.1):
    t_end = time.monotonic() + timeout
    last = None
    while time.monotonic() < t_end:
        try:
            last = pred()
            if last:
                return last
        except OSError as e:
            last = e
        time.sleep(period)
    raise SystemExit(f"bench_start: {what} not reached in {timeout} s (last: {str(last)[:300]})")


def tree_path(src: str | None, tmp: Path) -> dict:
    env = dict(os.environ)
    env.pop("HELIXHOST_TEST_WORKER_DELAY_S", None)
    if src:
        d = tmp / "baseline-path"
        if not d.exists():
            d.mkdir()
            (d / "helixhost").symlink_to(Path(src) / "helixhost")
            (d / "helixsim").symlink_to(Path(src) / "sim")
        env["PYTHONPATH"] = str(d) + os.pathsep + env.get("PYTHONPATH", "")
        # its own profiles: an editable install maps helixhost.profiles to this tree's config/ whatever is imported
        env["HELIXHOST_CONFIG_DIR"] = str(Path(src) / "config")
    else:
        env["PYTHONPATH"] = str(HERE) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def stop(p):
    if p is not None and p.poll() is None:
        p.terminate()
        try:
            p.wait(20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def run_tree(src: str | None, profile: str, repeats: int, tmp: Path, link: str = "tcp") -> dict:
    """One simulator and one daemon of a tree; ``repeats`` starts. Returns lists of seconds. ``link`` ``rtu``:
    the drive on Modbus RTU over a pty and the inkjet driver on a pty, time scale 3 (issue 20)."""
    modbus, inkjet, control, http = free_port(), free_port(), free_port(), free_port()
    data = tmp / f"data-{http}"
    data.mkdir()
    log_file = data / "daemon.log"
    cfg = data / "helixhost.yaml"
    env = tree_path(src, tmp)
    links = (["--modbus-rtu-pty", "--inkjet-pty", "--time-scale", "3"] if link == "rtu" else
             ["--modbus-port", str(modbus), "--inkjet-port", str(inkjet)])
    sim = subprocess.Popen([sys.executable, "-m", "helixsim", *links, "--control-port", str(control)],
                           stdout=subprocess.PIPE, text=True, env=env, cwd=data, start_new_session=True)
    ready = json.loads(sim.stdout.readline() or "{}")
    tree = Path(src) if src else HERE
    # job after job into one build box: a tree with the interlock between jobs (issue 24) has it off, as the tests
    extra = {"print": {"build_box_interlock": False}} if (tree / "helixhost/host/buildbox.py").exists() else {}
    cfg.write_text(json.dumps({**extra,
        "server": {"host": "127.0.0.1", "port": http, "data_dir": str(data), "api_key": KEY,
                   "log_file": str(log_file)},
        "machine": {"profile": profile},
        "inkjet": {"url": ready.get("inkjet_url") or f"socket://127.0.0.1:{inkjet}"},
        "drive": {"url": ready.get("drive_url") or f"tcp://127.0.0.1:{modbus}", "map": "generic-cia402"}}))
    daemon = None
    ctl = None
    out = {"post": [], "first": [], "lost": 0, "errors": []}
    try:
        if not ready.get("ready"):
            raise SystemExit(f"bench_start: the simulator did not start ({sim.poll()})")
        daemon = subprocess.Popen([sys.executable, "-c", "import sys; from helixhost.cli import main; "
                                   "sys.exit(main())", "serve", "--config", str(cfg)], env=env, cwd=data,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        api = Http(http)
        wait_for(lambda: api.call("GET", "/api/printer", timeout=5)[1].get("state") == "idle", 90, "daemon idle")
        # the drop tile uploaded at connect (codec 2 on a protocol 1.1 driver), so no start waits for it
        ctl = Control(control)
        wait_for(lambda: (ctl.status().get("inkjet") or {}).get("tiles_loaded", 0) >= 1, 90, "tile at connect")
        # the warm slicing workers (a tree that reports them: "workers" in the status), as a daemon started a
        # while before its first job has them; the first start after this is reported apart as well
        t_w = time.monotonic()
        wait_for(lambda: (lambda w: w is None or w.get("warm", 0) >= w.get("workers", 1))(
            api.call("GET", "/api/printer", timeout=5)[1].get("workers")), 120, "workers warm")
        out["warm_wait_s"] = time.monotonic() - t_w
        time.sleep(1.0)                       # the daemon past its connect
        log0 = log_file.stat().st_size if log_file.exists() else 0
        for i in range(repeats):
            code, body = api.call("POST", "/api/jobs", {"file": "builtin:propeller", "name": f"start-{i}"})
            if code != 201:
                raise SystemExit(f"bench_start: queueing the job failed: {code} {body}")
            jid = body["job"]["id"]
            fired0 = (ctl.status().get("inkjet") or {}).get("lines_fired", 0)
            res = {}

            def post():
                t = time.monotonic()
                res["code"], res["body"] = api.call("POST", f"/api/jobs/{jid}/start", timeout=120)
                res["t"] = time.monotonic() - t
            t0 = time.monotonic()
            th = threading.Thread(target=post, daemon=True)
            th.start()
            first = None
            while time.monotonic() - t0 < 120:
                st = ctl.status().get("inkjet") or {}
                if int(st.get("lines_fired", 0)) != int(fired0) and (st.get("record") or {}).get("firings", 0) > 0:
                    first = time.monotonic() - t0
                    break
                if "code" in res and res["code"] >= 400:
                    break
                time.sleep(0.01)
            th.join(120)
            if res.get("code", 0) >= 400 or first is None:
                out["errors"].append(f"start {i}: POST {res.get('code')} {str(res.get('body'))[:200]}, "
                                     f"first line {first}")
            else:
                out["post"].append(res["t"])
                out["first"].append(first)
            print(f"    start {i}: POST answered {res.get('t', float('nan')):.2f} s, first line "
                  f"{first if first is None else round(first, 2)} s", flush=True)
            api.call("POST", f"/api/jobs/{jid}/abort", {})
            wait_for(lambda: api.call("GET", "/api/printer", timeout=5)[1].get("state") == "idle", 60,
                     "idle after abort")
            time.sleep(0.5)
        text = log_file.read_text(errors="replace")[log0:] if log_file.exists() else ""
        lost = [ln for ln in text.splitlines() if LOST.search(ln)]
        out["lost"] = len(lost)
        out["lost_lines"] = lost[:3]
        return out
    finally:
        if ctl is not None:
            ctl.close()
        stop(daemon)
        stop(sim)


def busy(n: int) -> list:
    return [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(n)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--profiles", default="helix-mini,helix-ref")
    ap.add_argument("--loads", default="idle,busy")
    ap.add_argument("--links", default="tcp", help="tcp, rtu (Modbus RTU + inkjet pty, time scale 3) or both")
    ap.add_argument("--busy", type=int, default=4, help="busy processes of the busy load")
    ap.add_argument("--baseline", default="/work/wt/baseline", help="baseline tree ('' for none)")
    args = ap.parse_args(argv)
    figures: dict = {"machine": machine_info(), "repeats": args.repeats, "busy_processes": args.busy}
    trees = [("this", None)] + ([("baseline", args.baseline)] if args.baseline else [])
    with tempfile.TemporaryDirectory(prefix="bench-start-") as td:
        if os.environ.get("BENCH_START_KEEP"):
            td = tempfile.mkdtemp(prefix="bench-start-keep-")
        tmp = Path(td)
        for link, profile, load in [(k, p, ld) for k in args.links.split(",") for p in args.profiles.split(",")
                                    for ld in args.loads.split(",")]:
            hogs = busy(args.busy) if load == "busy" else []
            try:
                for name, src in (trees if len(figures) % 2 else trees[::-1]):     # alternate the order
                    print(f"  {profile} {load} {link} {name}:", flush=True)
                    r = run_tree(src, profile, args.repeats, tmp, link)
                    key = f"{name}_{profile.replace('-', '_')}_{load}" + ("" if link == "tcp" else f"_{link}")
                    for what in ("first", "post"):
                        v = r[what]
                        figures[f"{key}_{what}_median_s"] = round(statistics.median(v), 3) if v else None
                        figures[f"{key}_{what}_max_s"] = round(max(v), 3) if v else None
                    figures[f"{key}_lost"] = r["lost"]
                    figures[f"{key}_failed_starts"] = len(r["errors"])
                    for e in r["errors"] + r.get("lost_lines", []):
                        print(f"    {e}", flush=True)
            finally:
                for h in hogs:
                    h.kill()
                    h.wait()
    print(json.dumps(figures, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
