"""The drive's poller and watchdog: a steady read of the status block (statusword, position, velocity), the
samples it gives (:class:`helixhost.motion.drive.DriveState`), and what it watches in them.

* ``poll_hz`` samples a second (re-read each poll: the controller slows it while idle, ``disabled_poll_hz``
  while the drive is neither enabled nor turning, since its comm watchdog is live only while enabled), no
  faster than the RS-485 line allows on ``rtu://`` (:func:`helixhost.motion.rtuline.fit_poll_hz`); a faster
  rate set while the poll sleeps starts at once (``wake_poll``).
* The link counts as lost after ``max_failed_polls`` failed polls in a row, or two in a row and no good
  answer for ``link_timeout_s`` (event ``link_lost``; one failed poll after a long gap is the host's stall); with ``auto_reconnect`` it is reopened every
  ``reconnect_interval_s``, and a drive still turning when it comes back is quick-stopped (``safety_stop``).
* Each sample is checked: a fault seen or cleared (``drive_fault``, ``fault_cleared``), and a position that
  moved between two polls by more than the velocity explains (``position_jump``).
* ``wait_for(predicate)`` / ``next_sample()`` wait on the samples.

:class:`PollerMixin` runs on :class:`helixhost.motion.drive.DriveClient` (its register access and events).
"""
from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
from dataclasses import dataclass
from typing import Callable

from .cia402 import CW_QUICK_STOP, OPERATION_ENABLED, SW_FAULT, cia402_state
from .errors import DriveCommError, DriveError, DriveStateError, ModbusExceptionError
from .rtuline import fit_poll_hz

log = logging.getLogger("helixhost.motion")


@dataclass(frozen=True)
class DriveState:
    """One poll sample. ``t_host`` is ``time.monotonic()`` when the answer arrived (decoded); ``t_sent``
    when the request was about to go out (before the first block's request; 0.0: unknown). The drive
    sampled its position between the two, so ``now - t_sent`` bounds the reading's age from above and
    ``now - t_host`` from below (a busy event loop or a multi-block read puts them apart)."""
    turns: float
    velocity_rps: float
    statusword: int
    state: str
    fault: bool
    t_host: float
    position_counts: int = 0
    connected: bool = True
    t_sent: float = 0.0

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


