import math

import numpy as np
import pytest
import yaml

from helixhost.config import ConfigError
from helixhost.machine import Machine


def test_helix_ref_geometry():
    m = Machine.load("helix-ref")
    assert m.num_nozzles == 6 * 1024
    assert len(m.heads) == 6
    assert m.layer_mm == pytest.approx(0.4)
    assert m.r_min_mm == pytest.approx(60.0)
    assert 490 < m.r_max_mm < 494
    # L derived so that the outer nozzle's drop spacing is at most the nozzle pitch
    pitch = 25.4 / 360
    assert m.r_max_mm * 2 * math.pi / m.lines_per_rev <= pitch + 1e-9
    assert m.r_max_mm * 2 * math.pi / (m.lines_per_rev - 1) > pitch
    assert 43_000 < m.lines_per_rev < 44_500
    assert m.rev_period_s == pytest.approx(m.lines_per_rev / 10_000)
    # arrays in arm order from the inside out within each head, heads overlapping by a few nozzles
    r = m.nozzle_radius_mm
    assert r.shape == (6144,) and m.nozzle_phase_rad.shape == (6144,) and m.nozzle_dz_mm.shape == (6144,)
    for a, b in zip(m.heads, m.heads[1:]):
        overlap = np.sum(r[a.first:a.stop] >= b.radius_mm - 1e-9)
        assert 1 <= overlap <= 8
    # staggered rows: odd heads at a small angular offset
    assert m.heads[0].phase_rad == 0 and 0 < m.heads[1].phase_rad < math.radians(10)
    assert m.bits_per_pixel == 2 and m.levels == 4 and m.build_height_mm == 1500


def test_helix_mini_is_small():
    m = Machine.load("helix-mini")
    assert 700 <= m.num_nozzles <= 1000
    assert 1000 < m.lines_per_rev < 10_000
    assert m.r_min_mm == pytest.approx(20.0)


def _write(tmp_path, data):
    p = tmp_path / "m.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def _base():
    return yaml.safe_load(open(Machine.load("helix-mini").source))


def test_unknown_key_is_named(tmp_path):
    d = _base()
    d["layer_pitch"] = 0.4
    with pytest.raises(ConfigError, match=r"m.yaml.*unknown key.*'layer_pitch'"):
        Machine.load(_write(tmp_path, d))


def test_unknown_key_in_head_is_named(tmp_path):
    d = _base()
    d["heads"][1]["nozle_count"] = 3
    with pytest.raises(ConfigError, match=r"heads\[1\].*nozle_count"):
        Machine.load(_write(tmp_path, d))


def test_out_of_range_names_key_and_range(tmp_path):
    d = _base()
    d["layer_mm"] = -1
    with pytest.raises(ConfigError, match=r"layer_mm.*-1.*>= 0.01"):
        Machine.load(_write(tmp_path, d))


def test_wrong_type(tmp_path):
    d = _base()
    d["heads"][0]["nozzles"] = "many"
    with pytest.raises(ConfigError, match=r"heads\[0\]\.nozzles.*whole number"):
        Machine.load(_write(tmp_path, d))


def test_bits_per_pixel_choice_and_volumes(tmp_path):
    d = _base()
    d["bits_per_pixel"] = 3
    with pytest.raises(ConfigError, match=r"bits_per_pixel.*not one of"):
        Machine.load(_write(tmp_path, d))
    d = _base()
    d["drop_volumes_pl"] = [0, 5, 4, 6]
    with pytest.raises(ConfigError, match="strictly increase"):
        Machine.load(_write(tmp_path, d))


def test_unknown_profile_lists_available():
    with pytest.raises(ConfigError, match="helix-ref"):
        Machine.load("no-such-machine")


def test_broken_yaml_names_line(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("name: x\nlayer_mm: [1,\n")
    with pytest.raises(ConfigError, match=r"bad.yaml.*line"):
        Machine.load(p)


def test_turns_to_position():
    m = Machine.load("helix-mini")
    n, k, ang, z = m.turns_to_position(3.25)
    assert n == 3 and k == int(0.25 * m.lines_per_rev)
    assert ang == pytest.approx(math.pi / 2)
    assert z == pytest.approx(m.z0_mm + 3.25 * m.layer_mm)
