"""Calibration jobs and corrections (issue 14): every job slices and prints like any job, what the operator
reads off it decodes back to the nozzles / offsets that made it, and readings become validated profile
changes with a diff and a dated history, never touching a job already running."""
from __future__ import annotations

import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from helixhost.calibration import apply as ap
from helixhost.calibration.jobs import (coupon_features, decode_nozzle_check, decode_points, generate,
                                        head_align, ladder_fills, seams)
from helixhost.geometry.pattern import GridPattern
from helixhost.config import ConfigError
from helixhost.datapath import FiringPlanner
from helixhost.machine import Machine
from helixhost.model import MeshError, prepare
from helixhost.slicer import HelixSlicer

from test_bleed import covered

ROOT = Path(__file__).resolve().parents[1]


def drops(sl: HelixSlicer, n: int):
    """(line, nozzle) of every covered sample of revolution n."""
    return covered(*sl.runs(n))


def xy_of(m: Machine, k, j) -> np.ndarray:
    """Where the drops land, by machine m's geometry (the contract, written out here)."""
    ang = m.phi0_rad + 2 * math.pi * k / m.lines_per_rev + m.nozzle_phase_rad[j]
    r = m.nozzle_radius_mm[j]
    return np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1)


@pytest.fixture
def profile(tmp_path) -> Path:
    p = tmp_path / "helix-mini.yaml"
    shutil.copy(ROOT / "config" / "machines" / "helix-mini.yaml", p)
    return p


# ------------------------------------------------------------------------------- nozzle check
@pytest.mark.parametrize("name", ["helix-mini", "helix-ref"])
def test_nozzle_check_every_mark_decodes_to_its_own_nozzle(tmp_path, name):
    m = Machine.load(name)
    job = generate("nozzle-check", m, tmp_path)
    assert job.sheet_png.is_file() and "first + 10 * G + S" in job.sheet_txt.read_text()
    sl = HelixSlicer(str(job.job_file), m)                         # through prepare(), like any job
    n = sl.revolutions.stop - 1                                     # the top layer, as photographed
    k, j = drops(sl, n)
    xy = xy_of(m, k, j)
    # a photo that places each drop only to within +-0.3 mm radially (4 nozzle pitches)
    rng = np.random.default_rng(1)
    r = np.hypot(xy[:, 0], xy[:, 1])
    xy_photo = xy * ((r + rng.uniform(-0.3, 0.3, len(r))) / r)[:, None]
    ids = decode_points(xy_photo, GridPattern.load(job.job_file).info)
    dash = ids >= 0
    assert np.array_equal(ids[dash], j[dash])                       # no drop is read as another nozzle
    assert set(np.unique(j[dash])) == set(range(m.num_nozzles))      # and every nozzle has a dash
    # clogged nozzles: their drops are missing from the photo, and exactly they are read as missing
    clogged = {17, 18, m.heads[-1].first, m.num_nozzles - 1}
    keep = ~np.isin(j, list(clogged))
    seen = decode_nozzle_check(xy_photo[keep], GridPattern.load(job.job_file).info)
    assert set(range(m.num_nozzles)) - seen == clogged
    assert "No dash is expected" not in job.sheet_txt.read_text()           # feathered seams: all fire


def test_nozzle_check_sheet_names_the_nozzles_that_never_fire(tmp_path):
    d = Machine.load("helix-mini").to_dict()
    d.update(seam_policy="hard", nozzles_out=[100])
    job = generate("nozzle-check", Machine.from_dict(d), tmp_path)
    assert "these 5 nozzles" in job.sheet_txt.read_text() and ": 100, 428-431" in job.sheet_txt.read_text()


