"""The chaos suite's draw rules for its two inkjet transports (bench/chaos.py, issue 12): the serial unplug
runs only in pty mode, never with the proxy's faults; adding it to the registry leaves every other seed's
schedule as it was; and its command line refuses bad --start / --parallel / --only, naming the problem.
(The whole prints, pty mode and --parallel included, are in tests/test_chaos.py.)"""
from __future__ import annotations

import random
import subprocess

import pytest

from conftest import PYTHON, ROOT
from test_chaos import _load, chaos

faults = _load("_chaos_faults")
BENCH = ROOT / "bench"


def test_pty_only_faults_are_never_drawn_with_proxy_faults():
    reg = faults.FAULTS
    assert reg["serial_unplug"].modes == ("pty",)
    proxy = {n for n, f in reg.items() if f.modes == ("tcp",)}
    assert proxy == {"link_frames_drop", "link_frames_dup", "link_frames_reorder", "link_dead"}
    pty = 0
    for i in range(600):
        s = chaos.draw_schedule(random.Random(i), reg)
        names = {it["fault"] for it in s}
        for it in s:
            assert it["moment"] in reg[it["fault"]].moments, s
        if "serial_unplug" in names:
            pty += 1
            assert not names & proxy and chaos.schedule_mode(s) == "pty", s
        else:
            assert chaos.schedule_mode(s) == "tcp", s
        assert sum(it["moment"] in ("pause", "resume") for it in s) < 2 or len({it["moment"] for it in s}) == 1, s
    # about as often as a uniform pick over the 19 faults would give it (1 or 2 picks a scenario)
    assert 0.025 * 600 < pty < 0.15 * 600, pty
    # every moment the other printing faults have
    assert set(reg["serial_unplug"].moments) == set(faults.PRINTING)


def test_a_seed_keeps_its_schedule_unless_the_pty_draw_replaces_it():
    """The registry grew by a pty-only fault: the schedules without it are those drawn without it."""
    reg = faults.FAULTS
    tcp = {n: f for n, f in reg.items() if "tcp" in f.modes}
    changed = 0
    for i in range(1, 201):
        new, old = chaos.draw_schedule(random.Random(i), reg), chaos.draw_schedule(random.Random(i), tcp)
        if chaos.schedule_mode(new) == "tcp":
            assert new == old, i
        else:
            changed += 1
            assert new != old
    assert 0 < changed < 30, changed


def test_only_refuses_to_mix_transports():
    with pytest.raises(SystemExit, match="different inkjet transports.*schedule them apart"):
        chaos.parse_only("serial_unplug@mid+link_dead@ramp")
    assert chaos.schedule_mode(chaos.parse_only("serial_unplug@tile+daemon_kill@recovery")) == "pty"
    assert chaos.schedule_mode(chaos.parse_only("link_frames_dup@tile+link_drop@mid")) == "tcp"


def test_outcome_kinds():
    assert chaos.outcome_kind("timeout: job paused, printer idle") == "timeout"
    assert chaos.outcome_kind("aborted: by the operator") == "aborted"
    assert chaos.outcome_kind("resumed") == "resumed" and chaos.outcome_kind(None) == "?"


@pytest.mark.parametrize("args, word", [(["--scenarios", "3", "--start", "5"], "--start must be a scenario index 0..2"),
                                        (["--parallel", "0"], "--parallel must be 1..16")])
def test_bad_command_lines_are_refused_before_anything_runs(args, word, tmp_path):
    p = subprocess.run([PYTHON, str(BENCH / "chaos.py"), "--out", str(tmp_path / "w"), *args],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 2 and word in p.stderr, p.stderr
    assert not (tmp_path / "w").exists()          # refused before the baseline print (no workdir made)
