"""helixhost estimate: time, binder, sand per part and total; a preflight that names the revolution
and the part.  The binder is checked against the firing planner's dense levels (an independent path
through helixhost.datapath) and, in a hardware-in-the-loop test, against what the simulated driver
itself recorded as fired."""
from __future__ import annotations

import math
import json

import numpy as np
import pytest
import trimesh
from PIL import Image

from helixhost.cli import main
from helixhost.builtin import propeller
from helixhost.datapath import FiringPlanner
from helixhost.machine import Machine
from helixhost.planning.estimate import PreflightError, estimate
from helixhost.slicer import HelixSlicer


@pytest.fixture(scope="module")
def mini():
    return Machine.load("helix-mini")


@pytest.fixture(scope="module")
def small_stl(tmp_path_factory, mini):
    """The built-in propeller cut to its first 2 mm (5 revolutions)."""
    m = propeller(mini)
    box = trimesh.creation.box(bounds=[m.bounds[0] - 1, [m.bounds[1][0] + 1, m.bounds[1][1] + 1, 2.0]])
    part = trimesh.boolean.intersection([m, box], engine="manifold")
    p = tmp_path_factory.mktemp("est") / "small.stl"
    part.export(p)
    return p


@pytest.fixture(scope="module")
def two_parts(small_stl):
    job = small_stl.parent / "two.yaml"
    job.write_text("name: two\nparts:\n"
                   "  - {file: small.stl, translate_mm: [48, 0, 0]}\n"
                   "  - {file: small.stl, translate_mm: [-48, 0, 0], rotate_deg: [0, 0, 180]}\n"
                   "  - {file: small.stl, translate_mm: [0, 45, 0.8]}\n")
    return job


def dense_binder_pl(model, machine) -> float:
    """Binder from the planner's dense (L, N) levels of every revolution (no cumulative tables)."""
    sl = HelixSlicer(model, machine)
    fp = FiringPlanner(machine)
    vols = np.asarray(machine.drop_volumes_pl)
    total = 0.0
    for n in sl.revolutions:
        lev = fp.firing(sl, n)
        total += float(np.bincount(lev.ravel(), minlength=len(vols)) @ vols)
    return total


def test_binder_is_exact_and_split_by_part(two_parts, mini):
    est = estimate(str(two_parts), mini, workers=2, chunk_revs=2)
    want = dense_binder_pl(str(two_parts), mini)
    assert want > 0
    assert est.binder_pl == pytest.approx(want, rel=1e-12)
    assert len(est.parts) == 3
    assert sum(p.binder_pl for p in est.parts) == pytest.approx(est.binder_pl, rel=1e-12)
    b = [p.binder_pl for p in est.parts]
    # the same part three times (turned, lifted 0.8 mm): the same binder within the dither's noise
    assert b[0] == pytest.approx(b[1], rel=0.02) and b[2] == pytest.approx(b[0], rel=0.02)
    # printed volume of the samples against the mesh volume (each sample = its cell x the pitch)
    for p in est.parts:
        assert p.printed_mm3 == pytest.approx(p.volume_mm3, rel=0.05)
    # sand: the annulus from z0 to the job's top; bound = the parts' volume
    top = est.revolutions.stop * mini.layer_mm
    assert est.sand_total_mm3 == pytest.approx(math.pi * (mini.r_max_mm ** 2 - mini.r_min_mm ** 2) * top)
    assert est.sand_bound_mm3 == pytest.approx(sum(p.volume_mm3 for p in est.parts))
    assert est.sand_loose_mm3 == pytest.approx(est.sand_total_mm3 - est.sand_bound_mm3)
    # time: every line at the line rate, plus the ramps at the default acceleration (0.5 turns/s^2)
    assert est.print_s == pytest.approx(len(est.revolutions) * mini.lines_per_rev / mini.line_rate_hz)
    v = mini.line_rate_hz / mini.lines_per_rev
    assert est.ramps_s == pytest.approx(2 * v / 0.5 + (0.25 * v * v / (2 * 0.5) + 0.01) / v)