def test_nozzle_check_prints_through_the_pipeline(tmp_path):
    """The pattern file is a job: the pipeline's worker processes fire exactly the data path's levels."""
    import asyncio
    from helixhost.pipeline import RevolutionPipeline
    from helixhost.protocol import decode_line_block
    m = Machine.load("helix-mini")
    job = generate("nozzle-check", m, tmp_path)

    async def go():
        pipe = RevolutionPipeline(str(job.job_file), m, workers=1, lookahead_revs=1)
        info = await pipe.start()
        try:
            sl = HelixSlicer(str(job.job_file), m)
            assert info.revolutions == sl.revolutions == range(1, 3)
            pipe.seek(info.revolutions.start * m.lines_per_rev)
            rev = await pipe.next()
            got = np.concatenate([decode_line_block(b, m.num_nozzles, m.bits_per_pixel) for b in rev.blocks])
            want = FiringPlanner(m).firing(sl, rev.n)
            assert np.array_equal(got, want) and np.count_nonzero(want) > 10_000
        finally:
            await pipe.aclose()
    asyncio.run(go())


def test_pattern_for_another_machine_is_refused(tmp_path):
    job = generate("nozzle-check", Machine.load("helix-mini"), tmp_path)
    with pytest.raises(MeshError, match=r"made for helix-mini.*helixhost calibrate nozzle-check --machine helix-ref"):
        prepare(str(job.job_file), Machine.load("helix-ref"))
    bad = yaml.safe_load(job.job_file.read_text())
    bad["marks"]["j1"][0] = 10 ** 6
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(bad))
    with pytest.raises(MeshError, match=r"marks\[0\] is out of range"):
        prepare(str(tmp_path / "bad.yaml"), Machine.load("helix-mini"))


# ------------------------------------------------------------------------------- head align
def test_head_align_reading_gives_the_true_phase_and_radius(profile):
    """The host fires by the profile; the real head 1 sits 3 lines behind and 2 nozzles further out.
    Reading the print (drops placed by the real geometry) and applying it gives the real geometry."""
    prof = Machine.load(profile)
    p = prof.heads[1].pitch_mm
    e_lines, e_noz = 3, 2
    d = prof.to_dict()
    d["heads"] = [dict(h) for h in d["heads"]]
    d["heads"][1]["phase_deg"] = d["heads"][1]["phase_deg"] + e_lines * 360.0 / prof.lines_per_rev
    d["heads"][1]["radius_mm"] = d["heads"][1]["radius_mm"] + e_noz * p
    true = Machine.from_dict(d)
    pat = head_align(prof)
    info = pat.info["seams"][0]
    k, j = covered(*pat.runs(prof, pat.revolutions.start))
    L = prof.lines_per_rev
    xy = xy_of(true, k, j)
    ang = np.degrees(np.arctan2(xy[:, 1], xy[:, 0])) % 360
    r = np.hypot(xy[:, 0], xy[:, 1])
    inA = prof.nozzle_head[j] == 0
    # vernier: per pair i, the A tick's and B tick's mean angles; the best pair lines up
    T = math.degrees(1.0 / info["radius_mm"])
    v = 360.0 / L
    best = None
    for i in range(-10, 11):
        ta = info["vernier_deg"] + i * T
        tb = info["vernier_deg"] + i * (T + v)
        sa = inA & (np.abs(ang - ta) < T / 2)
        sb = ~inA & (np.abs(ang - tb) < T / 2) & (ang < info["blocks_deg"])
        err = abs(ang[sa].mean() - ang[sb].mean())
        best = min(best or (err, i), (err, i))
    ai = best[1]
    # blocks: the seamless one has a gap of one pitch between A's outermost and B's innermost drop
    bw = math.degrees(3.0 / info["radius_mm"])
    gaps = []
    for bi, i in enumerate(range(info["radius_index"][0], info["radius_index"][1] + 1)):
        a0 = info["blocks_deg"] + bi * bw
        sel = (ang >= a0) & (ang < a0 + math.degrees(2.0 / info["radius_mm"]))
        gaps.append((abs(r[sel & ~inA].min() - r[sel & inA].max() - p), i))
    ri = min(gaps)[1]
    assert (ai, ri) == (-e_lines, -e_noz)
    changes = ap.head_align(prof, [(1, ai, ri)])
    new = {c.path[-1]: c.new for c in changes}
    assert math.isclose(new["phase_deg"], d["heads"][1]["phase_deg"], abs_tol=1e-6)
    assert math.isclose(new["radius_mm"], d["heads"][1]["radius_mm"], abs_tol=1e-4)


