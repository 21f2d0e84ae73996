"""Hardware in the loop: the operator's reset() and the connection keeper both connect a disconnected
controller; raced against each other they must open ONE inkjet link and ONE drive session (judged by the
simulated driver's own count of host connections and by the tasks left running), with the keeper listening
to the devices in use."""
from __future__ import annotations

import asyncio
import time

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


async def test_a_start_while_the_keeper_drops_the_lost_machine_is_refused_and_the_next_one_prints(procs, tmp_path):
    """The machine lost while idle: the keeper closes both devices (a socket's close takes ~0.3 s, on a worker
    thread) and connects afresh. An operator's start that comes while they are being closed must be refused as
    "not connected" with the job still queued, not begin on the link being closed (it hung there: its frames
    queued on a closing link were never sent, "0% sent", and the job's paused task then kept the keeper from
    ever reconnecting: every resume 503 "the drive is not connected"). Once reconnected, the start prints it."""
    from driver_record import assert_fired_exactly
    from helixhost.host.printing.base import PrintError
    from test_printer_hil import small_job, wait_state
    mini = Machine.load("helix-mini")
    sim = Sim(procs, tmp_path / "rec", time_scale=5.0)
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    pc = PrintController(sim.settings(tmp_path, codec=1), store, mini, record_dir=tmp_path / "rec")
    await pc.start()
    try:
        assert pc.state == "idle", pc.message
        job = small_job(store, tmp_path, mini, height_mm=2.0)
        old = pc.link
        reconnects = pc.keeper.reconnects
        pc.keeper._lose("test: the machine went away while idle")
        t_end = time.monotonic() + 10
        while not old.port.closing:          # the keeper's drop has begun: the old link is being closed
            assert time.monotonic() < t_end, "the keeper did not drop the lost machine"
            await asyncio.sleep(0.001)
        with pytest.raises(PrintError, match="not connected to the machine"):
            await asyncio.wait_for(pc.start_job(job["id"]), 30)
        assert pc._task is None or pc._task.done(), "a print task began on the devices being closed"
        assert store.get_job(job["id"])["state"] == "queued"
        t_end = time.monotonic() + 30
        while pc.keeper.reconnects == reconnects or pc.state != "idle":
            assert time.monotonic() < t_end, f"the keeper did not reconnect ({pc.state}: {pc.message})"
            await asyncio.sleep(0.02)
        assert pc.link is not old
        await pc.start_job(job["id"])
        for _ in range(4):                   # a loaded machine may pause for an underrun: the operator resumes
            await wait_state(pc, ("idle", "error", "paused"), 120)
            if pc.state != "paused":
                break
            await pc.resume()
        assert pc.state == "idle" and store.get_job(job["id"])["state"] == "completed", pc.message
        assert_fired_exactly(sim, pc.info.first_line, pc.info.last_line, job_id=job["id"])
    finally:
        await pc.close()
        store.close()
