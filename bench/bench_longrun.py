"""Long-run health of one daemon: N consecutive jobs (and a soak), measured from outside the daemon.

A real ``helixhost serve`` process and a real ``helixhost-sim`` (separate processes, loopback), jobs
queued and started over the HTTP API exactly as an operator does: the built-in propeller cut to its first
``--height-mm`` mm, printed ``--jobs`` times one after the other. After every job (the printer idle
again) the daemon is read from ``/proc/<pid>``: RSS (VmRSS), open file descriptors (``/proc/pid/fd``),
threads, live child processes (pipeline workers left behind) and the SQLite files (``helixhost.db`` +
``-wal``). Per job also: start-to-first-line (from the start request until the simulated driver's own
record holds a line of the job), the job's loop-lag p99 and underruns (its report).

The bound (checked; exit status 1 when broken): after ``--warmup`` jobs, growth per job (least-squares
slope over the remaining jobs) at most ``--rss-kb-per-job`` KB of RSS and ``--db-kb-per-job`` KB of SQLite,
and no growth at all of fds, threads and child processes (last == the value after warm-up, +-1 fd).

``--soak-s S``: after the jobs, this tree's daemon with a fresh simulator at ``--soak-time-scale`` prints
back to back for S wall seconds, reporting the per-job loop-lag p99 (median, max), underruns and the same
resource figures at the start and end. ``--baseline-src DIR`` runs the jobs first for another tree
(e.g. ``git archive BASE helixhost | tar -x -C /tmp/base``), same run.

    python bench/bench_longrun.py [--jobs 20] [--time-scale 10] [--soak-s 0] [--machine helix-mini]

Last line: one JSON object of named figures.
"""
from __future__ import annotations

import argparse
import json
import os
import sqlite3
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine_info import machine_info  # noqa: E402
from _rig import (Http, RigError, daemon_config, free_port, sim_control, small_part_stl, start_daemon,  # noqa: E402
                  start_sim, stop)


def proc_figures(pid: int, data: Path) -> dict:
    """RSS, fds, threads, live children and SQLite bytes of the daemon, read from /proc and the data dir."""
    st = {k: v for k, v in (ln.split(":", 1) for ln in Path(f"/proc/{pid}/status").read_text().splitlines())}
    kids = 0
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                raw = (p / "stat").read_text()
                if int(raw[raw.rindex(")") + 2:].split()[1]) == pid:
                    kids += 1
            except (OSError, ValueError, IndexError):
                pass
    files = sum(f.stat().st_size for f in data.glob("helixhost.db*") if f.is_file())
    # the database's own size (pages in use, WAL included: what the jobs keep) apart from the files on disk
    # (the WAL file grows to its checkpoint size, ~4 MB, and is then reused: not growth)
    with sqlite3.connect(f"file:{data / 'helixhost.db'}?mode=ro", uri=True, timeout=10) as c:
        pages, free, size = (c.execute(f"PRAGMA {k}").fetchone()[0] for k in ("page_count", "freelist_count",
                                                                              "page_size"))
    return {"rss_kb": int(st["VmRSS"].split()[0]), "fds": len(os.listdir(f"/proc/{pid}/fd")),
            "threads": int(st["Threads"]), "children": kids, "db_kb": round((pages - free) * size / 1024, 1),
            "db_files_kb": round(files / 1024, 1)}


def settled_figures(pid: int, data: Path, timeout_s: float = 10.0) -> dict:
    """proc_figures once fds, threads and children hold still for 0.5 s: the printer reports idle while the
    job's worker pool may still be winding down (a passing spike is not growth)."""
    t_end = time.monotonic() + timeout_s
    f = proc_figures(pid, data)
    while time.monotonic() < t_end:
        time.sleep(0.5)
        g = proc_figures(pid, data)
        if all(g[k] == f[k] for k in ("fds", "threads", "children")):
            return g
        f = g
    return f


