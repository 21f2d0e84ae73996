"""drive.timeout_s, drive.max_failed_polls and drive.rtu_retries: validated settings that reach the drive client,
and the watchdog they set: one failed poll after a host stall is not a lost drive, a drive that stays quiet is.
The stall and the failure are forced (the loop blocked, the simulated drive silent for one request), so the
ordering a busy PC produces by chance is tested every run."""
from __future__ import annotations

import asyncio
import time

import pytest
import yaml

from helixhost.config import ConfigError
from helixhost.host.printing.base import read_settings
from helixhost.host.settings import Settings
from helixhost.motion import DriveClient, DriveError
from helixsim.clock import SimClock
from helixsim.drive import DriveSim

pytestmark = pytest.mark.timeout(60)


def write(tmp_path, data):
    p = tmp_path / "helixhost.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def test_shipped_defaults_and_a_file_that_sets_them(tmp_path):
    d = Settings.load().drive
    assert (d.timeout_s, d.max_failed_polls, d.rtu_retries) == (0.5, 3, 2)
    s = Settings.load(write(tmp_path, {"drive": {"timeout_s": 0.25, "max_failed_polls": 5, "rtu_retries": 0}}))
    assert (s.drive.timeout_s, s.drive.max_failed_polls, s.drive.rtu_retries) == (0.25, 5, 0)
    # what the print engine hands the drive client
    assert read_settings(s).drive_options == {"timeout_s": 0.25, "max_failed_polls": 5, "rtu_retries": 0}
    c = DriveClient("tcp://127.0.0.1:1", **read_settings(s).drive_options)
    assert (c.timeout_s, c.max_failed_polls, c.rtu_retry_limit) == (0.25, 5, 0)


@pytest.mark.parametrize("data, needle", [
    ({"drive": {"timeout_s": 0}}, "drive.timeout_s"),
    ({"drive": {"timeout_s": 10}}, "drive.timeout_s"),
    ({"drive": {"timeout_s": "fast"}}, "drive.timeout_s"),
    ({"drive": {"max_failed_polls": 0}}, "drive.max_failed_polls"),
    ({"drive": {"max_failed_polls": 2.5}}, "drive.max_failed_polls"),
    ({"drive": {"rtu_retries": -1}}, "drive.rtu_retries"),
    ({"drive": {"rtu_retries": 6}}, "drive.rtu_retries"),
    ({"drive": {"rtu_retry": 1}}, "rtu_retry"),
])
def test_bad_drive_values_name_file_and_key(tmp_path, data, needle):
    p = write(tmp_path, data)
    with pytest.raises(ConfigError) as ei:
        Settings.load(p)
    assert str(p) in str(ei.value) and needle in str(ei.value)


@pytest.mark.parametrize("kw", [{"timeout_s": 0}, {"max_failed_polls": 0}, {"rtu_retries": -1},
                                {"max_failed_polls": True}])
def test_the_client_refuses_what_the_settings_would(kw):
    with pytest.raises(DriveError):
        DriveClient("tcp://127.0.0.1:1", **kw)


async def test_one_failed_poll_after_a_host_stall_is_not_a_lost_drive_two_quiet_ones_are():
    sim = DriveSim(SimClock(1.0), comm_timeout_s=0)
    port = await sim.serve("127.0.0.1", 0)
    c = DriveClient(f"tcp://127.0.0.1:{port}", poll_hz=5, timeout_s=0.3, max_failed_polls=3)
    assert c.link_timeout_s == 1.0
    events = []
    c.add_listener(events.append)
    try:
        await c.connect()
        await c.next_sample()
        failed0 = c.failed_polls
        time.sleep(1.2)                      # the host's loop stalls (a blocking call), longer than link_timeout_s
        await sim.inject_async("drop_link", duration_s=0.2, mode="silent")   # ... and its next poll fails
        t_end = time.monotonic() + 5
        while c.failed_polls == failed0 and time.monotonic() < t_end:
            await asyncio.sleep(0.02)
        assert c.failed_polls == failed0 + 1, "the forced failure did not happen"
        await c.next_sample(3.0)             # the next poll is its retry, and answers
        assert c.connected and not [e for e in events if e["type"] == "link_lost"], events
        # the drive goes quiet for good: called lost once two polls in a row failed past link_timeout_s
        await sim.inject_async("drop_link", duration_s=3.0, mode="silent")
        t_end = time.monotonic() + 5
        while c.connected and time.monotonic() < t_end:
            await asyncio.sleep(0.02)
        lost = [e for e in events if e["type"] == "link_lost"]
        assert lost and not c.connected and "failed polls" in lost[0]["message"]
    finally:
        await c.close()
        await sim.close()
