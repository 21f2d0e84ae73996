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

from conftest import PYTHON
from driver_record import assert_fired_exactly, assert_fired_prefix, wait_record_written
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
        # port 0: the simulator binds what is free and says which in its ready line (no race with other workers)
        self.proc = procs.start([PYTHON, "-m", "helixsim", "--modbus-port", "0", "--inkjet-port", "0",
                                 "--control-port", "0",
                                 "--time-scale", str(time_scale), "--record", str(self.record), *extra],
                                stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"helixhost-sim exited ({self.proc.wait()}) before it was ready")
        self.ready = json.loads(line)
        assert self.ready["ready"] is True
        self.modbus_port, self.control_port = self.ready["modbus_port"], self.ready["control_port"]
        self.inkjet_port = int(self.ready["inkjet_url"].rsplit(":", 1)[1])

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
              "accel_rps2": 2.0, "speed_margin": 0.8,
              "build_box_interlock": False}   # tests print job after job; the interlock has its own test
        pr.update(print_kw)
        return {"server": {"port": 0, "data_dir": str(data_dir), "log_file": ""},
                "machine": {"profile": "helix-mini"},
                "inkjet": {"url": self.ready["inkjet_url"]},
                "drive": {"url": f"tcp://127.0.0.1:{self.modbus_port}", "map": "generic-cia402", "poll_hz": 50},
                "print": pr}

    def settings(self, data_dir: Path, **print_kw) -> Settings:
        return Settings.from_dict(self.settings_dict(data_dir, **print_kw), source="<test>", base_dir=data_dir)


class RecordWatcher:
    """Merges every version of ``printed/rev_NNNNN.png`` the simulator writes.

    The simulated driver writes a partial revolution when a job is re-configured (pause/resume,
    recovery) and then writes the rest of that revolution as a new file over it; the union of the
    versions is what it fired.  Polled every 5 ms by a thread (the files are replaced atomically)."""

    def __init__(self, record: Path):
        import threading
        self.dir = Path(record) / "printed"
        self.merged: dict[int, np.ndarray] = {}
        self._seen: dict[str, tuple] = {}
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _scan(self) -> None:
        if not self.dir.is_dir():
            return
        for p in self.dir.glob("rev_*.png"):
            if p.name.endswith(".tmp.png"):
                continue
            try:
                st = p.stat()
                key = (st.st_mtime_ns, st.st_size, st.st_ino)
                if self._seen.get(p.name) == key:
                    continue
                img = np.asarray(Image.open(p))
            except (OSError, ValueError):
                continue
            self._seen[p.name] = key
            n = int(p.stem.split("_")[1])
            self.merged[n] = img if n not in self.merged else np.minimum(self.merged[n], img)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._scan()
            self._stop.wait(0.005)

    def stop(self) -> dict:
        self._stop.set()
        self._t.join(5)
        self._scan()
        return self.merged


def compare_records(record: Path, revs, printed: dict | None = None) -> dict:
    """Every printed revolution vs the sliced one, pixel for pixel: {n: equal}."""
    out = {}
    for n in revs:
        s, p = record / "sliced" / f"rev_{n:05d}.png", record / "printed" / f"rev_{n:05d}.png"
        if printed is not None:
            out[n] = s.exists() and n in printed and np.array_equal(np.asarray(Image.open(s)), printed[n])
            continue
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


_SMALL: dict[tuple, bytes] = {}


def small_stl(machine: Machine, height_mm: float = 2.0) -> bytes:
    """The built-in propeller cut to ``height_mm`` as STL bytes; cut once per machine and height in a test
    process (the boolean is ~1 s of CPU, and the same part every time)."""
    key = (machine.r_min_mm, machine.r_max_mm, machine.build_height_mm, machine.z0_mm, float(height_mm))
    if key not in _SMALL:
        import io
        import trimesh
        m = propeller(machine)
        box = trimesh.creation.box(bounds=[m.bounds[0] - 1, [m.bounds[1][0] + 1, m.bounds[1][1] + 1, height_mm]])
        part = trimesh.boolean.intersection([m, box], engine="manifold")
        buf = io.BytesIO()
        part.export(buf, file_type="stl")
        _SMALL[key] = buf.getvalue()
    return _SMALL[key]