def slope(ys: list[float]) -> float:
    """Least-squares growth per step of ys (0 for fewer than 2 points)."""
    n = len(ys)
    if n < 2:
        return 0.0
    xm, ym = (n - 1) / 2, sum(ys) / n
    return sum((i - xm) * (y - ym) for i, y in enumerate(ys)) / sum((i - xm) ** 2 for i in range(n))


class Rig:
    """The simulator and a daemon (``src`` first on PYTHONPATH, or this tree), on free loopback ports."""

    def __init__(self, tmp: Path, src: str | None, profile: str, time_scale: float):
        self.modbus, self.inkjet, self.ctl, self.http = free_port(), free_port(), free_port(), free_port()
        self.data = tmp / f"data-{self.http}"
        self.data.mkdir()
        cfg = daemon_config(self.data, self.http, f"socket://127.0.0.1:{self.inkjet}", self.modbus, profile,
                            log_file=str(self.data / "daemon.log"), print={"codec": "auto"})
        self.sim, _ = start_sim("--modbus-port", str(self.modbus), "--inkjet-port", str(self.inkjet),
                                "--control-port", str(self.ctl), "--time-scale", str(time_scale))
        self.daemon = start_daemon(cfg, src)
        self.api = Http(self.http)

    def close(self) -> None:
        stop(self.daemon, self.sim, wait_s=20)

    def report_of(self, jid: int) -> dict:
        for ev in self.api.json("GET", "/api/history?limit=200")["events"]:
            if ev.get("job_id") == jid and ev.get("kind", ev.get("type")) == "report":
                try:
                    return json.loads(ev.get("message") or ev.get("text") or "{}")
                except ValueError:
                    pass
        return {}

    def one_job(self, fname: str, timeout_s: float, abort_at_first_line: bool = False) -> dict:
        job = self.api.json("POST", "/api/jobs", {"file": fname})["job"]
        jid = job["id"]
        t0 = time.monotonic()
        self.api.json("POST", f"/api/jobs/{jid}/start")
        first = None
        t_end = t0 + timeout_s
        while time.monotonic() < t_end:
            if first is None:
                rec = (sim_control(self.ctl, op="status").get("inkjet") or {}).get("record") or {}
                if rec.get("lines", 0) > 0 and rec.get("job_id") == (jid & 0xFFFFFFFF):
                    first = time.monotonic() - t0
                    if abort_at_first_line:
                        self.api.json("POST", f"/api/jobs/{jid}/abort")
            st = self.api.json("GET", f"/api/jobs/{jid}")["job"]["state"]
            if st in ("completed", "failed", "aborted", "interrupted"):
                break
            if st == "paused":                       # an underrun on a starved machine: count it, go on
                self.api.json("POST", f"/api/jobs/{jid}/resume")
            time.sleep(0.02 if first is None else 0.2)
        else:
            raise SystemExit(f"bench_longrun: job {jid} not finished after {timeout_s} s "
                             f"({self.api.printer().get('message')})")
        self.api.wait_state(("idle",), 60)
        rep = self.report_of(jid)
        return {"job": jid, "state": st, "first_line_s": None if first is None else round(first, 3),
                "wall_s": round(time.monotonic() - t0, 2), "underruns": int(rep.get("underruns", 0) or 0),
                "loop_lag_p99_ms": (rep.get("loop_lag_ms") or {}).get("p99"),
                "tile_uploaded": rep.get("tile_uploaded")}