def test_head_align_corrections_carry_outwards():
    ref = Machine.load("helix-ref")
    assert [s["overlap_nozzles"] for s in seams(ref)] == [4] * 5
    ch = {c.key: c.new for c in ap.head_align(ref, [(1, 0, 1), (3, 2, 0)])}
    p = ref.heads[0].pitch_mm
    # head 1 moves in by one pitch and every head beyond it with it; head 3 on top turns by -2 lines
    for h in range(1, 6):
        assert math.isclose(ch[f"heads[{h}].radius_mm"], ref.to_dict()["heads"][h]["radius_mm"] - p, abs_tol=1e-5)
    for h in range(3, 6):
        assert math.isclose(ch[f"heads[{h}].phase_deg"],
                            ref.to_dict()["heads"][h]["phase_deg"] - 2 * 360 / ref.lines_per_rev, abs_tol=1e-6)
    assert "heads[0].radius_mm" not in ch and "heads[2].phase_deg" not in ch
    with pytest.raises(ConfigError, match="seam 9 does not exist"):
        ap.head_align(ref, [(9, 0, 0)])


# ------------------------------------------------------------------------------- density ladder
def test_density_ladder_blocks_carry_their_fill(tmp_path):
    m = Machine.load("helix-mini")
    job = generate("density-ladder", m, tmp_path)
    pat = GridPattern.load(job.job_file)
    fills = pat.info["fills"]
    assert fills == ladder_fills(m) and fills[-1] == m.binder_fill and fills[0] < fills[-1]
    sl = HelixSlicer(str(job.job_file), m)
    for n in (2, 3):                                               # two layers: different thinning
        k, j = drops(sl, n)
        ang = np.degrees(2 * np.pi * k / m.lines_per_rev + m.nozzle_phase_rad[j])
        marks = pat.marks
        for i, f in enumerate(fills):
            sel = (ang >= marks["a0_deg"][i]) & (ang < marks["a1_deg"][i]) & (j >= marks["j0"][i]) & (j < marks["j1"][i])
            area = (marks["j1"][i] - marks["j0"][i]) * np.ptp(np.round(
                (np.radians(marks["a0_deg"][i]) - m.nozzle_phase_rad[marks["j0"][i]]) * m.lines_per_rev / (2 * np.pi)
                + np.array([0, np.radians(marks["a1_deg"][i] - marks["a0_deg"][i]) * m.lines_per_rev / (2 * np.pi)])))
            assert abs(sel.sum() / area - f / m.binder_fill) < 0.02, (i, sel.sum() / area, f)
    assert not np.array_equal(drops(sl, 2)[0], drops(sl, 3)[0])
    ch, _ = ap.density_ladder(m, step=3, job=job.job_file)
    assert ch[0].new == fills[2]
    with pytest.raises(ConfigError, match="blocks 1..7"):
        ap.density_ladder(m, step=9)


# ------------------------------------------------------------------------------- coupon
def test_coupon_mesh_and_job(tmp_path):
    m = Machine.load("helix-mini")
    job = generate("coupon", m, tmp_path)
    pm = prepare(str(job.job_file), m)
    assert pm.mesh.is_watertight
    ext = np.sort(pm.mesh.extents)
    assert np.allclose(ext, [12.0, 40.0, 60.0], atol=1e-6)
    feats = yaml.safe_load((tmp_path / "coupon-features.yaml").read_text())
    assert set(feats) == set(coupon_features())
    assert HelixSlicer(pm, m).revolutions == range(0, 30)


