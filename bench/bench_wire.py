"""Wire figures for helix-ref: bytes on the wire per revolution, link utilisation at 10 kHz / 3 Mbaud,
compression ratio, host CPU from mesh to bytes per revolution (slicing + firing + encoding, one core).

Codec 1 (drop levels, DRLE) and codec 2 (protocol 1.1: coverage runs on the driver's tile) are measured on the
same revolutions in the same run; codec 2's CPU is slicing + run coding (no levels on the host), and its
one-off cost is the tile upload (bytes and seconds at 3 Mbaud, per machine profile, kept across jobs).

    python bench/bench_wire.py [--revs 5] [--models DIR]

Parts: the shared propeller (metres -> mm, hub axis +y -> +z, largest body, axis at r=250 mm, bottom z=0),
20mm-xyz-cube.stl x5 and torus.STL x40, both with their xy centre at the mid radius of the annulus, bottom z=0.
Last line: one JSON object of named figures.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from _machine_info import machine_info  # noqa: E402

from helixhost import protocol as P  # noqa: E402
from helixhost.datapath import FiringPlanner  # noqa: E402
from helixhost.machine import Machine  # noqa: E402
from helixhost.slicer import HelixSlicer  # noqa: E402

MODELS = ROOT.parent / "shared" / "models"
BAUD = 3_000_000


def propeller() -> trimesh.Trimesh:
    mesh = trimesh.load(MODELS / "propeller.stl", force="mesh")
    body = max(mesh.split(only_watertight=False), key=lambda b: len(b.faces))
    body.apply_scale(1000.0)
    body.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [1, 0, 0]))
    c = body.bounds.mean(axis=0)
    body.apply_translation([250.0 - c[0], -c[1], -body.bounds[0, 2]])
    return body


def placed(name: str, scale: float, m: Machine) -> trimesh.Trimesh:
    mesh = trimesh.load(MODELS / name, force="mesh")
    mesh.apply_scale(scale)
    c = mesh.bounds.mean(axis=0)
    r_mid = 0.5 * (m.r_min_mm + m.r_max_mm)
    mesh.apply_translation([r_mid - c[0], -c[1], -mesh.bounds[0, 2]])
    return mesh


def measure(name: str, mesh, m: Machine, revs: int) -> dict:
    t0 = time.process_time()
    sl = HelixSlicer(mesh, m)
    planner = FiringPlanner(m)
    setup = time.process_time() - t0
    rr = sl.revolutions
    # revolutions through the part's height (the propeller's blades sit in its lower fifth: sample densely there)
    picks = np.unique(np.linspace(rr.start + 1, rr.stop - 2, revs).astype(int))
    if name == "propeller":
        picks = np.unique(np.r_[picks, np.linspace(rr.start + 1, rr.start + len(rr) // 5, revs).astype(int)])
    L, N, bpp = m.lines_per_rev, m.num_nozzles, m.bits_per_pixel
    rows = []
    for n in picks:
        n = int(n)
        c0 = time.process_time()
        wire = 0
        t_enc = 0.0
        nblocks = 0
        for k0, lv in planner.revolution(sl, n, chunk_lines=4096):
            e0 = time.process_time()
            blocks = P.encode_line_blocks(n * L + k0, lv, bpp)
            t_enc += time.process_time() - e0
            wire += sum(P.frame_len(b) for b in blocks)
            nblocks += len(blocks)
        cpu = time.process_time() - c0
        # codec 2: slicing (runs) + run coding of the same revolution, in the print loop's 4096-line chunks
        c0 = time.process_time()
        runs = sl.runs(n)
        e0 = time.process_time()
        wire2 = 0
        nb2 = 0
        for k0 in range(0, L, 4096):
            b2 = P.encode_run_blocks(n * L + k0, runs, N, bpp, k0, min(L, k0 + 4096))
            wire2 += sum(P.frame_len(b) for b in b2)
            nb2 += len(b2)
        enc2 = time.process_time() - e0
        cpu2 = time.process_time() - c0
        rows.append({"rev": n, "wire_bytes": wire, "blocks": nblocks, "cpu_s": cpu, "encode_s": t_enc,
                     "c2_wire_bytes": wire2, "c2_blocks": nb2, "c2_cpu_s": cpu2, "c2_encode_s": enc2})
    raw = P.raw_line_bytes(L, N, bpp)
    wire = np.array([r["wire_bytes"] for r in rows], float)
    cpu = np.array([r["cpu_s"] for r in rows])
    enc = np.array([r["encode_s"] for r in rows])
    link_bps = BAUD / 10
    util = wire / m.rev_period_s / link_bps
    out = {"part": name, "revs_measured": len(rows), "setup_cpu_s": round(setup, 3),
           "wire_bytes_per_rev_median": int(np.median(wire)), "wire_bytes_per_rev_max": int(wire.max()),
           "utilisation_median": round(float(np.median(util)), 4), "utilisation_max": round(float(util.max()), 4),
           "compression_ratio_median": round(raw / float(np.median(wire)), 1),
           "compression_ratio_worst": round(raw / float(wire.max()), 1),
           "cpu_s_per_rev_median": round(float(np.median(cpu)), 4), "cpu_s_per_rev_max": round(float(cpu.max()), 4),
           "encode_s_per_rev_median": round(float(np.median(enc)), 4), "encode_s_per_rev_max": round(float(enc.max()), 4),
           "realtime_factor_median": round(m.rev_period_s / float(np.median(cpu)), 1),
           "realtime_factor_worst": round(m.rev_period_s / float(cpu.max()), 1)}
    w2 = np.array([r["c2_wire_bytes"] for r in rows], float)
    c2 = np.array([r["c2_cpu_s"] for r in rows])
    e2 = np.array([r["c2_encode_s"] for r in rows])
    u2 = w2 / m.rev_period_s / link_bps
    out["codec2"] = {"wire_bytes_per_rev_median": int(np.median(w2)), "wire_bytes_per_rev_max": int(w2.max()),
                     "utilisation_median": round(float(np.median(u2)), 5), "utilisation_max": round(float(u2.max()), 5),
                     "compression_ratio_median": round(raw / float(np.median(w2)), 1),
                     "compression_ratio_worst": round(raw / float(w2.max()), 1),
                     "cpu_s_per_rev_median": round(float(np.median(c2)), 4), "cpu_s_per_rev_max": round(float(c2.max()), 4),
                     "encode_s_per_rev_median": round(float(np.median(e2)), 4),
                     "encode_s_per_rev_max": round(float(e2.max()), 4),
                     "realtime_factor_worst": round(m.rev_period_s / float(c2.max()), 1)}
    for r in rows:
        print(f"  {name} rev {r['rev']:5d}: codec 1 {r['wire_bytes']:9d} B ({r['blocks']} frames), "
              f"utilisation {r['wire_bytes'] / m.rev_period_s / link_bps * 100:5.1f} %, cpu {r['cpu_s'] * 1000:6.1f} ms "
              f"(encode {r['encode_s'] * 1000:5.1f} ms) | codec 2 {r['c2_wire_bytes']:8d} B ({r['c2_blocks']} frames), "
              f"{r['c2_wire_bytes'] / m.rev_period_s / link_bps * 100:5.2f} %, cpu {r['c2_cpu_s'] * 1000:6.1f} ms "
              f"(encode {r['c2_encode_s'] * 1000:5.1f} ms)")
    return out


def tile_upload(m: Machine) -> dict:
    """Codec 2's one-off cost: the machine's tile on the wire (frames incl. overhead) at 3 Mbaud."""
    t0 = time.process_time()
    planner = FiringPlanner(m)
    t_plan = time.process_time() - t0
    t0 = time.process_time()
    tid = P.tile_id_of(planner.tile, m.bits_per_pixel)
    msgs = P.tile_messages(tid, planner.tile, m.bits_per_pixel)
    t_msgs = time.process_time() - t0
    wire = sum(P.frame_len(x) for x in msgs)
    return {"tile_id": f"{tid:#010x}", "period": planner.period, "nozzles": m.num_nozzles,
            "packed_bytes": msgs[0].total_bytes, "frames": len(msgs), "wire_bytes": wire,
            "seconds_at_3mbaud": round(wire / (BAUD / 10), 2), "host_cpu_s": round(t_msgs, 3),
            "planner_cpu_s": round(t_plan, 3)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--revs", type=int, default=5)
    ap.add_argument("--models", type=Path, default=None, help="the shared model corpus (default ../shared/models)")
    a = ap.parse_args()
    global MODELS
    MODELS = a.models or MODELS
    info = machine_info()
    print(f"machine: {info}")
    m = Machine.load("helix-ref")
    print(m.summary())
    print(f"raw line data: {P.raw_line_bytes(m.lines_per_rev, m.num_nozzles, m.bits_per_pixel)} B/rev = "
          f"{P.raw_line_bytes(m.line_rate_hz, m.num_nozzles, m.bits_per_pixel) / 1e6:.1f} MB/s; link "
          f"{BAUD} baud 8N1 = {BAUD / 10 / 1000:.0f} kB/s; real-time budget {m.rev_period_s:.3f} s/rev")
    figures = {"machine": info}
    tu = tile_upload(m)
    print(f"codec 2 tile upload (once per machine profile, kept by the driver across jobs): {json.dumps(tu)}")
    figures["tile_upload"] = tu
    if not MODELS.is_dir():
        print(f"{MODELS} absent: no figures")
        print(json.dumps(figures))
        return
    parts = [("propeller", propeller()), ("cube_x5", placed("20mm-xyz-cube.stl", 5.0, m)),
             ("torus_x40", placed("torus.STL", 40.0, m))]
    for name, mesh in parts:
        r = measure(name, mesh, m, a.revs)
        print(f"{name}: {json.dumps(r)}")
        figures[name] = r
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