def small_job(store: JobStore, tmp: Path, machine: Machine, height_mm: float = 2.0) -> dict:
    """The built-in propeller cut to its first few revolutions (a few seconds of printing), as ``tmp/small.stl``
    and a job of ``store``."""
    p = tmp / "small.stl"
    p.write_bytes(small_stl(machine, height_mm))
    name = store.add_file("small.stl", p.read_bytes())
    return store.create_job(name)


@pytest.fixture
def mini():
    return Machine.load("helix-mini")


def tile_events(events) -> list:
    return [e for e in events if e["type"] == "tile"]


def drain(q) -> list:
    out = []
    while not q.empty():
        out.append(q.get_nowait())
    return out


# ---------------------------------------------------------------------------- tests
@pytest.mark.loop_strict
@pytest.mark.parametrize("codec", [1, "auto"])
async def test_whole_print_bit_identical(procs, tmp_path, mini, codec):
    """codec 1 (forced) and auto (= codec 2 on the 1.1 simulator: tile upload, coverage runs)."""
    sim = Sim(procs, tmp_path / "rec", time_scale=5.0)    # 10x underran at load ~20 (a rerun costs more)
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    pc = PrintController(sim.settings(tmp_path, codec=codec), store, mini, record_dir=tmp_path / "rec")
    q = pc.subscribe()
    await asyncio.sleep(0)         # the test's set-up ends this callback (see Rig.__aenter__)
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
        assert_fired_exactly(sim, pc.info.first_line, pc.info.last_line, job_id=job["id"])
        wait_record_written(sim)
        eq = compare_records(tmp_path / "rec", range(pc.info.revolutions.start, pc.info.revolutions.stop))
        assert all(eq.values()), f"printed != sliced for revolutions {[n for n, v in eq.items() if not v]}"
        assert store.journal_read(job["id"]) == pc.info.last_line
        events = drain(q)
        kinds = {e["type"] for e in events}
        assert {"state", "job", "progress", "report"} <= kinds
        s = pc.status()
        want = 1 if codec == 1 else 2
        assert rep["codec"] == want and s["codec"] == want
        if want == 2:
            # the tile went up first, announced with its size and time, and is counted in the status
            tev = tile_events(events)
            assert tev[0]["state"] == "uploading" and tev[-1]["state"] == "held"
            assert "uploading drop tile, 0.9 MB" in tev[0]["message"]
            assert s["tile"]["state"] == "held" and s["tile"]["uploads"] == 1 and s["tile"]["bytes"] == 884_736
            # it went up when the controller connected (tests/test_tile_connect_hil.py): the job found it held
            assert s["tile"]["preloads"] == 1 and not rep["tile_uploaded"]
            # coverage runs: the line data is a few bytes per line, not ~60 as with drop levels
            assert rep["bytes_sent"] < 3 * rep["lines_total"], rep["bytes_sent"]
        else:
            assert not tile_events(events) and s["tile"]["uploads"] == 0 and not rep["tile_uploaded"]
        assert s["loop_lag_ms"]["samples"] > 0 and s["state"] == "idle"
        for kind in ("disk", "strip"):
            png = pc.live_png(kind)
            assert png[:8] == b"\x89PNG\r\n\x1a\n"
            bare = pc.live_png(kind, marker=False)
            assert bare[:8] == b"\x89PNG\r\n\x1a\n"
        # without the marker the red arm is gone: the two pictures differ
        import io as _io
        from PIL import Image as _Image
        red = lambda b: int((np.asarray(_Image.open(_io.BytesIO(b)).convert("RGB")) == (220, 30, 30)).all(axis=2).sum())
        assert red(pc.live_png("disk")) > 0 and red(pc.live_png("disk", marker=False)) == 0
    finally:
        await pc.close()
        store.close()