def run(a, src: str | None, tmp: Path, label: str) -> dict:
    rig = Rig(tmp, src, a.machine, a.time_scale)
    try:
        rig.api.wait_state(("idle",), 120)
        if a.settle_s:
            time.sleep(a.settle_s)                # the operator comes some time after the daemon connected
        fname = rig.api.upload("longrun.stl", small_part_stl(a.machine, a.height_mm))
        pid = rig.daemon.pid
        rows, figs = [], []
        for i in range(a.jobs):
            r = rig.one_job(fname, a.job_timeout_s, a.first_line_only)
            f = settled_figures(pid, rig.data)
            rows.append(r)
            figs.append(f)
            print(f"  {label} job {i + 1:2d}: {r['state']}, first line {r['first_line_s']} s, {r['wall_s']} s, "
                  f"underruns {r['underruns']}, loop lag p99 {r['loop_lag_p99_ms']} ms, tile uploaded "
                  f"{r['tile_uploaded']} | rss {f['rss_kb'] / 1024:.1f} MB, fds {f['fds']}, threads {f['threads']}, "
                  f"children {f['children']}, sqlite {f['db_kb']:.0f} KB ({f['db_files_kb']:.0f} KB on disk)",
                  flush=True)
        out = {"jobs": len(rows), "jobs_completed": sum(r["state"] in ("completed", "aborted" if a.first_line_only
                                                                       else "completed") for r in rows),
               "first_line_s_first_job": rows[0]["first_line_s"],
               "first_line_s_median": statistics.median(r["first_line_s"] or 0 for r in rows),
               "underruns": sum(r["underruns"] for r in rows)}
        w = min(a.warmup, len(figs) - 1)
        tail = figs[w:]
        out.update({
            "rss_mb_start": round(figs[0]["rss_kb"] / 1024, 1), "rss_mb_end": round(figs[-1]["rss_kb"] / 1024, 1),
            "rss_kb_per_job": round(slope([f["rss_kb"] for f in tail]), 1),
            "db_kb_per_job": round(slope([f["db_kb"] for f in tail]), 2), "db_kb_end": figs[-1]["db_kb"],
            "db_files_kb_end": figs[-1]["db_files_kb"],
            "fds_after_warmup": tail[0]["fds"], "fds_end": figs[-1]["fds"], "fds_max": max(f["fds"] for f in tail),
            "threads_after_warmup": tail[0]["threads"], "threads_end": figs[-1]["threads"],
            "children_end": figs[-1]["children"], "children_max": max(f["children"] for f in figs)})
        ok = (out["rss_kb_per_job"] <= a.rss_kb_per_job and out["db_kb_per_job"] <= a.db_kb_per_job
              and out["fds_max"] <= out["fds_after_warmup"] + 1 and out["threads_end"] <= out["threads_after_warmup"]
              and out["children_end"] <= tail[0]["children"] and out["jobs_completed"] == out["jobs"])
        out["bound_ok"] = ok
        return out
    finally:
        rig.close()


def soak(a, tmp: Path) -> dict:
    """This tree's daemon, a fresh simulator at ``--soak-time-scale``: jobs back to back for soak_s wall s."""
    rig = Rig(tmp, None, a.machine, a.soak_time_scale)
    try:
        rig.api.wait_state(("idle",), 120)
        fname = rig.api.upload("soak.stl", small_part_stl(a.machine, a.height_mm))
        return soak_jobs(a, rig, fname, "soak")
    finally:
        rig.close()


