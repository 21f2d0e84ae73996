"""Hardware in the loop: the operator's reset() and the connection keeper both connect a disconnected
controller; raced against each other they must open ONE inkjet link and ONE drive session (judged by the
simulated driver's own count of host connections and by the tasks left running), with the keeper listening
to the devices in use."""
from __future__ import annotations

import asyncio

import pytest

from driver_record import driver_status
from helixhost.geometry.machine import Machine
from helixhost.host.printing.controller import PrintController
from helixhost.host.store import JobStore
from test_printer_hil import Sim

pytestmark = pytest.mark.timeout(180)


def running(name: str) -> int:
    return sum(1 for t in asyncio.all_tasks() if t.get_name() == name and not t.done())


async def test_reset_and_the_keeper_racing_open_one_connection(procs, tmp_path):
    sim = Sim(procs, tmp_path / "rec", time_scale=5.0)
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    pc = PrintController(sim.settings(tmp_path, codec=1), store, Machine.load("helix-mini"),
                         record_dir=tmp_path / "rec")
    await pc.start()
    try:
        assert pc.state == "idle", pc.message
        await pc.keeper.stop()                       # its loop would reconnect by itself: race it by hand
        for rnd in range(4):
            await pc.keeper._drop()                  # the machine was lost while idle: both devices closed
            pc._set_state("error", "lost the machine")
            before = driver_status(sim)["connections"]
            calls = [pc.keeper.connect_once(), pc.reset()] if rnd % 2 == 0 else [pc.reset(), pc.keeper.connect_once()]
            res = await asyncio.gather(*calls, return_exceptions=True)
            assert not any(isinstance(r, BaseException) for r in res), res
            assert pc.state == "idle" and pc.link is not None and pc.drive is not None
            await asyncio.sleep(0.3)
            assert pc.link.connected and pc.drive.connected
            st = driver_status(sim)
            assert st["connections"] == before + 1, f"round {rnd}: {st['connections'] - before} inkjet connections"
            # one drive session polls, one link ticks: a second pair would leak its tasks (and its sockets)
            assert running("drive-poll") == 1 and running("inkjet-link-tick") == 1, \
                [t.get_name() for t in asyncio.all_tasks()]
            # the keeper hears the devices in use (else a later loss while idle goes unseen)
            assert pc.keeper._on_link_event in pc.link._listeners
            assert pc.keeper._on_drive_event in pc.drive._listeners
    finally:
        await pc.close()
        store.close()
