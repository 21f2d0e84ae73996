"""Hardware in the loop: a real ``helixhost-sim`` process on loopback sockets, the PrintController
in-process: whole prints bit-identical to the slicing, pause/resume, abort, faults, a starved host."""
from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from conftest import PYTHON, free_port
from helixhost.builtin import propeller
from helixhost.machine import Machine
from helixhost.printer import PrintController, PrintError
from helixhost.settings import Settings
from helixhost.store import JobStore

pytestmark = pytest.mark.timeout(180)


# ---------------------------------------------------------------------------- harness (also used by
# test_recovery_hil.py)
class Sim:
    """``helixhost-sim`` as a subprocess: Modbus drive + inkjet driver on free ports, recording."""

    def __init__(self, procs, record: Path, time_scale: float = 10.0, extra=()):
        self.record = Path(record)
        self.time_scale = time_scale
        self.modbus_port, self.inkjet_port, self.control_port = free_port(), free_port(), free_port()
        self.proc = procs.start([PYTHON, "-m", "helixsim", "--modbus-port", str(self.modbus_port),
                                 "--inkjet-port", str(self.inkjet_port), "--control-port", str(self.control_port),
                                 "--time-scale", str(time_scale), "--record", str(self.record), *extra],
                                stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"helixhost-sim exited ({self.proc.wait()}) before it was ready")
        self.ready = json.loads(line)
        assert self.ready["ready"] is True

    def control(self, **op) -> dict:
        with socket.create_connection(("127.0.0.1", self.control_port), timeout=5) as s:
            s.sendall((json.dumps(op) + "\n").encode())
            buf = b""
            while not buf.endswith(b"\n"):
                chunk = s.recv(65536)
                if not chunk:
                    break
                buf += chunk
        return json.loads(buf)

    def settings_dict(self, data_dir: Path, **print_kw) -> dict:
        pr = {"lookahead_revs": 3, "workers": 2, "sync_tolerance_lines": 8, "prefill_lines": 2000,
              "accel_rps2": 2.0, "speed_margin": 0.8}
        pr.update(print_kw)
        return {"server": {"port": 0, "data_dir": str(data_dir), "log_file": ""},
                "machine": {"profile": "helix-mini"},
                "inkjet": {"url": self.ready["inkjet_url"]},
                "drive": {"url": f"tcp://127.0.0.1:{self.modbus_port}", "map": "generic-cia402", "poll_hz": 50},
                "print": pr}

    def settings(self, data_dir: Path, **print_kw) -> Settings:
        return Settings.from_dict(self.settings_dict(data_dir, **print_kw), source="<test>", base_dir=data_dir)


def compare_records(record: Path, revs) -> dict:
    """Every printed revolution vs the sliced one, pixel for pixel: {n: equal}."""
    out = {}
    for n in revs:
        s, p = record / "sliced" / f"rev_{n:05d}.png", record / "printed" / f"rev_{n:05d}.png"
        if not p.exists() or not s.exists():
            out[n] = False
            continue
        out[n] = np.array_equal(np.asarray(Image.open(s)), np.asarray(Image.open(p)))
    return out


async def wait_state(pc: PrintController, states, timeout: float = 60.0) -> None:
    t_end = time.monotonic() + timeout
    while pc.state not in states:
        if time.monotonic() > t_end:
            raise AssertionError(f"printer still {pc.state!r} ({pc.message}) after {timeout} s, wanted {states}")
        await asyncio.sleep(0.02)


def small_job(store: JobStore, tmp: Path, machine: Machine, height_mm: float = 2.0) -> dict:
    """The built-in propeller cut to its first few revolutions (a few seconds of printing)."""
    import trimesh
    m = propeller(machine)
    box = trimesh.creation.box(bounds=[m.bounds[0] - 1, [m.bounds[1][0] + 1, m.bounds[1][1] + 1, height_mm]])
    part = trimesh.boolean.intersection([m, box], engine="manifold")
    p = tmp / "small.stl"
    part.export(p)
    name = store.add_file("small.stl", p.read_bytes())
    return store.create_job(name)


@pytest.fixture
def mini():
    return Machine.load("helix-mini")


# ---------------------------------------------------------------------------- tests
async def test_whole_print_bit_identical(procs, tmp_path, mini):
    sim = Sim(procs, tmp_path / "rec", time_scale=10.0)
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    pc = PrintController(sim.settings(tmp_path), store, mini, record_dir=tmp_path / "rec")
    q = pc.subscribe()
    await pc.start()
    try:
        job = small_job(store, tmp_path, mini)
        await pc.start_job(job["id"])
        await wait_state(pc, ("idle", "error"), 60)
        assert pc.state == "idle", pc.message
        rep = pc.last_report
        assert store.get_job(job["id"])["state"] == "completed"
        assert rep["underruns"] == 0 and rep["lines_fired"] == rep["lines_total"] > 0
        assert rep["lines_sent"] == rep["lines_total"]
        eq = compare_records(tmp_path / "rec", range(pc.info.revolutions.start, pc.info.revolutions.stop))
        assert all(eq.values()), f"printed != sliced for revolutions {[n for n, v in eq.items() if not v]}"
        assert store.journal_read(job["id"]) == pc.info.last_line
        kinds = set()
        while not q.empty():
            kinds.add(q.get_nowait()["type"])
        assert {"state", "job", "progress", "report"} <= kinds
        s = pc.status()
        assert s["loop_lag_ms"]["samples"] > 0 and s["state"] == "idle"
        for kind in ("disk", "strip"):
            png = pc.live_png(kind)
            assert png[:8] == b"\x89PNG\r\n\x1a\n"
    finally:
        await pc.close()
        store.close()
