"""Hardware in the loop: the inkjet link lost during a resume's pre-fill, both orderings of the race forced
(issue 20, deliverable 4; a race from the last release).

When the driver goes quiet while the resume pre-fills its buffer, two things reach the print controller: the
sender's ``DriverLostError`` (its send fails) and the link's own ``driver_lost`` event. Whichever comes first,
the job must end up paused at the driver's last fired line with a reason naming the lost driver, and the next
resume must print the rest, every line once by the simulated driver's own record.

The hook: the first pre-fill block of the resume mutes the simulated driver (``inject mute``) and is held until
the link has called the driver lost, then sent (and refused: the link is down). ``event_first`` lets the link's
event reach the controller at once (as it does in the link's ticker); ``sender_first`` holds the event back
from the controller until the sender's error has been handled, so the other path is taken. The hook records
the order in which the controller got the two, so each run proves its ordering. (Found on the way: during a
resume's pre-fill the controller is still "paused", so it ignores the link's event; the sender's error is what
pauses the job in both orderings.)
"""
from __future__ import annotations

import asyncio

import pytest

from driver_record import assert_fired_exactly
from helixhost.wire.link import DriverLostError, LinkClosedError, LinkTimeout
from test_printer_hil import Rig, mini, small_job, wait_line, wait_state  # noqa: F401  (mini: fixture)

pytestmark = pytest.mark.timeout(240)


@pytest.mark.parametrize("order", ["event_first", "sender_first"])
async def test_link_lost_during_the_resume_prefill_pauses_and_the_next_resume_prints_every_line_once(
        procs, tmp_path, mini, order):
    async with Rig(procs, tmp_path, mini, time_scale=3.0, auto_resume_max=0) as r:
        pc, link = r.pc, r.pc.link
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await pc.start_job(job["id"])
        await wait_line(pc, pc.info.first_line + mini.lines_per_rev, 60)
        await pc.pause()
        assert pc.state == "paused", pc.message

        lost = asyncio.Event()
        link.add_listener(lambda ev: ev.get("type") == "driver_lost" and lost.set())
        held_back: list = []
        seen: list = []              # the order in which the controller got the two: "event", "sender"
        hook = {"armed": True, "handled": False}
        ctl = pc._on_link_event
        i = link._listeners.index(ctl)

        def relay(ev, _ctl=ctl):
            if ev.get("type") == "driver_lost":
                if order == "sender_first" and not hook["handled"]:
                    held_back.append(ev)           # to the controller after the sender's error was handled
                    return None
                seen.append("event")
            return _ctl(ev)
        link._listeners[i] = relay             # before the test's own listener: the controller hears it first

        orig_send = link.send_block

        async def send_block(block):
            if not hook["armed"]:
                return await orig_send(block)
            hook["armed"] = False
            await asyncio.to_thread(r.sim.control, op="inject", target="inkjet", fault="mute")
            await asyncio.wait_for(lost.wait(), 30)       # the link calls the driver lost (no frame for its limit)
            try:
                return await orig_send(block)
            except (DriverLostError, LinkClosedError, LinkTimeout):     # the link is down: which, is the link's
                seen.append("sender")
                raise
            except asyncio.CancelledError:
                seen.append("sender-cancelled")
                raise
        link.send_block = send_block

        resumed = None
        try:
            await pc.resume()
        except Exception as e:     # the resume may come back with the pause it ran into: the state is judged below
            resumed = e
        # ... never with a refusal: resumed the moment pause() came back, it once met "nothing to resume: the
        # printer is paused" (the job task had not armed the resume yet), and the old pause was judged below
        assert "nothing to resume" not in str(resumed), resumed
        await wait_state(pc, ("paused", "error", "idle"), 60)
        hook["handled"] = True
        for ev in held_back:                              # late, to a paused printer: it must change nothing
            relay(ev)
        # since the pause stops with deadlines (issue 20 d5), the held block may be queued in the link without an
        # error (the stop's own deadline pauses the job): where the sender did fail, the forced ordering must hold
        if "sender" in seen:
            assert seen[0] == order.split("_")[0], (order, seen)      # the ordering this run forced
        assert pc.state == "paused", pc.message
        assert r.store.get_job(job["id"])["state"] == "paused"
        # the reason names the driver that went quiet ("lost: no frame for ...", "is not answering", or the
        # pause's own deadline: "has sent no report for 0.5 s")
        assert "inkjet driver" in pc.message and any(w in pc.message for w in ("lost", "not answering", "no report")), \
            (pc.message, repr(resumed), seen)

        link.send_block = orig_send
        link._listeners[link._listeners.index(relay)] = ctl
        await asyncio.to_thread(r.sim.control, op="clear")
        t_end = asyncio.get_running_loop().time() + 30
        while not link.connected:
            assert asyncio.get_running_loop().time() < t_end, "the driver does not answer again after the mute"
            await asyncio.sleep(0.05)
        for _ in range(4):          # the operator resumes; a loaded machine may pause once more (underrun)
            await pc.resume()
            await wait_state(pc, ("idle", "error", "paused"), 120)
            if pc.state != "paused":
                break
        assert pc.state == "idle", pc.message
        assert r.store.get_job(job["id"])["state"] == "completed"
        assert_fired_exactly(r.sim, pc.info.first_line, pc.info.last_line, job_id=job["id"])