def test_single_worker_gives_the_same(two_parts, mini):
    a = estimate(str(two_parts), mini, workers=1)
    b = estimate(str(two_parts), mini, workers=2, chunk_revs=1)
    assert [p.binder_pl for p in a.parts] == [p.binder_pl for p in b.parts]


def test_preflight_names_the_revolution_and_the_part(two_parts, mini, monkeypatch):
    real = HelixSlicer.runs

    def broken(self, n):            # a corrupted slicer output on one revolution (fault injection)
        off, st, sp = real(self, n)
        if n == 3 and len(st) > 1:
            st, sp = st.copy(), sp.copy()
            line = int(np.flatnonzero(np.diff(off))[0])
            i = int(off[line])
            st[i], sp[i] = sp[i], st[i]         # a reversed run
        return off, st, sp
    monkeypatch.setattr(HelixSlicer, "runs", broken)
    with pytest.raises(PreflightError) as ei:
        estimate(str(two_parts), mini, workers=2, chunk_revs=1)
    e = ei.value
    assert e.revolution == 3 and "revolution 3" in str(e)
    assert "part 1 (small.stl)" in str(e) and "reversed" in str(e)
    assert set(e.parts) == {"small.stl"}


def test_cli_estimate_text_and_json(two_parts, capsys):
    assert main(["estimate", str(two_parts), "--machine", "helix-mini"]) == 0
    out = capsys.readouterr().out
    assert "binder" in out and "ml" in out and "part 3 small.stl" in out and "loose" in out
    assert main(["estimate", str(two_parts), "--machine", "helix-mini", "--json", "--no-preflight"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["binder_ml"] is None and d["time_s"] > 0 and len(d["parts"]) == 3
    assert main(["estimate", "missing.yaml", "--machine", "helix-mini"]) == 2
    assert "missing.yaml" in capsys.readouterr().err


# ---------------------------------------------------------------------------- hardware in the loop
@pytest.mark.slow
@pytest.mark.timeout(240)
async def test_binder_matches_what_the_simulated_driver_fired(procs, tmp_path, mini, small_stl):
    from test_printer_hil import Sim, wait_state
    from helixhost.printer import PrintController
    from helixhost.store import JobStore
    est = estimate(str(small_stl), mini, workers=2)
    sim = Sim(procs, tmp_path / "rec", time_scale=4.0)         # a loaded 2-core machine: some margin
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    pc = PrintController(sim.settings(tmp_path), store, mini, record_dir=tmp_path / "rec")
    await pc.start()
    try:
        name = store.add_file("small.stl", small_stl.read_bytes())
        job = store.create_job(name)
        await pc.start_job(job["id"])
        await wait_state(pc, ("idle", "error"), 120)
        assert pc.state == "idle", pc.message
        assert store.get_job(job["id"])["state"] == "completed"
        revs = pc.info.revolutions
        assert revs == est.revolutions
    finally:
        await pc.close()
        store.close()
    # the driver's own record: grey = 255 - 85 * level (2 bits per pixel)
    vols = np.asarray(mini.drop_volumes_pl)
    fired = 0.0
    for n in revs:
        img = np.asarray(Image.open(tmp_path / "rec" / "printed" / f"rev_{n:05d}.png"))
        lev = (255 - img.astype(np.int64)) // 85
        assert ((255 - img.astype(np.int64)) % 85 == 0).all()
        fired += float(np.bincount(lev.ravel(), minlength=len(vols)) @ vols)
    assert fired > 0
    print(f"estimate {est.binder_pl:.1f} pl, driver fired {fired:.1f} pl over revolutions {revs.start}..{revs.stop - 1}, "
          f"difference {100 * (est.binder_pl - fired) / fired:+.4f} %")
    assert abs(est.binder_pl - fired) <= 0.005 * fired, (est.binder_pl, fired)
