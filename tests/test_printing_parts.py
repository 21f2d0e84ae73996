"""The print controller's parts, each alone (issue 10): segment state, speed governor, sync checker,
recovery decision, codec choice, live pictures. No simulator, no event loop: inputs in, decision out.
The whole controller against the simulated machine is tests/test_printer_hil.py."""
from __future__ import annotations

import dataclasses
import io
import math
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from helixhost.host.printing.base import PrintError
from helixhost.motion.poller import DriveState
from helixhost.host.printing.governor import RateMeter, SpeedGovernor, production_rate
from helixhost.host.printing.pictures import LivePictures
from helixhost.host.printing.recovery import decide
from helixhost.host.printing.segment import Segment
from helixhost.host.printing.sync import STRIKES, SyncChecker
from helixhost.host.printing.tiles import choose_codec

L = 3600


# ---------------------------------------------------------------------------- segment state
def test_segment_is_typed_and_starts_at_its_first_line():
    seg = Segment(start_line=7200, rev_n=2)
    assert seg.sent_to == 7200 and seg.stop_line is None and not seg.ramped
    with pytest.raises(AttributeError):
        seg.sent_too = 1            # a misspelt field is an error, not a new key  # noqa: B018
    assert "sent_to" in {f.name for f in dataclasses.fields(Segment)}


def test_segment_lookahead_counts_buffered_in_hand_and_queued():
    seg = Segment(start_line=1000, rev_n=0)
    seg.sent_to = 1500                                     # 1000..1499 sent
    assert seg.buffered(last_fired=1199) == 300            # 1200..1499 wait in the driver
    assert seg.buffered(last_fired=-1) == 500              # nothing fired yet: all of it
    seg.rev = SimpleNamespace(first_line=1000, end_line=2000)
    assert seg.in_hand() == 500                            # 1500..1999 wait for credit
    assert seg.lookahead(1199, queued_lines=3600) == 300 + 500 + 3600


def test_segment_status_age_follows_the_driver_reports():
    seg = Segment(start_line=0, rev_n=0)
    assert seg.status_age(None, now=10.0) == 0.0           # no report yet: not stale
    assert seg.status_age(5, now=10.0) == 0.0              # a new report
    assert seg.status_age(5, now=10.4) == pytest.approx(0.4)    # the same report, 0.4 s later
    assert seg.status_age(6, now=10.5) == 0.0


# ---------------------------------------------------------------------------- speed governor
def gov(**kw):
    a = dict(lines_per_rev=L, print_rps=1.0, baudrate=3_000_000, lookahead_revs=3, speed_margin=0.8)
    a.update(kw)
    return SpeedGovernor(**a)


def test_governor_slows_before_the_lookahead_runs_out():
    g = gov()
    rate = 3600.0                                          # lines/s at factor 1
    # 0.3 s of lookahead, below the low mark (0.6 s): slow down, to what the workers sustain
    t = g.target(1.0, rate, remaining=100_000, ahead=1080, buffered=1000, free=3000, production=2000.0,
                 link_cap=None)
    assert t == pytest.approx(min(0.8, 0.8 * 2000.0 / rate))
    assert g.changes(t, 1.0)
    # unknown production: 0.7 of the present factor, capped at 0.8
    t2 = g.target(1.0, rate, 100_000, 1080, 1000, 3000, 0.0, None)
    assert t2 == pytest.approx(0.7)


def test_governor_raises_when_recovered_and_holds_when_comfortable():
    g = gov()
    full = 3600.0
    # at factor 0.5 the arm runs 1800 lines/s; 5 s of lookahead and a full driver buffer: raise by 15 %
    t = g.target(0.5, full * 0.5, 100_000, ahead=9000, buffered=3000, free=1000, production=10_000.0,
                 link_cap=None)
    assert t == pytest.approx(0.575)
    # at full speed with plenty ahead: stays
    assert g.target(1.0, full, 100_000, 9000, 3000, 1000, 10_000.0, None) == 1.0
    # everything to the end is ready: back to full speed
    assert g.target(0.4, full * 0.4, remaining=500, ahead=600, buffered=100, free=0, production=0.0,
                    link_cap=None) == 1.0
    assert not g.changes(0.51, 0.5) and g.changes(1.0, 0.99)


def test_governor_slows_when_the_driver_starves_with_data_ready():
    g = gov()
    # 2.5 s ready but only 0.01 s in the driver's buffer: the link/sender is the bottleneck
    t = g.target(1.0, 3600.0, 100_000, ahead=9000, buffered=36, free=3964, production=10_000.0, link_cap=None)
    assert t == pytest.approx(0.75)


