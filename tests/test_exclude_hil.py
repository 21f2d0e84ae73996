"""Exclude a part mid-print (issue 13): judged from the simulated driver's own record (printed/ PNGs,
grey = 255 - 85*level), against an expectation computed here, independently of the host's run filter:
the uninterrupted job's drop levels (slicer + firing planner per revolution) and each part sliced on
its own (its own coverage, no attribution by the code under test)."""
from __future__ import annotations

import asyncio

import numpy as np
import pytest
import trimesh
import yaml
from PIL import Image

from driver_record import wait_record_written
from helixhost.datapath import FiringPlanner
from helixhost.geometry.model import prepare
from helixhost.geometry.slicer import HelixSlicer
from helixhost.host.exclusion import ExclusionError, RunFilter, resolve_part
from helixhost.host.printing import PrintError
from test_printer_hil import Rig, mini, wait_line, wait_state  # noqa: F401  (fixture)

pytestmark = pytest.mark.timeout(240)


def three_boxes(store, tmp, height_mm=6.0) -> tuple[dict, str]:
    """A job of three 10 mm boxes around the axis at r = 50 mm (copies of one part)."""
    box = trimesh.creation.box(extents=[10, 10, height_mm])
    p = tmp / "box.stl"
    box.export(p)
    store.add_file("box.stl", p.read_bytes())
    job = {"name": "boxes", "parts": [{"file": "box.stl", "translate_mm": [50, 0, 0], "copies": 3}]}
    j = tmp / "boxes.yaml"
    j.write_text(yaml.safe_dump(job))
    name = store.add_file("boxes.yaml", j.read_bytes())
    return store.create_job(name), str(store.file_path(name))


def decode(img: np.ndarray) -> np.ndarray:
    """Driver record PNG (N, L), row 0 = outermost nozzle -> levels (L, N): grey = 255 - 85*level."""
    lv = (255 - img.astype(np.int32)) // 85
    assert ((255 - img.astype(np.int32)) % 85 == 0).all(), "grey values that are not 255 - 85*level"
    return np.ascontiguousarray(lv[::-1].T).astype(np.uint8)


def test_resolve_part_names_the_problem():
    parts = [(1, "box.stl copy 1"), (2, "box.stl copy 2")]
    assert resolve_part(parts, 2) == (2, "box.stl copy 2")
    assert resolve_part(parts, "1") == (1, "box.stl copy 1")
    assert resolve_part(parts, "box.stl copy 2") == (2, "box.stl copy 2")
    for bad, msg in ((3, "no part 3"), ("gear.stl", "no part labelled 'gear.stl'"), (None, "no part given"),
                     (1.5, "index \\(number\\) or a label")):
        with pytest.raises(ExclusionError, match=msg):
            resolve_part(parts, bad)


