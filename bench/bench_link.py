"""Inkjet link reliability benchmark: spurious retransmits on a lossless link under CPU load, and the time
to recover from a frame that really was lost.

Both parts run the real ``helixhost-sim`` (its own process, loopback TCP) and the host's link in this
process, once with the link of this tree and once with the baseline link (``helixhost/link.py`` as of
``--baseline-rev``, loaded from git in place of ``helixhost.link.InkjetLink``), in the same run.

1. **Lossless, CPU loaded.** A whole helix-mini print of the built-in propeller (30 revolutions, codec auto =
   tile upload + coverage runs, the demo's job) by the in-process ``PrintController`` at ``--time-scale``
   (default 3, the demo's), paused after ~1/3 and resumed, while ``--load`` busy processes (default 3 on
   the 2-core machine; each stops by itself after ``--load-s`` seconds, and is stopped by pid at the end
   of its print) keep every core busy. Figures: the link's retransmits over the whole print (tile upload
   included), NAKs, late ticks; the simulated driver's own counters (lines fired twice, underruns) say the
   print was right. Any retransmit there is spurious: nothing on loopback TCP loses a byte.
2. **Recovery after a dropped frame.** A frame-aware TCP proxy between host and driver drops exactly one
   chosen sequenced frame (or flips one bit in it), once; recovery time = from the moment the proxy threw it
   away to the moment the driver's STATUS acks it, both seen by the proxy itself (not by the link):
   ``mid`` = more frames follow (driver NAKs the gap); ``tail`` = the last frame before the host goes
   quiet (only a timer can find it); ``tail-corrupt`` = the last frame, damaged (the driver's frame-error
   count grows). ``--drops`` trials each, median and max. CPU load as in part 1.

    python bench/bench_link.py [--prints 2] [--drops 8] [--load 3] [--time-scale 3] [--baseline-rev REV]

Last line: one JSON object of named figures.
"""
from __future__ import annotations

import argparse
import asyncio
import importlib.util
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine_info import machine_info  # noqa: E402

import helixhost.link as LINK  # noqa: E402
import helixhost.printer as PRINTER  # noqa: E402
from helixhost import protocol as P  # noqa: E402
from helixhost.builtin import propeller  # noqa: E402
from helixhost.machine import Machine  # noqa: E402
from helixhost.settings import Settings  # noqa: E402
from helixhost.store import JobStore  # noqa: E402
from helixsim.proxy import FrameDropProxy  # noqa: E402

BASELINE_REV = "387e46a"          # the last commit before the retransmission-timer fix
CURRENT_LINK = LINK.InkjetLink


# ---------------------------------------------------------------------------- processes (stopped by pid)
class Procs:
    def __init__(self):
        self.procs: list[subprocess.Popen] = []

    def start(self, args, **kw) -> subprocess.Popen:
        p = subprocess.Popen(args, start_new_session=True, **kw)
        self.procs.append(p)
        return p

    def stop(self, p: subprocess.Popen) -> None:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)

    def stop_all(self) -> None:
        for p in reversed(self.procs):
            self.stop(p)
        self.procs.clear()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class CpuLoad:
    """``n`` busy processes, each ending by itself after ``seconds`` (bounded even if this script dies)."""

    def __init__(self, procs: Procs, n: int, seconds: float):
        code = f"import time\nt=time.monotonic()+{float(seconds)}\nwhile time.monotonic()<t: pass\n"
        self.procs = procs
        self.ps = [procs.start([sys.executable, "-c", code]) for _ in range(n)]

    def stop(self) -> None:
        for p in self.ps:
            self.procs.stop(p)


