"""Real-time print benchmark: helix-ref at its real 10 kHz line rate against the simulated machine.

The shared propeller (``../shared/models/propeller.stl``: metres -> mm, hub axis +y turned to +z,
largest body only, axis at radius ~250 mm), cut to a slab of ``--revs`` revolutions through its
blades (the densest part) and moved down to z0, printed by an in-process ``PrintController`` against
``helixhost-sim`` (a subprocess) at time scale 1, then again at rising time scales.

Figures: underruns (goal 0); the host's own CPU (this process: event loop + link threads; the
simulator and the worker processes excluded) in % of one core (goal <= 25 %), the workers' CPU
reported separately; event-loop lag p50/p99/max (goal p99 <= 5 ms); and the highest line rate the host
sustains, as two figures (the time scale is raised until the first underrun):

* ``full_speed_line_rate_hz``: 10 kHz x the highest time scale that ran, like every lower one, at full
  speed throughout (speed factor 1.0, no speed change) with no underrun: "highest line rate without
  underruns and without slowing the arm";
* ``max_effective_line_rate_hz``: the highest *effective* line rate (lines fired per second of streaming,
  ramps included) of any print without underruns, the arm slowed or not (``..._min_speed_factor`` says by
  how much). This is not a full-speed figure.

``--codec 2,1`` runs the whole measurement per line codec, in that order, in one run (``print.codec``:
2 = coverage runs on the driver's drop tile, uploaded once per simulator start and not counted in the
streaming figures but reported as ``tile_upload_s``; 1 = drop levels; auto = what the driver reports).

    python bench/bench_realtime.py [--codec 2,1] [--revs 4] [--sweep 2,3,4,6] [--sweep-revs 3]

Last line: one JSON object of named figures.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine_info import machine_info  # noqa: E402
from _rig import free_port, proc_cpu_s, start_sim, stop  # noqa: E402

from helixhost.machine import Machine  # noqa: E402
from helixhost.printer import PrintController  # noqa: E402
from helixhost.settings import Settings  # noqa: E402
from helixhost.store import JobStore  # noqa: E402

MODELS = Path(__file__).resolve().parents[1].parent / "shared" / "models"


def propeller_slab(machine: Machine, revs: int) -> trimesh.Trimesh:
    """The shared propeller in mm on helix-ref, cut to ``revs`` layers through the blades, at z0."""
    mesh = trimesh.load(MODELS / "propeller.stl", force="mesh")
    body = max(mesh.split(only_watertight=False), key=lambda b: len(b.faces))
    body.apply_scale(1000.0)
    body.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [1, 0, 0]))   # +y -> +z
    c = body.bounds.mean(axis=0)
    body.apply_translation([250.0 - c[0], -c[1], -body.bounds[0, 2]])
    # the blades: vertices far from the hub axis
    v = body.vertices
    r = ((v[:, 0] - 250.0) ** 2 + v[:, 1] ** 2) ** 0.5
    zb = v[r > 0.6 * r.max(), 2]
    z_mid = float(0.5 * (zb.min() + zb.max()))
    h = revs * machine.layer_mm
    lo = [body.bounds[0][0] - 1, body.bounds[0][1] - 1, z_mid - h / 2]
    hi = [body.bounds[1][0] + 1, body.bounds[1][1] + 1, z_mid + h / 2]
    slab = trimesh.boolean.intersection([body, trimesh.creation.box(bounds=[lo, hi])], engine="manifold")
    slab.apply_translation([0, 0, machine.z0_mm - slab.bounds[0][2]])
    return slab


async def one_print(stl: Path, machine: Machine, time_scale: float, work: Path, buffer_lines=None,
                    codec="auto") -> dict:
    mb, ink = free_port(), free_port()
    extra = ["--buffer-lines", str(buffer_lines)] if buffer_lines else []
    sim, ready = start_sim("--modbus-port", str(mb), "--inkjet-port", str(ink), "--time-scale", str(time_scale),
                           "--drive-map", "generic-cia402", *extra, stderr=None)
    try:
        settings = Settings.from_dict({
            "machine": {"profile": "helix-ref"}, "inkjet": {"url": ready["inkjet_url"]},
            "drive": {"url": f"tcp://127.0.0.1:{mb}", "poll_hz": 50},
            "print": {"lookahead_revs": 3, "workers": 2, "codec": codec}, "server": {"data_dir": str(work), "log_file": ""}},
            source="<bench>", base_dir=work)
        db = work / f"bench-{codec}-{time_scale:g}.db"
        store = JobStore(db, files_dir=work / "files")
        name = store.add_file("slab.stl", stl.read_bytes()) if "slab.stl" not in \
            [f["name"] for f in store.list_files()] else "slab.stl"
        job = store.create_job(name)
        pc = PrintController(settings, store, machine)
        await pc.start()
        sim_cpu0 = proc_cpu_s(sim.pid)
        try:
            cpu0, t0 = time.process_time(), time.monotonic()
            try:
                await pc.start_job(job["id"])
            except Exception as e:                 # reported as a figure, not a crash of the benchmark
                return {"state": "error", "message": str(e), "time_scale": time_scale}
            # streaming starts once prepared: measure the host from here
            cpu1, t1 = time.process_time(), time.monotonic()
            while pc.state not in ("idle", "error", "paused"):
                await asyncio.sleep(0.05)
            cpu2, t2 = time.process_time(), time.monotonic()
            rep = dict(pc.last_report or {})
            rep.update(state=pc.state, message=pc.message, time_scale=time_scale,
                       tile_upload_s=pc.tile_status.get("upload_s"), tile_bytes=pc.tile_status.get("bytes"),
                       host_cpu_s=round(cpu2 - cpu1, 3), print_wall_s=round(t2 - t1, 3),
                       prepare_wall_s=round(t1 - t0, 3), prepare_cpu_s=round(cpu1 - cpu0, 3),
                       host_cpu_pct_of_core=round(100 * (cpu2 - cpu1) / max(t2 - t1, 1e-9), 1),
                       # lines fired per wall second of streaming: the line rate the host sustained
                       effective_line_rate_hz=round(rep.get("lines_fired", 0)
                                                    / max(rep.get("streaming_s") or (t2 - t1), 1e-9), 1),
                       sim_cpu_s=round(proc_cpu_s(sim.pid) - sim_cpu0, 3))
        finally:
            await pc.close()
            store.close()
        return rep
    finally:
        stop(sim, wait_s=10)


async def main_async(args) -> dict:
    machine = Machine.load("helix-ref")
    info = machine_info()
    print(f"machine: {info['platform']}, {info['cpu_count']} cores, {info['cpu_model']}, python {info['python']}")
    print(machine.summary())
    if not (MODELS / "propeller.stl").is_file():
        print(f"{MODELS}/propeller.stl absent: nothing to benchmark")
        return {"skipped": "no shared models", **info}
    work = Path(tempfile.mkdtemp(prefix="bench-realtime-"))
    slab = propeller_slab(machine, args.revs)
    stl = work / "slab.stl"
    slab.export(stl)
    print(f"model: propeller slab {slab.bounds[0].round(1).tolist()}..{slab.bounds[1].round(1).tolist()} mm, "
          f"{len(slab.faces)} faces")
    if args.sweep_revs != args.revs:
        slab2 = propeller_slab(machine, args.sweep_revs)
        stl2 = work / "slab2.stl"
        slab2.export(stl2)
    else:
        stl2 = stl
    out = {"machine": info, "codecs": {}}
    t_all = time.monotonic()
    for codec in [c.strip() for c in args.codec.split(",") if c.strip()]:
        c = codec if codec == "auto" else int(codec)
        print(f"--- codec {codec}")
        t0 = time.monotonic()
        figs = await run_codec(c, machine, stl, stl2, work, args)
        figs["bench_wall_s"] = round(time.monotonic() - t0, 1)
        out["codecs"][str(codec)] = figs
        if len(out["codecs"]) == 1:
            out.update({k: v for k, v in figs.items() if k != "sweep"}, sweep=figs.get("sweep"))
    out["bench_wall_s"] = round(time.monotonic() - t_all, 1)
    return out


async def run_codec(codec, machine: Machine, stl: Path, stl2: Path, work: Path, args) -> dict:
    out: dict = {"codec": codec}
    rt = await one_print(stl, machine, 1.0, work, args.buffer_lines, codec)
    ok = rt["state"] == "idle"
    if "revolutions" not in rt:
        print(f"time scale 1: the print did not run: {rt['state']}: {rt['message']}")
        return {**out, "error": rt["message"]}
    print(f"time scale 1 ({machine.line_rate_hz:g} lines/s), codec {rt.get('codec')}: "
          f"tile upload {rt.get('tile_upload_s')} s, {rt['bytes_sent']} line bytes sent, {rt['revolutions']} revolutions, "
          f"{rt['lines_fired']}/{rt['lines_total']} lines fired, underruns {rt['underruns']}, "
          f"speed changes {rt['speed_changes']} (min factor {rt['min_speed_factor']}), "
          f"host CPU {rt['host_cpu_s']} s in {rt['print_wall_s']} s = {rt['host_cpu_pct_of_core']} % of a core, "
          f"effective {rt['effective_line_rate_hz']:.0f} lines/s, workers {rt['worker_cpu_s']} s CPU, sim {rt['sim_cpu_s']} s CPU, loop lag ms {rt['loop_lag_ms']}"
          + ("" if ok else f"; ended {rt['state']}: {rt['message']}"))
    # raise the time scale until the first underrun. Two figures: the highest nominal rate that ran at full
    # speed throughout (speed factor 1.0, like every lower time scale), and the highest effective rate of any
    # print without underruns (the controller may have slowed the arm for it)
    def full_speed(r):
        return r["state"] == "idle" and r["underruns"] == 0 and r["speed_changes"] == 0 \
            and r["min_speed_factor"] >= 1.0
    best = rt["effective_line_rate_hz"] if ok and rt["underruns"] == 0 else None
    best_ts = 1.0 if best is not None else None
    best_min_f = rt["min_speed_factor"] if best is not None else None
    full_ts = 1.0 if full_speed(rt) else None
    first_slow_ts = None if full_ts else 1.0
    sweep = []
    for ts in [float(x) for x in args.sweep.split(",") if x]:
        if best is None:
            break
        r = await one_print(stl2, machine, ts, work, args.buffer_lines, codec)
        if "revolutions" not in r:
            print(f"time scale {ts:g}: the print did not run: {r['message']}")
            sweep.append({"time_scale": ts, "state": r["state"], "message": r["message"]})
            break
        good = r["state"] == "idle" and r["underruns"] == 0
        sweep.append({"time_scale": ts, "underruns": r["underruns"], "speed_changes": r["speed_changes"],
                      "min_speed_factor": r["min_speed_factor"], "state": r["state"],
                      "effective_line_rate_hz": r["effective_line_rate_hz"],
                      "host_cpu_pct_of_core": r["host_cpu_pct_of_core"], "loop_lag_p99_ms": r["loop_lag_ms"]["p99"]})
        print(f"time scale {ts:g} (arm at up to {ts * machine.line_rate_hz:g} lines/s): underruns {r['underruns']}, "
              f"speed changes {r['speed_changes']} (min factor {r['min_speed_factor']}), state {r['state']}, "
              f"effective {r['effective_line_rate_hz']:.0f} lines/s, host CPU {r['host_cpu_pct_of_core']} %, "
              f"loop lag p99 {r['loop_lag_ms']['p99']} ms")
        if not good:
            break
        if full_speed(r) and first_slow_ts is None:
            full_ts = ts
        elif first_slow_ts is None:
            first_slow_ts = ts
        if r["effective_line_rate_hz"] > best:
            best, best_ts, best_min_f = r["effective_line_rate_hz"], ts, r["min_speed_factor"]
    print(f"full speed (factor 1.0 throughout, no underrun) up to time scale {full_ts} = "
          f"{(full_ts or 0) * machine.line_rate_hz:g} lines/s"
          + (f" (first slow-down at time scale {first_slow_ts:g})" if first_slow_ts else " (top of the sweep)")
          + f"; highest effective rate without underruns, slow-downs allowed: {best} lines/s at time scale "
            f"{best_ts} (lowest speed factor {best_min_f})")
    out.update({"codec": rt.get("codec"), "tile_upload_s": rt.get("tile_upload_s"),
                "tile_bytes": rt.get("tile_bytes"), "bytes_sent": rt.get("bytes_sent"),
                "prepare_wall_s": rt.get("prepare_wall_s"),
                "revolutions": rt["revolutions"], "underruns": rt["underruns"],
                "lines_fired": rt["lines_fired"], "lines_total": rt["lines_total"],
                "host_cpu_pct_of_core": rt["host_cpu_pct_of_core"], "host_cpu_s": rt["host_cpu_s"],
                "print_wall_s": rt["print_wall_s"], "worker_cpu_s": rt["worker_cpu_s"],
                "worker_cpu_pct_of_core": round(100 * (rt["worker_cpu_s"] or 0) / max(rt["print_wall_s"], 1e-9), 1),
                "sim_cpu_s": rt["sim_cpu_s"], "loop_lag_p50_ms": rt["loop_lag_ms"]["p50"],
                "loop_lag_p99_ms": rt["loop_lag_ms"]["p99"], "loop_lag_max_ms": rt["loop_lag_ms"]["max"],
                "speed_changes": rt["speed_changes"], "min_speed_factor": rt["min_speed_factor"],
                "effective_line_rate_hz": rt["effective_line_rate_hz"],
                "full_speed_line_rate_hz": full_ts * machine.line_rate_hz if full_ts else None,
                "full_speed_at_time_scale": full_ts, "first_slowdown_time_scale": first_slow_ts,
                "max_effective_line_rate_hz": best, "max_effective_at_time_scale": best_ts,
                "max_effective_min_speed_factor": best_min_f,
                "buffer_lines": args.buffer_lines or "sim default",
                "sweep": sweep})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--codec", default="2,1",
                    help="line codecs to measure, in order (comma list of auto, 1, 2; default 2,1)")
    ap.add_argument("--revs", type=int, default=4, help="revolutions printed at time scale 1")
    ap.add_argument("--sweep", default="2,3,4,6,8", help="time scales tried after time scale 1")
    ap.add_argument("--sweep-revs", type=int, default=3, help="revolutions per sweep print")
    ap.add_argument("--buffer-lines", type=int, default=None, help="simulated driver's line buffer (default: sim's)")
    ap.add_argument("--models", type=Path, default=None, help="the shared model corpus (default ../shared/models)")
    args = ap.parse_args()
    global MODELS
    MODELS = args.models or MODELS
    out = asyncio.run(main_async(args))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