class PollerMixin:
    """The poll loop and watchdog of :class:`helixhost.motion.drive.DriveClient` (see the module docstring)."""

    def _fit_poll(self) -> None:
        """rtu: does ``poll_hz`` fit the line at its baud rate (:func:`rtuline.fit_poll_hz`)? If not, say so
        (log + ``status()["poll_fit"]``) and poll at the rate that fits (``poll_hz`` itself is left as set)."""
        if self.kind != "rtu":
            return
        hz, b, msg = fit_poll_hz(self.poll_hz, self._status_blocks, self._opts, self.url)
        self._poll_cap = None if msg is None else hz
        self.poll_fit = {"requested_hz": self.poll_hz, "polling_hz": hz, "line_max_hz": round(b["max_hz"], 1),
                         "fits_hz": round(b["fits_hz"], 1), "requests_per_poll": b["requests"],
                         "poll_ms": round(b["seconds"] * 1e3, 2), "clamped": msg is not None, "message": msg}
        if msg is not None:
            log.warning(msg)

    _poll_cap: float | None = None

    def _poll_period(self) -> float:
        """Seconds between polls: ``poll_hz`` (re-read each poll), no faster than the line allows on rtu."""
        hz = self.poll_hz
        st, slow = self.state, self.disabled_poll_hz
        if slow and hz and st is not None and st.connected and st.state != OPERATION_ENABLED \
                and abs(st.velocity_rps) <= self.map.standstill_rps:
            hz = min(hz, slow)
        if self._poll_cap is not None and (not hz or hz > self._poll_cap):
            hz = self._poll_cap
        return 1.0 / hz if hz else 0.0

    async def read_status(self) -> DriveState:
        """One read of the status block (statusword, position, velocity) -> DriveState."""
        vals: dict[str, int] = {}
        t_sent = time.monotonic()        # the position is sampled no earlier than this
        for table, addr, count, regs in self._status_blocks:
            words = await self._raw_read(table, addr, count, regs, retries=0)
            for r in regs:
                o = r.address - addr
                vals[r.name] = self.map.decode(r, words[o:o + r.words])
        t = time.monotonic()
        sw = vals["statusword"]
        return DriveState(turns=vals["position_actual"] * self.map.position_factor,
                          velocity_rps=vals["velocity_actual"] * self.map.velocity_factor,
                          statusword=sw, state=cia402_state(sw), fault=bool(sw & SW_FAULT), t_host=t,
                          position_counts=vals["position_actual"], connected=True, t_sent=t_sent)

    async def _poll_once(self) -> DriveState:
        st = await self.read_status()
        prev = self.state
        self.state = st
        self.polls += 1
        self._consecutive_fail = 0
        self._last_good = st.t_host
        async with self._sample_cond:
            self._sample_cond.notify_all()
        await self._check_sample(prev, st)
        return st

    async def _check_sample(self, prev: DriveState | None, st: DriveState) -> None:
        if st.fault and not self._fault_seen:
            self._fault_seen = True
            code = None
            if "error_code" in self.map.registers:
                try:
                    code = await self._read_reg("error_code")
                except DriveError:
                    pass
            txt = f" error code 0x{code:04X}" if code is not None else ""
            self._emit("drive_fault", f"the drive reports a fault ({st.state}, statusword 0x{st.statusword:04X}"
                       f"{txt}); the print must stop; fix the cause, then fault_reset()",
                       statusword=st.statusword, error_code=code, state=st.state)
        elif not st.fault and self._fault_seen:
            self._fault_seen = False
            self._emit("fault_cleared", f"the drive left fault (now {st.state})", state=st.state)
        if self.jump_tolerance_turns is not None and self._expect_jump_until < time.monotonic():
            dev = self.unexplained_turns(prev, st)
            if dev:
                dt = (st.t_host - prev.t_host) * self.time_scale
                self._emit("position_jump", f"the drive's position jumped by {dev:+.4f} turns between two polls "
                           f"({dt * 1e3:.1f} ms apart) beyond what its velocity explains; encoder glitch?",
                           jump_turns=dev)

    def unexplained_turns(self, prev: DriveState | None, st: DriveState | None) -> float:
        """How far the position moved from ``prev`` to ``st`` beyond what the two samples' velocities explain
        (turns; 0.0 when they explain it, or either sample cannot say: missing, disconnected, faulted), with
        ``time_scale`` the drive's seconds per wall second as set (the ``position_jump`` event)."""
        if prev is None or st is None or not prev.connected or prev.fault or st.fault:
            return 0.0
        dt = (st.t_host - prev.t_host) * self.time_scale        # in the drive's seconds
        expect = 0.5 * (prev.velocity_rps + st.velocity_rps) * dt
        dev = (st.turns - prev.turns) - expect
        # what ramps and answer-time jitter can explain: the host stamps a sample when its last
        # register arrives, so a busy host or link shifts it by tens of ms (50 ms allowed at the
        # higher of the two speeds)
        tol = self.jump_tolerance_turns if self.jump_tolerance_turns is not None else 0.05
        allowed = (tol + self.map.max_accel_rps2 * dt * dt
                   + 0.05 * self.time_scale * max(abs(prev.velocity_rps), abs(st.velocity_rps)))
        return dev if abs(dev) > allowed else 0.0

    _expect_jump_until = 0.0

    async def _poll_loop(self) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.poll_hz if self.poll_hz else 0.0
        nxt = loop.time()
        while not self._closing:
            if self.connected:
                try:
                    await self._poll_once()
                except ModbusExceptionError as e:
                    self._poll_failed(str(e))
                except DriveCommError as e:
                    self._poll_failed(str(e))
            period = self._poll_period()     # poll_hz may change (slower while idle); the line's cap on rtu
            if period:
                nxt += period
                now = loop.time()
                if nxt < now:
                    nxt = now
                if await self._poll_sleep(nxt - now):
                    nxt = loop.time()        # woken: a faster poll starts now, not after the idle period
            else:
                await asyncio.sleep(0)

    _poll_waiter: asyncio.Future | None = None

    async def _poll_sleep(self, delay: float) -> bool:
        """Sleep until the next poll (as ``asyncio.sleep``); True when :meth:`wake_poll` cut it short."""
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        h = loop.call_later(delay, lambda: fut.done() or fut.set_result(False))
        self._poll_waiter = fut
        try:
            return await fut
        finally:
            h.cancel()
            self._poll_waiter = None

    def wake_poll(self) -> None:
        """Poll now (``poll_hz`` was raised: a job starts while the idle poll sleeps up to a second)."""
        w = self._poll_waiter
        if w is not None and not w.done():
            w.set_result(True)

    def silence_note(self, min_s: float = 0.3) -> str:
        """'' while the drive answers; else what its silence looks like (for a pause whose own reason, e.g. an
        underrun, may be the drive's doing: the host cannot see the arm while the drive says nothing)."""
        silent = time.monotonic() - self._last_good
        if self._consecutive_fail == 0 and silent < min_s:
            return ""
        rtu = self._rtu_note()
        return (f"; the drive at {self.url} had not answered for {silent:.2f} s ({self._consecutive_fail} failed "
                f"polls in a row{rtu}): check the drive's link")

    def _poll_failed(self, why: str) -> None:
        self.failed_polls += 1
        self._consecutive_fail += 1
        silent = time.monotonic() - self._last_good
        # the silence alone counts from the second failed poll in a row: one failed poll after a long gap is the
        # host's own stall (a busy event loop sent the request late, or read its answer late: pymodbus' "received
        # pdu without a corresponding request"), and the next poll is its retry. A drive that went quiet fails the
        # next poll too, and is called lost then (at 50 Hz and 0.5 s timeouts as soon as before: ~1.04 s)
        timed_out = silent > self.link_timeout_s and self._consecutive_fail >= 2
        if self.connected and (self._consecutive_fail >= self.max_failed_polls or timed_out):
            self.connected = False
            s = self.state
            if s is not None:
                self.state = dataclasses.replace(s, connected=False)
            rtu = self._rtu_note()
            self._emit("link_lost", f"lost the link to the drive at {self.url}: {self._consecutive_fail} failed "
                       f"polls, no good answer for {silent:.2f} s ({why}){rtu}; the print must stop; "
                       f"{'reconnecting' if self.auto_reconnect else 'call reconnect()'}",
                       last_state=s.state if s else None, moving=bool(s and abs(s.velocity_rps) > self.map.standstill_rps))
            if self._client is not None:
                self._client.close()
            if self.auto_reconnect and (self._reconnect_task is None or self._reconnect_task.done()):
                self._reconnect_task = asyncio.create_task(self._reconnect_loop(), name="drive-reconnect")

    async def _reconnect_loop(self) -> None:
        while not self._closing and not self.connected:
            try:
                await self.reconnect()
                return
            except DriveError as e:
                log.debug("drive reconnect failed: %s", e)
                await asyncio.sleep(self.reconnect_interval_s)

    async def _after_trip_safety(self, why: str) -> None:
        """The watchdog tripped while the link was down: quick-stop a drive that still moves (an enabled
        drive at standstill stays enabled, so a short drop does not end a paused machine's state)."""
        s = self.state
        if (self.safety_stop and s is not None and s.state == OPERATION_ENABLED
                and abs(s.velocity_rps) > self.map.standstill_rps):
            try:
                await self._write_raw("controlword", CW_QUICK_STOP)
                self._emit("quick_stop", f"quick stop sent to the drive because the {why} while it was enabled",
                           reason=why)
            except DriveError as e:
                log.error("quick stop after watchdog trip failed: %s", e)

    async def wait_for(self, predicate: Callable[[DriveState], bool], timeout: float, what: str) -> DriveState:
        """Wait for a poll sample satisfying ``predicate``; DriveError naming ``what`` and the last state on timeout."""
        deadline = time.monotonic() + timeout
        while True:
            s = self.state
            if s is not None and s.connected and predicate(s):
                return s
            left = deadline - time.monotonic()
            if left <= 0:
                raise DriveStateError(f"drive {self.url}: timed out after {timeout:.2f} s waiting for {what}; "
                                      f"last state: {s.state if s else 'none'}"
                                      f"{'' if s is None else f', velocity {s.velocity_rps:.4f} rps'}"
                                      f"{'' if s is None or s.connected else ' (link lost)'}")
            async with self._sample_cond:
                try:
                    await asyncio.wait_for(self._sample_cond.wait(), timeout=min(left, 0.5))
                except asyncio.TimeoutError:
                    pass

    async def next_sample(self, timeout: float = 2.0) -> DriveState:
        """The next poll sample after now."""
        t0 = time.monotonic()
        return await self.wait_for(lambda s: s.t_host > t0, timeout, "the next poll sample")