def _synthetic(c_xy, beta_xy, c_z, beta_z, s=1.0, b=0.0, bz=0.0, sz=1.0):
    """Caliper values of a coupon printed with compensation (s, b) on sand that bleeds beta, shrinks c."""
    out = {}
    for name, (D, kind, axis, _) in coupon_features().items():
        sg = 1 if kind == "outer" else -1
        if axis == "xy":
            out[name] = c_xy * (s * D - 2 * sg * b + 2 * sg * beta_xy)
        else:
            out[name] = c_z * (sz * D - 2 * bz + 2 * beta_z)
    return out


def test_coupon_fit_recovers_bleed_and_shrink_and_says_how_good():
    m = Machine.load("helix-mini")
    rd = _synthetic(0.985, 0.31, 0.99, 0.22)
    changes, notes, fit = ap.coupon(m, rd)
    new = {c.path[-1]: c.new for c in changes}
    assert math.isclose(new["scale_xy"], 1 / 0.985, abs_tol=2e-5) and math.isclose(new["bleed_xy_mm"], 0.31, abs_tol=2e-4)
    assert math.isclose(new["scale_z"], 1 / 0.99, abs_tol=2e-5) and math.isclose(new["bleed_z_mm"], 0.22, abs_tol=2e-4)
    assert fit["xy"]["rms_mm"] < 1e-6 and fit["xy"]["readings"] == 8
    # second round: printed with those values, the sand gives the nominal sizes back: nothing to change
    m2 = Machine.from_dict({**m.to_dict(), "compensation": new})
    rd2 = _synthetic(0.985, 0.31, 0.99, 0.22, s=new["scale_xy"], b=new["bleed_xy_mm"], bz=new["bleed_z_mm"],
                     sz=new["scale_z"])
    assert all(abs(rd2[k] - coupon_features()[k][0]) < 1e-3 for k in rd2)
    assert ap.coupon(m2, {k: round(v, 3) for k, v in rd2.items()})[0] == []
    # a misread feature shows in the fit quality, named
    bad = dict(rd)
    bad["hole_6"] += 0.4
    _, notes, fit = ap.coupon(m, bad)
    assert fit["xy"]["max_mm"] > 0.2 and "(hole_6)" in " ".join(notes)
    with pytest.raises(ConfigError, match="unknown coupon reading"):
        ap.coupon(m, {"plate_q": 3.0})
    with pytest.raises(ConfigError, match="measure in mm"):
        ap.coupon(m, {"plate_x": 2.36, "plate_y": 1.57})


def test_coupon_closed_loop_on_the_print_grid(tmp_path):
    """Readings taken off the sliced grid of a coupon printed with (bleed, scale) and no sand physics fit
    back to 'no compensation needed beyond what the grid did': scale 1, bleed 0 (within a pitch)."""
    base = Machine.load("helix-mini")
    m = Machine.from_dict({**base.to_dict(), "compensation": {"bleed_xy_mm": 0.35, "scale_xy": 1.02}})
    job = generate("coupon", m, tmp_path)
    pm = prepare(str(job.job_file), m)
    sl = HelixSlicer(pm, m)
    n = 5                                                           # z 2.0..2.4 mm: inside the plate
    k, j = drops(sl, n)
    xy = xy_of(m, k, j)
    # back to coupon coordinates: its long side lies along y, its centre at (r, 0)
    r0 = 0.5 * (m.r_min_mm + m.r_max_mm)
    u, w = xy[:, 1], -(xy[:, 0] - r0)                                # coupon x, y
    rd = {"plate_x": np.ptp(u[np.abs(w) < 2]), "plate_y": np.ptp(w[np.abs(u) < 2])}
    for d, x in ((4.0, -20.0), (6.0, -8.0), (10.0, 8.0)):
        cy = -9.0
        near = np.hypot(u - x * 1.02 - 0, w - cy * 1.02)
        rd[f"hole_{d:g}"] = 2 * near.min()
    changes, notes, fit = ap.coupon(base, {k: float(v) for k, v in rd.items()})
    assert fit["xy"]["rms_mm"] < 0.1
    g, e = fit["xy"]["scale_measured"], fit["xy"]["bleed_excess_mm"]
    assert abs(g - 1.02) < 0.004 and abs(e + 0.35) < 0.08                # what the compensation did