def start_sim(procs: Procs, record: Path, time_scale: float) -> dict:
    mb, ink, ctl = free_port(), free_port(), free_port()
    p = procs.start([sys.executable, "-m", "helixsim", "--modbus-port", str(mb), "--inkjet-port", str(ink),
                     "--control-port", str(ctl), "--time-scale", str(time_scale), "--record", str(record)],
                    stdout=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    if not line:
        raise RuntimeError(f"helixhost-sim exited ({p.wait()}) before it was ready")
    ready = json.loads(line)
    ready.update(proc=p, modbus_port=mb, inkjet_port=ink, control_port=ctl)
    return ready


def sim_control(ready: dict, **op) -> dict:
    with socket.create_connection(("127.0.0.1", ready["control_port"]), timeout=5) as s:
        s.sendall((json.dumps(op) + "\n").encode())
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    return json.loads(buf)


def baseline_link_class(rev: str):
    """``InkjetLink`` from ``helixhost/link.py`` at git revision ``rev`` (its relative imports resolve to
    this tree's helixhost, so only the link differs)."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:helixhost/link.py"], capture_output=True,
                         text=True)
    if src.returncode != 0:
        raise SystemExit(f"bench_link: cannot read helixhost/link.py at {rev}: {src.stderr.strip()}; pass "
                         f"--baseline-rev with a commit of this repository, or --no-baseline")
    d = Path(tempfile.mkdtemp(prefix="bench-link-"))
    f = d / "link_baseline.py"
    f.write_text(src.stdout)
    spec = importlib.util.spec_from_file_location("helixhost._link_baseline", f)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    shutil.rmtree(d, ignore_errors=True)
    return mod.InkjetLink


# ---------------------------------------------------------------------------- part 1: a whole print
async def one_print(link_cls, time_scale: float, load_n: int, load_s: float, pause: bool) -> dict:
    LINK.InkjetLink = link_cls           # the controller imports it from helixhost.link when it connects
    procs = Procs()
    tmp = Path(tempfile.mkdtemp(prefix="bench-link-print-"))
    store = pc = None
    try:
        ready = start_sim(procs, tmp / "rec", time_scale)
        machine = Machine.load("helix-mini")
        cfg = {"server": {"port": 0, "data_dir": str(tmp), "log_file": ""},
               "machine": {"profile": "helix-mini"}, "inkjet": {"url": ready["inkjet_url"]},
               "drive": {"url": f"tcp://127.0.0.1:{ready['modbus_port']}", "map": "generic-cia402"},
               "print": {"accel_rps2": 2.0}}
        store = JobStore(tmp / "jobs.db", files_dir=tmp / "files")
        pc = PRINTER.PrintController(Settings.from_dict(cfg, source="<bench>", base_dir=tmp), store, machine,
                                     record_dir=tmp / "rec")
        await pc.start()
        stl = tmp / "propeller.stl"
        propeller(machine).export(stl)
        job = store.create_job(store.add_file("propeller.stl", stl.read_bytes()))
        load = CpuLoad(procs, load_n, load_s)
        t0 = time.monotonic()
        try:
            await pc.start_job(job["id"])
            paused = False
            self_pauses = []
            while pc.state not in ("idle", "error"):
                if time.monotonic() - t0 > load_s:
                    raise RuntimeError(f"print not done after {load_s} s ({pc.state}: {pc.message})")
                if pc.state == "paused":          # paused by the engine (an underrun on a starved machine)
                    if len(self_pauses) >= 3:
                        raise RuntimeError(f"the print paused by itself a fourth time: {pc.message}")
                    self_pauses.append(pc.message)
                    await asyncio.sleep(0.5)
                    await pc.resume()
                    continue
                if pause and not paused and pc.info is not None and pc.state == "printing":
                    last = pc.status()["last_fired"] or -1
                    if last >= pc.info.first_line + pc.info.total_lines // 3:
                        await pc.pause()
                        await asyncio.sleep(0.5)
                        await pc.resume()
                        paused = True
                await asyncio.sleep(0.02)
        finally:
            load.stop()
        wall = time.monotonic() - t0
        if pc.state != "idle":
            raise RuntimeError(f"print failed: {pc.message}")
        rep = pc.last_report
        ln = pc.link
        st = ln.stats
        drv = sim_control(ready, op="status")["inkjet"]
        return {"retransmits": st["retransmits"], "retransmit_events": st["retransmit_events"],
                "naks": st["naks"], "late_ticks": st.get("late_ticks"), "frames_tx": st["frames_tx"],
                "why": st.get("retransmit_log"),
                "rto_s": st["rto_s"], "srtt_s": st["rtt_s"], "segments": rep["segments"],
                "underruns": drv["underruns"], "lines_fired_twice": drv.get("lines_fired_twice"),
                "lines_fired": drv["lines_fired"], "lines_total": rep["lines_total"], "wall_s": round(wall, 1),
                "self_pauses": self_pauses}
    finally:
        try:
            if pc is not None:
                await asyncio.wait_for(pc.close(), 30)
            if store is not None:
                store.close()
        finally:
            procs.stop_all()
            LINK.InkjetLink = CURRENT_LINK
            shutil.rmtree(tmp, ignore_errors=True)


# ---------------------------------------------------------------------------- part 2: one dropped frame
async def drops(link_cls, trials: int, load_n: int, load_s: float) -> dict:
    procs = Procs()
    tmp = Path(tempfile.mkdtemp(prefix="bench-link-drop-"))
    out = {"mid": [], "tail": [], "tail-corrupt": []}
    link = proxy = None
    N, L = 64, 4000
    lv = P.encode_line_blocks(0, np.full((40, N), 2, np.uint8), 2, max_payload=1024,
                              max_lines=8)          # 5 blocks of 8 lines
    try:
        ready = start_sim(procs, tmp / "rec", 1.0)
        proxy = FrameDropProxy(ready["inkjet_port"])
        pport = await proxy.start()
        link = link_cls(f"socket://127.0.0.1:{pport}")
        await link.open()
        load = CpuLoad(procs, load_n, load_s)
        try:
            for k in range(trials):
                for mode in out:
                    await link.configure(100 + k, N, 2, L, 0, 10 * L)       # flushes the driver's buffer
                    await asyncio.sleep(0.05)
                    nxt = link._seq
                    if mode == "mid":
                        proxy.arm(nxt + 1, "drop")          # the second of five: four more follow it
                        for b in lv:
                            await link.send_block(b)
                    else:
                        proxy.arm(nxt, "drop" if mode == "tail" else "corrupt")
                        await link.send_block(lv[0])        # and nothing after it
                    t_end = time.monotonic() + 10
                    while proxy.t_acked is None and time.monotonic() < t_end:
                        await asyncio.sleep(0.002)
                    await link.drain(10)
                    if proxy.t_lost is None or proxy.t_acked is None:
                        raise RuntimeError(f"{mode}: the dropped frame was not recovered within 10 s")
                    out[mode].append(proxy.t_acked - proxy.t_lost)
        finally:
            load.stop()
        st = link.stats
        res = {}
        for mode, v in out.items():
            res[mode] = {"median_ms": round(1000 * statistics.median(v), 1), "max_ms": round(1000 * max(v), 1),
                         "n": len(v)}
        res["retransmits"] = st["retransmits"]
        res["rto_s"] = round(st["rto_s"], 4)
        return res
    finally:
        if link is not None:
            await link.close()
        if proxy is not None:
            await proxy.close()
        procs.stop_all()
        shutil.rmtree(tmp, ignore_errors=True)


# ---------------------------------------------------------------------------- main
async def amain(a) -> dict:
    links = [("current", CURRENT_LINK)]
    if not a.no_baseline:
        links.append((f"baseline {a.baseline_rev}", baseline_link_class(a.baseline_rev)))
    fig = {}
    for name, cls in links:
        key = "current" if name == "current" else "baseline"
        prints = []
        for i in range(a.prints):
            r = await one_print(cls, a.time_scale, a.load, a.load_s, pause=True)
            print(f"[{name}] print {i + 1}/{a.prints} (pause+resume, {a.load} busy processes): "
                  f"{r['retransmits']} retransmits in {r['retransmit_events']} events, {r['naks']} NAKs, "
                  f"late ticks {r['late_ticks']}, {r['frames_tx']} frames, rto {r['rto_s']:.3f} s, "
                  f"srtt {r['srtt_s']}, driver: {r['lines_fired']} fired / {r['lines_total']}, "
                  f"twice {r['lines_fired_twice']}, underruns {r['underruns']}, {r['wall_s']} s"
                  + (f", paused by itself {len(r['self_pauses'])}x" if r["self_pauses"] else "")
                  + (f", why: {r['why']}" if r["why"] else ""), flush=True)
            prints.append(r)
        d = await drops(cls, a.drops, a.load, a.load_s)
        for mode in ("mid", "tail", "tail-corrupt"):
            print(f"[{name}] recovery after one {mode} frame lost: median {d[mode]['median_ms']} ms, "
                  f"max {d[mode]['max_ms']} ms over {d[mode]['n']}", flush=True)
        fig[key] = {"retransmits_per_print": [p["retransmits"] for p in prints],
                    "retransmits_median": statistics.median(p["retransmits"] for p in prints) if prints else None,
                    "lines_fired_twice": sum(p["lines_fired_twice"] or 0 for p in prints),
                    "underruns": sum(p["underruns"] for p in prints),
                    "recovery_mid_ms": d["mid"]["median_ms"], "recovery_tail_ms": d["tail"]["median_ms"],
                    "recovery_tail_corrupt_ms": d["tail-corrupt"]["median_ms"],
                    "recovery_max_ms": max(d[m]["max_ms"] for m in ("mid", "tail", "tail-corrupt"))}
    return fig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--prints", type=int, default=2, help="whole prints per link version (default 2)")
    ap.add_argument("--drops", type=int, default=8, help="dropped-frame trials per case (default 8)")
    ap.add_argument("--load", type=int, default=3, help="busy processes during the runs (default 3)")
    ap.add_argument("--load-s", type=float, default=240.0, help="each busy process ends after this (s)")
    ap.add_argument("--time-scale", type=float, default=3.0, help="simulator time scale for the prints")
    ap.add_argument("--baseline-rev", default=BASELINE_REV, help=f"git revision of the baseline link "
                                                                 f"(default {BASELINE_REV})")
    ap.add_argument("--no-baseline", action="store_true", help="measure only this tree's link")
    a = ap.parse_args()

    def _term(signum, frame):         # stop what this script started (finally blocks) on SIGTERM too
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, _term)
    info = machine_info()
    print(f"machine: {info}")
    print(f"load: {a.load} busy processes on {os.cpu_count()} cores during every run")
    fig = asyncio.run(amain(a))
    fig["machine"] = info
    fig["load_processes"] = a.load
    print(json.dumps(fig))


if __name__ == "__main__":
    main()
