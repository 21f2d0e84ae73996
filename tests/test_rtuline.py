"""The RTU line budget of a status poll (helixhost.motion.rtuline), against hand-counted frames."""
from __future__ import annotations

import pytest

from helixhost.motion.maps import DriveMap
from helixhost.motion.rtuline import char_time_s, fit_poll_hz, poll_budget, t35_s

STATUS = ["statusword", "position_actual", "velocity_actual"]


def test_character_time_and_gap_follow_the_serial_line_spec():
    assert char_time_s(115200) == pytest.approx(10 / 115200)              # 8N1: start + 8 + stop
    assert char_time_s(19200, parity="E") == pytest.approx(11 / 19200)    # 8E1: + parity
    assert char_time_s(9600, stopbits=2) == pytest.approx(11 / 9600)
    assert t35_s(115200) == 0.00175                                       # fixed above 19200 baud
    assert t35_s(19200) == pytest.approx(3.5 * 10 / 19200)


def test_generic_map_needs_three_requests_the_monitor_block_one():
    g = DriveMap.load("generic-cia402").blocks(STATUS)
    m = DriveMap.load("lowword-rpm-gearbox").blocks(STATUS)
    assert len(g) == 3 and len(m) == 1 and m[0][2] == 6
    bg, bm = poll_budget(g, 19200), poll_budget(m, 19200)
    # generic: 3 x (8-byte request + 5 + 2n reply), n = 1, 2, 2
    assert bg["chars"] == 3 * 13 + 2 * (1 + 2 + 2) == 49 and bm["chars"] == 13 + 12
    c, gap = 10 / 19200, 3.5 * 10 / 19200
    assert bg["seconds"] == pytest.approx(49 * c + 6 * gap + 3 * 0.001)
    assert bm["seconds"] == pytest.approx(25 * c + 2 * gap + 0.001)
    assert bm["max_hz"] > 2 * bg["max_hz"]                                # one read per poll: > twice the rate


def test_fit_clamps_with_a_reason_and_leaves_a_fitting_rate_alone():
    g = DriveMap.load("generic-cia402").blocks(STATUS)
    hz, b, msg = fit_poll_hz(50, g, {"baudrate": 19200}, "rtu:///dev/ttyUSB1?baudrate=19200")
    assert msg is not None and hz == pytest.approx(0.8 * b["max_hz"]) and hz < 50
    for word in ("rtu:///dev/ttyUSB1", "19200 baud", "3 request", "50 Hz", "adjacent registers", "poll_hz"):
        assert word in msg, (word, msg)
    hz, b, msg = fit_poll_hz(20, g, {"baudrate": 19200})
    assert msg is None and hz == 20
    hz, b, msg = fit_poll_hz(0, g, {"baudrate": 19200})                  # as fast as possible: asked for
    assert msg is None and hz == 0
    hz, b, msg = fit_poll_hz(40, g, {"baudrate": 115200})
    assert msg is None and hz == 40 and b["fits_hz"] >= 40
    m = DriveMap.load("lowword-rpm-gearbox").blocks(STATUS)                 # one read a poll: 50 Hz fits
    assert fit_poll_hz(50, m, {"baudrate": 115200})[2] is None