class Rig:
    """sim + store + controller for one test."""

    def __init__(self, procs, tmp_path, mini, time_scale=5.0, sim_extra=(), worker_delay_s=0.0, **print_kw):
        self.tmp = tmp_path
        self.sim = Sim(procs, tmp_path / "rec", time_scale=time_scale, extra=sim_extra)
        self.store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
        self.pc = PrintController(self.sim.settings(tmp_path, **print_kw), self.store, mini,
                                  record_dir=tmp_path / "rec", worker_delay_s=worker_delay_s)
        self.mini = mini
        self.watcher = RecordWatcher(tmp_path / "rec")

    async def __aenter__(self):
        await asyncio.sleep(0)     # the rig's own set-up (the simulator's start) ends this callback: the slow-
        await self.pc.start()      # callback watch times the controller's start by itself (tests/loopwatch.py)
        return self

    async def __aexit__(self, *exc):
        self.watcher.stop()
        await self.pc.close()
        self.store.close()

    def identical(self) -> dict:
        wait_record_written(self.sim)           # the driver writes its last PNGs in a thread, after DONE
        info = self.pc.info
        return compare_records(self.tmp / "rec", range(info.revolutions.start, info.revolutions.stop),
                               self.watcher.stop())


async def wait_line(pc: PrintController, line: int, timeout: float = 30.0) -> None:
    t_end = time.monotonic() + timeout
    while (pc.status()["last_fired"] or -1) < line:
        assert pc.state in ("printing", "starting"), (pc.state, pc.message)
        assert time.monotonic() < t_end, f"line {line} not fired after {timeout} s"
        await asyncio.sleep(0.01)


@pytest.mark.loop_strict
@pytest.mark.parametrize("codec", ["auto", 1])
async def test_pause_resume_nothing_twice_nothing_skipped(procs, tmp_path, mini, codec):
    async with Rig(procs, tmp_path, mini, time_scale=5.0, codec=codec) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await r.pc.start_job(job["id"])
        L = mini.lines_per_rev
        await wait_line(r.pc, r.pc.info.first_line + L + L // 3)
        last = await r.pc.pause()
        assert r.pc.state == "paused" and r.store.get_job(job["id"])["state"] == "paused"
        assert r.store.journal_read(job["id"]) == last
        # standing still: nothing more fires while paused
        await asyncio.sleep(0.3)
        assert r.pc.status()["last_fired"] == last
        assert assert_fired_prefix(r.sim, r.pc.info.first_line, job_id=job["id"]) == last
        assert last < r.pc.info.last_line
        with pytest.raises(PrintError, match="nothing to pause"):
            await r.pc.pause()
        await r.pc.resume()
        # paused again, and resumed the moment pause() comes back (an operator's double click, a script): the
        # segment may still be cancelling its sender then; the resume must be taken, not "nothing to resume".
        # Forced: the sender's blocks past the stop line are held (the driver never fires them), so the segment
        # still cancels a live sender when the pause completes (unless the sender had just finished a
        # revolution past the stop line: then the resume meets the other ordering)
        from helixhost.host.printing.base import block_range
        link, orig_send, held = r.pc.link, r.pc.link.send_block, []

        async def send_block(block):
            seg = r.pc._seg
            if seg is not None and seg.stop_line is not None and block_range(block)[0] > seg.stop_line:
                held.append(block_range(block)[0])
                await asyncio.Event().wait()             # until the segment cancels its sender
            return await orig_send(block)
        link.send_block = send_block
        await wait_line(r.pc, last + L // 2)
        try:
            await r.pc.pause()
            await r.pc.resume()
        finally:
            link.send_block = orig_send
        await wait_state(r.pc, ("idle", "error"), 60)
        assert r.pc.state == "idle", r.pc.message
        rep = r.pc.last_report
        assert rep["segments"] == 3 and rep["underruns"] == 0
        assert rep["lines_fired"] == rep["lines_total"]
        assert rep["codec"] == (2 if codec == "auto" else 1)
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])
        if codec == "auto":      # the resumed segment found the tile held by the driver: not sent again
            t = r.pc.status()["tile"]
            assert t["uploads"] == 1 and t["skipped"] >= 1, t
        eq = r.identical()
        assert all(eq.values()), f"printed != sliced in revolutions {[n for n, v in eq.items() if not v]}"


