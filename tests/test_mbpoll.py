"""An independent Modbus client, Debian's mbpoll, reads and writes the simulated drive.

mbpoll numbers registers from 1 (reference = address + 1); ``-t 4`` holding, ``-t 3`` input
registers; ``:int`` 32-bit, low word first unless ``-B`` (high word first)."""
from __future__ import annotations

import asyncio
import re
import shutil

import pytest

from conftest import needs
from helixhost.motion import cia402_state
from helixsim.clock import SimClock
from helixsim.drive import DriveSim

pytestmark = [pytest.mark.timeout(60),
              needs(None if shutil.which("mbpoll") else "mbpoll is not installed (Debian: apt-get install mbpoll)")]


async def mbpoll(port, ref, table, *extra):
    args = ["mbpoll", "-m", "tcp", "-a", "1", "-r", str(ref), "-t", table, "-1",
            "-p", str(port), *extra]
    p = await asyncio.create_subprocess_exec(*args, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    out, err = await asyncio.wait_for(p.communicate(), 20)
    assert p.returncode == 0, f"{args}: rc {p.returncode}: {out.decode()} {err.decode()}"
    return out.decode()


def values(out: str) -> dict[int, int]:
    return {int(a): int(b) for a, b in re.findall(r"^\[(\d+)\]:\s+(-?\d+)", out, re.M)}


@pytest.mark.parametrize("mapname,start_turns", [("generic-cia402", 1234.5), ("lowword-rpm-gearbox", 321.25)])
async def test_mbpoll_reads_statusword_and_position(mapname, start_turns):
    sim = DriveSim(SimClock(1.0), mapname, start_turns=start_turns)
    port = await sim.serve("127.0.0.1", 0)
    try:
        m = sim.map
        sw, pos = m.registers["statusword"], m.registers["position_actual"]
        t = "4" if sw.table == "holding" else "3"
        out = await mbpoll(port, sw.address + 1, t, "127.0.0.1")
        assert cia402_state(values(out)[sw.address + 1]) == "switch on disabled"
        # 32-bit position in the map's word order: mbpoll's -B says "high word first"
        tp = ("4" if pos.table == "holding" else "3") + ":int"
        order = ["-B"] if m.word_order == "big" else []
        out = await mbpoll(port, pos.address + 1, tp, *order, "127.0.0.1")
        counts = values(out)[pos.address + 1]
        assert counts == round(start_turns * m.counts_per_rev * m.gear_ratio)
        assert counts > 65535                              # both words carry bits: the order matters
        # the same two registers read as 16-bit words show the order directly
        out = await mbpoll(port, pos.address + 1, tp[0], "-c", "2", "127.0.0.1")
        w = values(out)
        first, second = w[pos.address + 1], w[pos.address + 2]
        hi, lo = (first, second) if m.word_order == "big" else (second, first)
        assert (hi << 16) | lo == counts
    finally:
        await sim.close()


async def test_mbpoll_writes_controlword():
    sim = DriveSim(SimClock(1.0), "generic-cia402")
    port = await sim.serve("127.0.0.1", 0)
    try:
        ref = sim.map.registers["controlword"].address + 1
        await mbpoll(port, ref, "4", "127.0.0.1", "6")      # shutdown
        assert sim.state == "ready to switch on"
        await mbpoll(port, ref, "4", "127.0.0.1", "7")      # switch on
        assert sim.state == "switched on"
        out = await mbpoll(port, sim.map.registers["statusword"].address + 1, "4", "127.0.0.1")
        assert cia402_state(values(out)[sim.map.registers["statusword"].address + 1]) == "switched on"
    finally:
        await sim.close()