def soak_jobs(a, rig: Rig, fname: str, label: str) -> dict:
    t_end = time.monotonic() + a.soak_s
    rows = []
    f0 = proc_figures(rig.daemon.pid, rig.data)
    while time.monotonic() < t_end:
        rows.append(rig.one_job(fname, a.job_timeout_s))
        if len(rows) % 10 == 0:
            f = proc_figures(rig.daemon.pid, rig.data)
            lags = [r["loop_lag_p99_ms"] for r in rows if r["loop_lag_p99_ms"] is not None]
            print(f"  {label} soak: {len(rows)} jobs, {a.soak_s - (t_end - time.monotonic()):.0f} s, underruns "
                  f"{sum(r['underruns'] for r in rows)}, loop lag p99 median {statistics.median(lags):.2f} ms, max "
                  f"{max(lags):.2f} ms | rss {f['rss_kb'] / 1024:.1f} MB, fds {f['fds']}, threads {f['threads']}, "
                  f"sqlite {f['db_kb']:.0f} KB", flush=True)
    f1 = proc_figures(rig.daemon.pid, rig.data)
    lags = [r["loop_lag_p99_ms"] for r in rows if r["loop_lag_p99_ms"] is not None] or [0.0]
    return {"soak_s": a.soak_s, "soak_jobs": len(rows), "soak_completed": sum(r["state"] == "completed" for r in rows),
            "soak_underruns": sum(r["underruns"] for r in rows),
            "soak_loop_lag_p99_ms_median": round(statistics.median(lags), 3),
            "soak_loop_lag_p99_ms_max": round(max(lags), 3),
            "soak_rss_mb_start": round(f0["rss_kb"] / 1024, 1), "soak_rss_mb_end": round(f1["rss_kb"] / 1024, 1),
            "soak_fds_start": f0["fds"], "soak_fds_end": f1["fds"], "soak_threads_start": f0["threads"],
            "soak_threads_end": f1["threads"], "soak_db_kb_end": f1["db_kb"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=5, help="jobs before the growth bound applies")
    ap.add_argument("--machine", default="helix-mini")
    ap.add_argument("--height-mm", type=float, default=2.0, help="the propeller cut to this height (job size)")
    ap.add_argument("--time-scale", type=float, default=10.0, help="the simulator's time scale")
    ap.add_argument("--settle-s", type=float, default=5.0, help="wait after the daemon is idle before the first job")
    ap.add_argument("--job-timeout-s", type=float, default=600.0)
    ap.add_argument("--rss-kb-per-job", type=float, default=512.0, help="bound: RSS growth per job after warm-up")
    ap.add_argument("--db-kb-per-job", type=float, default=64.0, help="bound: SQLite growth per job after warm-up")
    ap.add_argument("--first-line-only", action="store_true",
                    help="abort each job at its first line (start-to-first-line on a large machine, e.g. helix-ref)")
    ap.add_argument("--soak-s", type=float, default=0.0, help="then print back to back for this many wall seconds")
    ap.add_argument("--soak-time-scale", type=float, default=20.0, help="the simulator's time scale in the soak")
    ap.add_argument("--baseline-src", default=None, help="source tree of the daemon to compare against (run first)")
    a = ap.parse_args(argv)
    info = machine_info()
    print(f"machine: {info['platform']}, {info['cpu_count']} cores, {info['cpu_model']}, python {info['python']}")
    print(f"load average at start: {os.getloadavg()[0]:.2f}; {a.jobs} jobs of {a.machine}, time scale {a.time_scale:g}")
    figures: dict = {}
    with tempfile.TemporaryDirectory(prefix="bench-longrun-") as d:
        runs = ([("baseline_", a.baseline_src)] if a.baseline_src else []) + [("", None)]
        for prefix, src in runs:
            r = run(a, src, Path(d), "baseline" if prefix else "this tree")
            figures.update({prefix + k: v for k, v in r.items()})
        if a.baseline_src:
            for k in ("first_line_s_first_job", "first_line_s_median"):
                b = figures.get("baseline_" + k)
                figures["ratio_" + k] = round(figures[k] / b, 3) if b and figures.get(k) is not None else None
        if a.soak_s > 0:
            figures.update(soak(a, Path(d)))
    figures.update(machine=a.machine, time_scale=a.time_scale, soak_time_scale=a.soak_time_scale if a.soak_s else None,
                   warmup=a.warmup, bound_rss_kb_per_job=a.rss_kb_per_job, bound_db_kb_per_job=a.db_kb_per_job,
                   cpu_count=info["cpu_count"], load_avg=round(os.getloadavg()[0], 2))
    print(json.dumps(figures, sort_keys=True))
    return 0 if figures.get("bound_ok") else 1


if __name__ == "__main__":
    try:
        sys.exit(main())
    except RigError as e:
        sys.exit(f"bench_longrun: {e}")