@pytest.mark.loop_strict
async def test_abort_stops_at_once(procs, tmp_path, mini):
    async with Rig(procs, tmp_path, mini, time_scale=5.0) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await r.pc.start_job(job["id"])
        await wait_line(r.pc, r.pc.info.first_line + mini.lines_per_rev)
        await r.pc.abort()
        assert r.store.get_job(job["id"])["state"] == "aborted"
        assert r.pc.state == "idle"
        fired = r.pc.status()["last_fired"]
        await asyncio.sleep(0.3)
        s = r.pc.status()
        assert abs(s["speed_rps"]) < 1e-3 and s["last_fired"] == fired < r.pc.info.last_line
        assert assert_fired_prefix(r.sim, r.pc.info.first_line, job_id=job["id"]) == fired
        # the printer takes the next job after an abort
        job2 = small_job(r.store, tmp_path, mini, height_mm=1.0)
        await r.pc.start_job(job2["id"])
        await wait_state(r.pc, ("idle", "error"), 60)
        assert r.store.get_job(job2["id"])["state"] == "completed", r.pc.message
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job2["id"])


async def test_emergency_stop_needs_reset(procs, tmp_path, mini):
    async with Rig(procs, tmp_path, mini, time_scale=5.0) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await r.pc.start_job(job["id"])
        await wait_line(r.pc, r.pc.info.first_line + 1000)
        await r.pc.emergency_stop()
        assert r.pc.state == "estop"
        await asyncio.sleep(0.3)
        assert assert_fired_prefix(r.sim, r.pc.info.first_line, job_id=job["id"]) < r.pc.info.last_line
        job2 = small_job(r.store, tmp_path, mini, height_mm=1.0)
        with pytest.raises(PrintError, match="reset"):
            await r.pc.start_job(job2["id"])
        await r.pc.reset()
        assert r.pc.state == "idle"


async def test_drive_fault_stops_the_print_and_says_so(procs, tmp_path, mini):
    async with Rig(procs, tmp_path, mini, time_scale=5.0) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await r.pc.start_job(job["id"])
        await wait_line(r.pc, r.pc.info.first_line + 2000)
        r.sim.control(op="inject", target="drive", fault="drive_fault")
        await wait_state(r.pc, ("paused", "error"), 20)
        # chaos finding 1 (issue 12): paused, not failed, with the reason; the part is not ruined
        j = r.store.get_job(job["id"])
        assert j["state"] == "paused" and "drive" in j["message"].lower() and "fault" in j["message"].lower(), j
        assert "drive" in r.pc.message
        last = assert_fired_prefix(r.sim, r.pc.info.first_line, job_id=job["id"])
        assert last < r.pc.info.last_line and r.store.journal_read(job["id"]) == last
        with pytest.raises(PrintError, match="fault"):          # not while the drive is in fault
            await r.pc.resume()
        assert r.pc.state == "paused"
        await r.pc.reset()                                      # the operator resets the drive fault
        assert r.pc.state == "paused" and not r.pc.drive.state.fault
        await r.pc.resume()
        await wait_state(r.pc, ("idle", "error"), 60)
        assert r.store.get_job(job["id"])["state"] == "completed", r.pc.message
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])


async def test_link_dropped_and_back_resumes_without_loss(procs, tmp_path, mini):
    async with Rig(procs, tmp_path, mini, time_scale=5.0) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await r.pc.start_job(job["id"])
        await wait_line(r.pc, r.pc.info.first_line + mini.lines_per_rev)
        r.sim.control(op="inject", target="inkjet", fault="drop_link", duration_s=2.0)
        # the driver's buffer runs dry / the host is lost: the print pauses, says why, and resumes
        await wait_state(r.pc, ("paused", "error", "idle"), 20)
        assert r.pc.state in ("paused", "idle"), r.pc.message
        if r.pc.state == "paused":
            t_end = time.monotonic() + 15
            while not r.pc.link.connected or r.pc.status()["link"]["driver_state"] is None:
                assert time.monotonic() < t_end, "link did not come back"
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.3)
            await r.pc.resume()
            await wait_state(r.pc, ("idle", "error"), 60)
        assert r.pc.state == "idle", r.pc.message
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])
        eq = r.identical()
        assert all(eq.values()), f"printed != sliced in revolutions {[n for n, v in eq.items() if not v]}"