def test_run_filter_drops_only_that_part_from_the_line(tmp_path, mini):
    """The worker's filter against each part sliced alone: the part's coverage is gone from line A on,
    everything else is the uninterrupted coverage."""
    from helixhost.host.store import JobStore
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    try:
        _, path = three_boxes(store, tmp_path, height_mm=2.0)
    finally:
        store.close()
    pm = prepare(path, mini)
    full = HelixSlicer(pm.mesh, mini)
    f = RunFilter(mini, pm.part_meshes)
    L = mini.lines_per_rev
    n = 2
    A = n * L + L // 3
    own = HelixSlicer(pm.part_meshes[1], mini).coverage(n)
    got_runs = f.apply(full.runs(n), n, [(2, A)])
    off, st, sp = got_runs
    got = np.zeros((L, mini.num_nozzles), dtype=bool)
    for k in range(L):
        for a, b in zip(st[off[k]:off[k + 1]], sp[off[k]:off[k + 1]]):
            got[k, a:b] = True
    want = full.coverage(n).copy()
    want[L // 3:] &= ~own[L // 3:]
    assert own[L // 3:].any() and own[:L // 3].any()
    assert np.array_equal(got, want)


@pytest.mark.parametrize("codec", [1, "auto"])
async def test_exclude_mid_print_from_driver_record(procs, tmp_path, mini, codec):
    """codec 1 (drop levels) and auto (codec 2 on the 1.1 simulator: coverage runs on the driver's tile)."""
    async with Rig(procs, tmp_path, mini, time_scale=2.0, codec=codec) as r:
        job, path = three_boxes(r.store, tmp_path)
        await r.pc.start_job(job["id"])
        L = mini.lines_per_rev
        info = r.pc.info
        assert [i for i, _ in info.parts] == [1, 2, 3]
        await wait_line(r.pc, info.first_line + L // 2)
        with pytest.raises(PrintError, match="no part 7"):
            await r.pc.exclude(job["id"], 7)
        with pytest.raises(PrintError, match="not the print in progress"):
            await r.pc.exclude(job["id"] + 1, 2)
        sent = r.pc._seg.sent_to
        ex = await r.pc.exclude(job["id"], "box.stl copy 2")
        A = ex["from_line"]
        assert ex["part"] == 2 and A % L == 0 and sent <= A < sent + L, (sent, A)
        assert A < info.last_line - L, "the exclusion came too late to test anything"
        with pytest.raises(PrintError, match="already excluded"):
            await r.pc.exclude(job["id"], 2)
        assert [(p["index"], p["excluded_from"]) for p in r.pc.status()["parts"]] == [(1, None), (2, A), (3, None)]
        await wait_state(r.pc, ("idle", "error"), 120)
        assert r.pc.state == "idle", r.pc.message
        assert r.pc.last_report["codec"] == (1 if codec == 1 else 2)
        stored = r.store.get_job(job["id"])
        assert stored["state"] == "completed"
        assert stored["options"]["excluded"] == [{"part": 2, "label": "box.stl copy 2", "from_line": A}]
        assert any(e["kind"] == "exclude" and f"from line {A}" in e["message"] for e in r.store.events(job["id"]))
        wait_record_written(r.sim)
        printed = r.watcher.stop()

    check_record(printed, path, mini, info.revolutions, A, part=2)


def check_record(printed: dict, path: str, mini, revs, A: int, part: int) -> None:
    """Every revolution the driver fired against the expectation computed here: the uninterrupted
    job's levels, with ``part`` (sliced on its own) blank from line ``A`` on and nothing else changed."""
    L = mini.lines_per_rev
    pm = prepare(path, mini)
    full = HelixSlicer(pm.mesh, mini)
    planner = FiringPlanner(mini)
    parts = [HelixSlicer(m, mini) for m in pm.part_meshes]
    weak = True
    for n in revs:
        assert n in printed, f"the driver recorded no revolution {n}"
        got = decode(printed[n])
        want = planner.firing(full, n)
        cov2 = parts[part - 1].coverage(n)
        k_a = min(L, max(0, A - n * L))
        expect = want.copy()
        expect[k_a:][cov2[k_a:]] = 0
        others = np.zeros_like(cov2)
        for i, ps in enumerate(parts):
            if i != part - 1:
                others |= ps.coverage(n)
        assert np.array_equal(got[others], want[others]), f"revolution {n}: another part's drops changed"
        assert np.array_equal(got[:k_a][cov2[:k_a]], want[:k_a][cov2[:k_a]]), \
            f"revolution {n}: part 2 before line {A} is not what it would have been"
        assert not got[k_a:][cov2[k_a:]].any(), f"revolution {n}: part 2 fired at or after line {A}"
        assert np.array_equal(got, expect), f"revolution {n} differs from the expectation"
        if k_a < L and want[k_a:][cov2[k_a:]].any():
            weak = False
    assert not weak, f"part {part} had no drops to leave out after line {A}: the test proves nothing"


@pytest.mark.slow
def test_exclusion_survives_kill9_and_recovery(procs, tmp_path, request):
    """Through the API: exclude, kill -9 the daemon at once (before the line fires), restart: the
    recovered print keeps the part out, from the driver's record."""
    import json
    import os
    import signal
    import time
    import urllib.error
    import urllib.request

    from conftest import free_port
    from helixhost.geometry.machine import Machine
    from helixhost.host.store import JobStore
    from test_printer_hil import RecordWatcher, Sim
    from test_recovery_hil import KEY, Api, _killpg, start_daemon, wait_job, wait_machine_at_rest, sliced_revs

    mini = Machine.load("helix-mini")
    rec = tmp_path / "rec"
    sim = Sim(procs, rec, time_scale=2.0)
    watcher = RecordWatcher(rec)
    port = free_port()
    d = sim.settings_dict(tmp_path / "data", record_dir=str(rec), codec=1)
    d["server"].update(port=port, api_key=KEY)
    cfg = tmp_path / "helixhost.yaml"
    cfg.write_text(yaml.safe_dump(d))
    daemon = start_daemon(procs, cfg, port, tmp_path / "daemon1.log")
    request.addfinalizer(lambda: _killpg(daemon.pid))
    api = Api(port)
    scratch = JobStore(tmp_path / "scratch.db", files_dir=tmp_path / "scratch")
    try:
        _, path = three_boxes(scratch, tmp_path, height_mm=6.0)
    finally:
        scratch.close()
    api.upload("box.stl", (tmp_path / "box.stl").read_bytes())
    name = api.upload("boxes.yaml", (tmp_path / "boxes.yaml").read_bytes())
    jid = api.call("POST", "/api/jobs", {"file": name})["job"]["id"]
    api.call("POST", f"/api/jobs/{jid}/start")
    L = mini.lines_per_rev
    t_end = time.monotonic() + 60
    def fired():
        st = api.call("GET", "/api/printer")
        return (st.get("printer") or st.get("status") or st).get("last_fired") or -1
    while fired() < L // 2:
        assert time.monotonic() < t_end, "printing did not get going"
        time.sleep(0.02)

    def post(body):
        req = urllib.request.Request(api.base + f"/api/jobs/{jid}/exclude", data=json.dumps(body).encode(),
                                     method="POST", headers={"X-Api-Key": KEY, "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=30) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read())
    code, ans = post({})
    assert code == 400 and "name the part" in ans["error"]["message"], ans
    code, ans = post({"part": 9})
    assert code == 409 and "no part 9" in ans["error"]["message"], ans
    code, ans = post({"part": 3})
    assert code == 200, ans
    A = ans["exclusion"]["from_line"]
    os.kill(daemon.pid, signal.SIGKILL)
    daemon.wait(10)
    killed = sim.control(op="status")["inkjet"]["last_fired"]
    assert killed < A, (killed, A)      # line A had not fired yet: the recovered print must apply the exclusion
    wait_machine_at_rest(sim)           # (was a fixed 2 s) the driver stopped firing, the drive stands still
    daemon2 = start_daemon(procs, cfg, port, tmp_path / "daemon2.log")
    request.addfinalizer(lambda: _killpg(daemon2.pid))
    job = wait_job(api, jid, ("completed", "failed", "interrupted", "aborted"), 120, daemon2)
    assert job["state"] == "completed", job
    assert job["options"]["excluded"] == [{"part": 3, "label": "box.stl copy 3", "from_line": A}]
    wait_record_written(sim)
    printed = watcher.stop()
    revs = sliced_revs(rec)
    assert revs and revs[0] == 0
    check_record(printed, path, mini, revs, A, part=3)


async def test_exclude_while_paused_from_the_resume_line(procs, tmp_path, mini):
    """Paused: the part is left out from the resume line (last fired + 1), mid-revolution."""
    async with Rig(procs, tmp_path, mini, time_scale=2.0, codec="auto") as r:
        job, path = three_boxes(r.store, tmp_path)
        await r.pc.start_job(job["id"])
        L = mini.lines_per_rev
        await wait_line(r.pc, r.pc.info.first_line + L + L // 3)
        last = await r.pc.pause()
        ex = await r.pc.exclude(job["id"], 1)
        A = ex["from_line"]
        assert A == last + 1 and ex["label"] == "box.stl copy 1"
        await r.pc.resume()
        await wait_state(r.pc, ("idle", "error"), 120)
        assert r.pc.state == "idle", r.pc.message
        info = r.pc.info
        assert r.store.get_job(job["id"])["options"]["excluded"][0]["from_line"] == A
        wait_record_written(r.sim)
        printed = r.watcher.stop()
    check_record(printed, path, mini, info.revolutions, A, part=1)