def test_governor_link_cap_feed_forward():
    g = gov(baudrate=1_000_000)
    seg = Segment(start_line=0, rev_n=0)
    st = SimpleNamespace(turns=0.0, t_host=100.0, velocity_rps=1.0)
    assert g.link_limit(seg, st, 3600.0, 3600.0, 100.0) is None          # no blocks in hand yet
    g.link_rate(seg, st, 3600.0)
    assert seg.ts_est == pytest.approx(1.0)                              # wall rate = drive rate: time scale 1
    assert g.link_rate(seg, st, 3600.0) == pytest.approx(0.8 * 1_000_000 / 10)
    # one block of 80 kB starting 360 lines ahead: 1 s of link time + 0.15 s for 0.1 s of travel
    seg.firsts = np.array([360], dtype=np.int64)
    seg.cum = np.array([80_000], dtype=np.int64)
    cap = g.link_limit(seg, st, 3600.0, 3600.0, 100.0)
    assert cap == pytest.approx(360 / (80_000 / 80_000 + 0.15) / 3600.0)
    t = g.target(1.0, 3600.0, 100_000, 9000, 3000, 1000, 10_000.0, link_cap=cap)
    assert t == pytest.approx(0.85 * cap)


def test_rate_meter_and_production_rate():
    m = RateMeter(L)
    S = lambda t, turns: SimpleNamespace(t_host=t, turns=turns)        # noqa: E731
    m.observe(S(0.0, 0.0))
    assert m.value == 0.0
    m.observe(S(0.02, 0.5))                                # < 50 ms later: ignored
    assert m.value == 0.0
    m.observe(S(0.1, 0.1))                                 # 0.1 turn in 0.1 s = 3600 lines/s
    assert m.value == pytest.approx(3600.0)
    m.observe(S(0.2, 0.15))                                # 1800 lines/s: EMA
    assert m.value == pytest.approx(0.7 * 3600 + 0.3 * 1800)
    pipe = SimpleNamespace(revs_done=4, worker_wall_s=2.0)
    assert production_rate(pipe, workers=2, lines_per_rev=L) == pytest.approx(2 * L / 0.5)
    assert production_rate(SimpleNamespace(revs_done=0, worker_wall_s=0.0), 2, L) == 0.0


def test_a_position_jump_is_no_travel_for_the_rate_meter():
    """An encoder glitch of one turn between two samples: taken as travel, the rate read 10-40 times too high
    and the sync window grew wider than the turn it should catch (CI, stop 26). The meter knows no time
    scale (here 5: the drive's 0.5 turn/s is 2.5 wall turns/s); it learns it from the samples it takes."""
    S = lambda t, turns, v=0.5: DriveState(turns=turns, velocity_rps=v, statusword=0x637,        # noqa: E731
                                           state="operation enabled", fault=False, t_host=t)
    ts, true = 5.0, 0.5 * 5.0 * L                                      # 9000 wall lines/s
    for gap in (0.05, 0.1, 0.2):                                       # the meter's sample gap at the jump
        m = RateMeter(L)
        t, turns = 0.0, 0.0
        for _ in range(10):
            m.observe(S(t, turns))
            t, turns = t + gap + 0.001, turns + 0.5 * ts * (gap + 0.001)
        assert m.value == pytest.approx(true) and m.k == pytest.approx(ts * L)
        m.observe(S(t, turns + 1.0))                                   # the glitch: one turn more, same speed
        assert m.value == pytest.approx(true) and m.jumps == 1, gap
        for _ in range(5):                                             # shifted for good: the rate is still true
            t, turns = t + gap + 0.001, turns + 0.5 * ts * (gap + 0.001)
            m.observe(S(t, turns + 1.0))
        assert m.value == pytest.approx(true) and m.jumps == 1
    # a ramp is explained by the velocity: 0.5 -> 1.5 turn/s over 0.1 s moves 0.1 turn (x 5 wall)
    m.observe(S(t + 0.1, turns + 1.0 + 0.5, v=1.5))
    assert m.value == pytest.approx(0.7 * true + 0.3 * 0.5 * L / 0.1) and m.jumps == 1
    # a k learned wrong (here: 10x) cannot freeze the meter: three misses in a row relearn it
    m = RateMeter(L)
    m.k = 10 * ts * L
    t, turns = 0.0, 0.0
    for _ in range(6):
        m.observe(S(t, turns))
        t, turns = t + 0.1, turns + 0.5 * ts * 0.1
    assert m.jumps == 2 and m.value == pytest.approx(true) and m.k == pytest.approx(ts * L)


# ---------------------------------------------------------------------------- sync checker
def test_sync_checker_stops_after_three_misses_in_a_row():
    sc = SyncChecker(L, tolerance_lines=8, poll_hz=50)
    seg = Segment(start_line=0, rev_n=0)
    st = SimpleNamespace(turns=10.0, t_host=5.0)           # drive at line 36000
    drive_line = 36000
    # in sync: fired line within the window
    for _ in range(5):
        assert sc.check(seg, st, drive_line - 3, now=5.0, wall_rate=3600.0, last_line=10 ** 6) is None
    assert sc.strikes == 0
    _, lo, hi, slack = sc.window(seg, st.turns, 0.0, 3600.0)
    assert lo < drive_line < hi and slack > 8
    bad = drive_line - 2000
    assert sc.check(seg, st, bad, 5.0, 3600.0, 10 ** 6) is None
    assert sc.check(seg, st, drive_line, 5.0, 3600.0, 10 ** 6) is None        # back in sync: strikes reset
    for i in range(STRIKES - 1):
        st = SimpleNamespace(turns=10.0, t_host=4.99 - 0.01 * i)      # strikes count new samples only
        assert sc.check(seg, st, bad, 5.0, 3600.0, 10 ** 6) is None
    why = sc.check(seg, SimpleNamespace(turns=10.0, t_host=4.9), bad, 5.0, 3600.0, 10 ** 6)
    assert why is not None and "out of sync" in why and str(bad) in why and "2000 lines" in why