@pytest.mark.slow
async def test_starved_host_slows_the_arm_instead_of_underrunning(procs, tmp_path, mini):
    # each worker sleeps 0.5 s per revolution: 2 workers make 4 revolutions/s, while the arm at full
    # speed and time scale 5 wants 7 revolutions/s: the controller must slow the arm in time
    async with Rig(procs, tmp_path, mini, time_scale=5.0, worker_delay_s=0.5, lookahead_revs=3) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=4.0)
        await r.pc.start_job(job["id"])
        await wait_state(r.pc, ("idle", "error", "paused"), 90)
        assert r.pc.state == "idle", r.pc.message
        rep = r.pc.last_report
        assert rep["underruns"] == 0 and rep["segments"] == 1
        assert rep["speed_changes"] >= 1 and rep["min_speed_factor"] < 0.9
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])
        eq = r.identical()
        assert all(eq.values())


@pytest.mark.loop_strict
async def test_abort_while_paused_and_commands_in_wrong_states(procs, tmp_path, mini):
    async with Rig(procs, tmp_path, mini, time_scale=5.0) as r:
        with pytest.raises(PrintError, match="nothing to pause"):
            await r.pc.pause()
        with pytest.raises(PrintError, match="nothing to resume"):
            await r.pc.resume()
        with pytest.raises(PrintError, match="nothing to abort"):
            await r.pc.abort()
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await r.pc.start_job(job["id"])
        with pytest.raises(PrintError, match="pause or abort it first"):
            await r.pc.start_job(job["id"])
        await wait_line(r.pc, r.pc.info.first_line + 3000)
        last = await r.pc.pause()
        await r.pc.abort()
        assert r.store.get_job(job["id"])["state"] == "aborted" and r.pc.state == "idle"
        assert r.pc.status()["last_fired"] == last
        assert assert_fired_prefix(r.sim, r.pc.info.first_line, job_id=job["id"]) == last
        with pytest.raises(PrintError, match="queued or interrupted"):
            await r.pc.start_job(job["id"])


async def test_codec2_refused_on_a_protocol_1_0_driver_and_auto_prints_with_codec_1(procs, tmp_path, mini):
    """A 1.0 driver (``helixhost-sim --protocol-version 1.0``: no drop tile, no codec 2): print.codec 2
    refuses the job with what to do and the job stays queued; auto prints it for real with codec 1,
    exactly, as the driver's own record says."""
    sim = Sim(procs, tmp_path / "rec", time_scale=5.0, extra=("--protocol-version", "1.0"))
    st = sim.control(op="status")["inkjet"]
    assert st["version"] == "1.0" and st["tile"]["tile_state"] == "NONE", st
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    job = small_job(store, tmp_path, mini, height_mm=1.0)
    pc = PrintController(sim.settings(tmp_path, codec=2), store, mini)
    await pc.start()
    try:
        assert pc.link.info["codecs"] == [1]
        with pytest.raises(PrintError, match=r"print\.codec is 2.*update the driver firmware.*auto or 1"):
            await pc.start_job(job["id"])
        assert store.get_job(job["id"])["state"] == "queued" and pc.state == "idle"
    finally:
        await pc.close()
    pc = PrintController(sim.settings(tmp_path, codec="auto"), store, mini, record_dir=tmp_path / "rec")
    q = pc.subscribe()
    await pc.start()
    try:
        await pc.start_job(job["id"])
        await wait_state(pc, ("idle", "error"), 60)
        assert pc.state == "idle", pc.message
        assert store.get_job(job["id"])["state"] == "completed"
        rep = pc.last_report
        assert rep["codec"] == 1 and pc.status()["codec"] == 1 and not rep["tile_uploaded"]
        assert not tile_events(drain(q)) and pc.status()["tile"]["uploads"] == 0
        st = assert_fired_exactly(sim, pc.info.first_line, pc.info.last_line, job_id=job["id"])
        # the driver's side: the job was configured with codec 1, no tile was ever offered, nothing refused
        assert st["record"]["codec"] == 1 and st["tile"]["tile_state"] == "NONE" and st["errors"] == [], st
        assert rep["underruns"] == 0 and st["underruns"] == 0
        wait_record_written(sim)
        eq = compare_records(tmp_path / "rec", range(pc.info.revolutions.start, pc.info.revolutions.stop))
        assert eq and all(eq.values()), f"printed != sliced for revolutions {[n for n, v in eq.items() if not v]}"
    finally:
        await pc.close()
        store.close()