# ------------------------------------------------------------------------------- the profile file
def test_apply_shows_a_diff_validates_and_writes_with_history(profile):
    m = Machine.load(profile)
    old = profile.read_text()
    pl = ap.plan(m, "nozzle-check", ap.nozzle_check(m, [17, 403]), {"missing": [17, 403]})
    assert "-nozzles_out: []" in pl.diff and "+nozzles_out: [17, 403]" in pl.diff
    assert pl.kept_layout and profile.read_text() == old                 # nothing written yet
    ap.write(pl)
    new = profile.read_text()
    assert Machine.load(profile).nozzles_out == (17, 403)
    assert [ln for ln in old.splitlines() if ln.startswith("#")] == [ln for ln in new.splitlines() if ln.startswith("#")]
    hist = yaml.safe_load(ap.history_path(profile).read_text())
    assert hist[-1]["kind"] == "nozzle-check" and hist[-1]["changes"][0] == {"key": "nozzles_out", "old": [], "new": [17, 403]}
    assert hist[-1]["old_profile"] == old
    # a second change appends; the compensation section is added in the file's style
    m = Machine.load(profile)
    pl = ap.plan(m, "coupon", ap.coupon(m, _synthetic(0.99, 0.2, 1.0, 0.1))[0], {})
    ap.write(pl)
    assert len(yaml.safe_load(ap.history_path(profile).read_text())) == 2
    c = Machine.load(profile).compensation
    assert c.bleed_xy_mm == pytest.approx(0.2, abs=1e-3) and c.scale_xy == pytest.approx(1 / 0.99, abs=1e-4)
    assert "compensation:" in profile.read_text() and "# helix-mini" in profile.read_text()


def test_apply_refuses_what_would_break_the_profile(profile):
    m = Machine.load(profile)
    with pytest.raises(ConfigError, match="outside 0..859"):
        ap.nozzle_check(m, [900])
    with pytest.raises(ConfigError, match="out of range"):
        ap.density_ladder(m, fill=1.5)
    # a change the profile's own validation refuses (heads out of order) is never written
    bad = [ap.Change(("heads", 1, "radius_mm"), 50.0567, 10.0)]
    with pytest.raises(ConfigError, match="inside out|inside\n|heads must be listed"):
        ap.plan(m, "head-align", bad, {})
    assert Machine.load(profile).heads[1].radius_mm == 50.0567


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "helixhost.cli", *args], capture_output=True, text=True,
                          timeout=300, cwd=cwd)


def test_cli_generate_and_apply(profile, tmp_path):
    r = run_cli("calibrate", "head-align", "--machine", str(profile), "--out", str(tmp_path / "ha"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "ha" / "head-align.yaml").is_file() and (tmp_path / "ha" / "head-align-sheet.png").is_file()
    assert "seam 1: head 0 | head 1" in r.stdout
    r = run_cli("slice", str(tmp_path / "ha" / "head-align.yaml"), "--machine", str(profile), "--out",
                str(tmp_path / "sl"))
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (tmp_path / "sl").glob("rev_*.png"))[:1] == ["rev_00001.png"]
    before = profile.read_text()
    r = run_cli("calibrate", "apply", "head-align", "--machine", str(profile), "--seam", "1:-2:1")
    assert r.returncode == 0, r.stderr
    assert "heads[1].phase_deg: 3.0 -> " in r.stdout and "not written" in r.stdout and profile.read_text() == before
    r = run_cli("calibrate", "apply", "head-align", "--machine", str(profile), "--seam", "1:-2:1", "--write")
    assert r.returncode == 0 and "written" in r.stdout
    assert Machine.load(profile).heads[1].radius_mm == pytest.approx(50.0567 - 0.0705556, abs=1e-5)
    r = run_cli("calibrate", "apply", "coupon", "--machine", str(profile), "plate_x=60.4", "bogus")
    assert r.returncode == 2 and "NAME=MM" in r.stderr and "Traceback" not in r.stderr