def test_sync_checker_ignores_the_ends_of_the_job():
    sc = SyncChecker(L, tolerance_lines=8, poll_hz=50)
    seg = Segment(start_line=36000, rev_n=10)
    st = SimpleNamespace(turns=10.001, t_host=1.0)         # 3 lines into the segment: not in the job window
    for _ in range(10):
        assert sc.check(seg, st, 0, 1.0, 3600.0, 10 ** 6) is None
    seg.stop_line = 36100                                  # pausing: beyond the stop line is not checked
    st2 = SimpleNamespace(turns=36200 / L, t_host=1.0)
    for _ in range(10):
        assert sc.check(seg, st2, 0, 1.0, 3600.0, 10 ** 6) is None


# ---------------------------------------------------------------------------- recovery decision
def rec(**kw):
    a = dict(job_id=7, wire_id=7, auto_resume=True, journal=5000, driver_job=7, driver_last=5100,
             turns=5105 / L, drive_fault=False, lines_per_rev=L, tolerance_lines=8)
    a.update(kw)
    return decide(**a)


def test_recovery_resumes_when_all_three_agree():
    d = rec()
    assert d.resume and d.last == 5100 and "recovering job 7" in d.message
    d0 = rec(journal=None, driver_last=-1, turns=0.0)      # nothing fired yet: from the start
    assert d0.resume and d0.last is None


@pytest.mark.parametrize("kw, words", [
    (dict(auto_resume=False), "auto_resume is off"),
    (dict(driver_job=8), "holds job 8"),
    (dict(driver_last=-1), "reports no fired line"),
    (dict(driver_last=4900), "before the journal's 5000"),
    (dict(driver_last=5200, turns=5100 / L), "ahead of the arm"),
    (dict(turns=4000 / L), "ahead of the arm"),        # the arm lost its position: the same disagreement
])
def test_recovery_refuses_with_the_reason(kw, words):
    d = rec(**kw)
    assert not d.resume and words in d.message


# ---------------------------------------------------------------------------- codec choice
def test_codec_choice():
    v11 = {"codecs": [1, 2]}
    assert choose_codec("auto", v11, "socket://x") == 2
    assert choose_codec("auto", {"codecs": [1]}, "socket://x") == 1
    assert choose_codec("auto", None, "socket://x") == 1
    assert choose_codec(1, v11, "socket://x") == 1
    with pytest.raises(PrintError, match="update the driver firmware"):
        choose_codec(2, {"codecs": [1], "firmware": "fw 1.0"}, "socket://x")
    with pytest.raises(PrintError, match="is not auto, 1 or 2"):
        choose_codec(3, v11, "socket://x")


# ---------------------------------------------------------------------------- live pictures
def test_live_pictures_show_the_revolution_and_the_arm():
    from helixhost.geometry.machine import Machine
    m = Machine.load("helix-mini")
    lp = LivePictures(m)
    pv = np.zeros((min(128, m.num_nozzles), min(720, m.lines_per_rev)), np.uint8)
    pv[:, : pv.shape[1] // 2] = m.levels - 1               # the first half of revolution 3 fired, full
    for n in range(3 + lp.KEEP_REVS):
        lp.keep(n, pv if n == 3 else np.zeros_like(pv))
    assert sorted(lp.previews) == list(range(3, 3 + lp.KEEP_REVS))    # only the last KEEP_REVS are kept
    assert lp.KEEP_REVS >= 4                               # the sender runs > 2 revolutions ahead of the arm
    strip = np.asarray(Image.open(io.BytesIO(lp.png("strip", turns=3.75, marker=True))).convert("RGB"))
    assert strip.shape[:2] == pv.shape
    col = int(0.75 * pv.shape[1])
    assert (strip[:, col - 1] == (220, 30, 30)).all()      # the current line is marked
    assert strip[:, 0].max() == 0 and strip[:, -1].min() == 255     # black where fired, white where not
    lp.LIVE_MIN_PERIOD_S = 0.0
    disk = np.asarray(Image.open(io.BytesIO(lp.png("disk", turns=3.25, marker=False))).convert("RGB"))
    assert disk.shape == (256, 256, 3) and not ((disk == (220, 30, 30)).all(axis=2)).any()
    with pytest.raises(ValueError, match="'disk' or 'strip'"):
        lp.png("side", 0.0)
    assert math.isfinite(float(disk.mean()))
