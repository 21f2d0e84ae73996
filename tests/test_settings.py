"""Daemon settings: shipped default valid, typed/bounded getters, unknown keys refused, file and key named."""
from __future__ import annotations

import os
import stat

import pytest
import yaml

from helixhost.config import ConfigError
from helixhost.settings import Settings, default_config_path


def write(tmp_path, data, name="helixhost.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return p


def test_shipped_default_is_valid_and_every_key_commented():
    s = Settings.load()
    assert s.server.host == "127.0.0.1"
    assert 1 <= s.server.port <= 65535
    assert s.print.lookahead_revs >= 1 and s.drive.poll_hz > 0 and s.inkjet.baudrate > 0
    text = default_config_path().read_text()
    for line in text.splitlines():
        stripped = line.strip()
        if stripped and not stripped.startswith("#") and ":" in stripped and not stripped.endswith(":"):
            assert "#" in line, f"uncommented key in the shipped settings: {line!r}"


def test_partial_file_takes_defaults_and_relative_paths(tmp_path):
    p = write(tmp_path, {"server": {"port": 8123, "data_dir": "data"}, "print": {"record_dir": "rec"}})
    s = Settings.load(p)
    assert s.server.port == 8123
    assert s.server.data_dir == (tmp_path / "data").absolute()
    assert s.server.log_file == s.server.data_dir / "helixhost.log"
    assert s.print.record_dir == s.server.data_dir / "rec"
    assert s.drive.map == "generic-cia402"


def test_overrides_and_env(tmp_path, monkeypatch):
    p = write(tmp_path, {"server": {"data_dir": str(tmp_path / "a")}})
    monkeypatch.setenv("HELIXHOST_DATA_DIR", str(tmp_path / "b"))
    assert Settings.load(p).data_dir == tmp_path / "b"
    s = Settings.load(p, overrides={"data_dir": str(tmp_path / "c"), "port": 0})
    assert s.data_dir == tmp_path / "c" and s.server.port == 0


@pytest.mark.parametrize("data, needle", [
    ({"server": {"prot": 80}}, "'prot'"),
    ({"srever": {}}, "'srever'"),
    ({"print": {"lookahead_revs": 0}}, "print.lookahead_revs"),
    ({"server": {"port": 70000}}, "server.port"),
    ({"server": {"port": "http"}}, "server.port"),
    ({"print": {"speed_margin": 1.5}}, "print.speed_margin"),
    ({"drive": {"url": "http://x"}}, "drive.url"),
    ({"server": {"cors_origins": ["example.com"]}}, "server.cors_origins[0]"),
    ({"server": {"api_key": "short"}}, "server.api_key"),
    ({"print": {"auto_resume": "yes"}}, "print.auto_resume"),
    ({"print": {"auto_resume_after_s": -1}}, "print.auto_resume_after_s"),
    ({"print": {"auto_resume_after_s": 7200}}, "print.auto_resume_after_s"),
    ({"print": {"auto_resume_max": 101}}, "print.auto_resume_max"),
    ({"print": {"auto_resume_max": 1.5}}, "print.auto_resume_max"),
    ({"print": {"auto_resume_maxx": 1}}, "auto_resume_maxx"),
    ({"print": {"codec": 3}}, "print.codec"),
    ({"print": {"codec": "tile"}}, "print.codec"),
])
def test_bad_values_name_file_and_key(tmp_path, data, needle):
    p = write(tmp_path, data)
    with pytest.raises(ConfigError) as ei:
        Settings.load(p)
    msg = str(ei.value)
    assert str(p) in msg and needle in msg


def test_print_codec_auto_1_2_and_refusals(tmp_path):
    assert Settings.load().print.codec == "auto"                         # the shipped default
    assert Settings.load(write(tmp_path, {"print": {}})).print.codec == "auto"
    for given, want in (("auto", "auto"), (1, 1), (2, 2), ("2", 2), ("1", 1)):
        assert Settings.load(write(tmp_path, {"print": {"codec": given}})).print.codec == want
    for bad in (0, 3, "tile", True, 2.0, [2]):
        with pytest.raises(ConfigError) as ei:
            Settings.load(write(tmp_path, {"print": {"codec": bad}}))
        msg = str(ei.value)
        assert "print.codec" in msg and "auto, 1, 2" in msg, msg


def test_missing_file_and_bad_yaml(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        Settings.load(tmp_path / "nope.yaml")
    p = write(tmp_path, "server: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        Settings.load(p)


def test_api_key_generated_once_0600(tmp_path):
    s = Settings.load(write(tmp_path, {"server": {"data_dir": str(tmp_path / "d")}}))
    assert s.read_api_key() is None
    key, gen = s.ensure_api_key()
    assert gen and len(key) >= 24
    f = tmp_path / "d" / "api_key"
    assert stat.S_IMODE(os.stat(f).st_mode) == 0o600
    key2, gen2 = s.ensure_api_key()
    assert key2 == key and not gen2


def test_api_key_file_and_literal(tmp_path):
    kf = tmp_path / "key.txt"
    kf.write_text("secret-key-123\n")
    s = Settings.load(write(tmp_path, {"server": {"api_key_file": "key.txt", "data_dir": str(tmp_path)}}))
    assert s.ensure_api_key() == ("secret-key-123", False)
    s = Settings.load(write(tmp_path, {"server": {"api_key": "literal-key-1"}}, "b.yaml"))
    assert s.read_api_key() == "literal-key-1"
    s = Settings.load(write(tmp_path, {"server": {"api_key_file": "missing.txt"}}, "c.yaml"))
    with pytest.raises(ConfigError, match="missing.txt"):
        s.read_api_key()


def test_settings_are_frozen():
    import dataclasses
    s = Settings.load()
    port = s.server.port
    with pytest.raises(dataclasses.FrozenInstanceError, match="cannot assign to field 'port'"):
        s.server.port = 1
    assert s.server.port == port
    # every section, and the whole, refuses assignment the same way (frozen dataclasses, not a convention)
    for f in dataclasses.fields(s):
        sec = getattr(s, f.name)
        with pytest.raises(dataclasses.FrozenInstanceError, match=f"cannot assign to field '{f.name}'"):
            setattr(s, f.name, sec)
        if dataclasses.is_dataclass(sec):
            name = dataclasses.fields(sec)[0].name
            with pytest.raises(dataclasses.FrozenInstanceError, match=f"cannot assign to field '{name}'"):
                setattr(sec, name, getattr(sec, name))


def test_systemd_unit():
    import configparser
    import shutil
    import subprocess
    from helixhost.config import config_dir
    unit = config_dir() / "helixhost.service"
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str
    cp.read_string(unit.read_text())
    svc = cp["Service"]
    assert svc["ExecStart"] == "/usr/bin/env helixhost serve --config /etc/helixhost/helixhost.yaml"
    assert svc["Restart"] == "on-failure" and svc["Type"] in ("simple", "notify")
    assert svc["User"] == "helixhost" and "dialout" in svc["SupplementaryGroups"]
    assert svc["StateDirectory"] == "helixhost" and svc["NoNewPrivileges"] == "yes"
    if shutil.which("systemd-analyze"):
        r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
        bad = [l for l in (r.stdout + r.stderr).splitlines()
               if "helixhost.service" in l and ("Unknown" in l or "Invalid" in l or "Failed to parse" in l)]
        assert not bad, bad


def test_auto_resume_settings_defaults_and_off(tmp_path):
    pr = Settings.load().print                                          # the shipped file
    assert (pr.auto_resume_after_s, pr.auto_resume_max) == (5.0, 3)
    pr = Settings.load(write(tmp_path, {"print": {"auto_resume_after_s": 0, "auto_resume_max": 0}})).print
    assert (pr.auto_resume_after_s, pr.auto_resume_max) == (0.0, 0)