def test_a_running_job_keeps_the_profile_it_started_with(profile):
    """The pipeline's workers hold the profile of the job's start: writing the file changes nothing."""
    import asyncio
    import trimesh
    from helixhost.pipeline import RevolutionPipeline
    from helixhost.protocol import decode_line_block
    m = Machine.load(profile)
    box = trimesh.creation.box(bounds=[[35, -5, 0], [45, 5, 3]])

    async def go():
        pipe = RevolutionPipeline(box, m, workers=1, lookahead_revs=1)
        info = await pipe.start()
        try:
            pipe.seek(info.revolutions.start * m.lines_per_rev)
            first = await pipe.next()
            # meanwhile the operator enters a nozzle check and a bleed: both change what prints
            ap.write(ap.plan(m, "nozzle-check", ap.nozzle_check(m, list(range(200, 240))), {}))
            m2 = Machine.load(profile)
            ap.write(ap.plan(m2, "coupon", [ap.Change(("compensation", "bleed_xy_mm"), 0.0, 1.0)], {}))
            m3 = Machine.load(profile)
            assert m3.nozzles_out and m3.compensation.bleed_xy_mm == 1.0
            rev = await pipe.next()
            got = np.concatenate([decode_line_block(b, m.num_nozzles, m.bits_per_pixel) for b in rev.blocks])
            old = FiringPlanner(m).firing(HelixSlicer(box, m), rev.n)
            new = FiringPlanner(m3).firing(HelixSlicer(box, m3), rev.n)
            assert np.array_equal(got, old) and not np.array_equal(got, new)
            assert first.n + 1 == rev.n
        finally:
            await pipe.aclose()
    asyncio.run(go())


# ------------------------------------------------------------------------------- the sheets' pictures (issue 25)
def test_ladder_sheet_labels_every_block_on_it_and_draws_the_pin(tmp_path):
    from helixhost.calibration.jobs import _ladder_labels
    m = Machine.load("helix-mini")
    job = generate("density-ladder", m, tmp_path)
    pat = GridPattern.load(job.job_file)
    lab = _ladder_labels(pat, m)
    fills, mk = pat.info["fills"], pat.marks
    assert [t.split("\n") for _x, _y, t, *_ in lab["labels"]] == [[str(i + 1), f"fill {f:g}"] for i, f in enumerate(fills)]
    for i, (x, y, *_r) in enumerate(lab["labels"]):                  # each label lies on its own block
        a = (np.degrees(np.arctan2(y, x) - m.phi0_rad)) % 360
        assert mk["a0_deg"][i] <= a <= mk["a1_deg"][i]
    (poly, name), = lab["shapes"]
    a = [(np.degrees(np.arctan2(y, x) - m.phi0_rad)) % 360 for x, y in poly]
    assert name == "pin" and mk["a0_deg"][0] <= min(a) and max(a) <= mk["a1_deg"][0]    # on block 1
    from PIL import Image
    assert Image.open(job.sheet_png).size[0] > 600


def test_coupon_pins_stand_free():
    """pin_3 stood inside step_4 (12 mm tall, the pin 10): the sheet asked for a feature the print did not have."""
    from helixhost.calibration.jobs import coupon_mesh
    mesh = coupon_mesh()
    rot = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)       # coupon_mesh turns it 90 degrees about z
    for dia, x in ((3.0, 8.0), (5.0, 16.0), (8.0, 25.0)):
        inside = rot @ np.array([x, 11.0, 8.0])
        beside = rot @ np.array([x + dia / 2 + 0.5, 11.0, 8.0])
        above = rot @ np.array([x, 11.0, 10.5])
        assert mesh.contains([inside, beside, above]).tolist() == [True, False, False], dia
