"""The inkjet link's ticker: heartbeats, the tail-loss probe, the retransmission timer's tick and the
driver-lost check (PROTOCOL.md 3), apart from the session's messages and the window's bookkeeping.

* Heartbeat every ``heartbeat_s``; its header ack is our next sequence number, so a driver that has not
  seen every frame before it NAKs. With frames unacked it goes out ``PROBE_S`` after the last frame (a lost
  last frame of a burst is found in ~PROBE_S + RTT, not after an RTO).
* The retransmission timer (:meth:`helixhost.wire.reliable.SendWindow.check_timer`) is judged on the ticks:
  a tick that comes ``TICK_LATE_S`` late means this process did not run (CPU busy), and acks may be waiting
  unread in the port, so the timer is judged on the next tick, after they were taken.
* No frame from the driver for ``driver_timeout_s``: ``driver_lost`` (pending sends and ack waits raise
  :class:`helixhost.wire.errors.DriverLostError`).
* Idle (protocol 1.2, no job that can fire or resume, nothing unacked or waiting): the driver reports every
  ``IDLE_STATUS_S``, we heartbeat as often and call it lost after ``IDLE_LOST_S``; the ticker sleeps until
  the next heartbeat or lost check is due (~10 wake-ups a second instead of 100) and a frame to send wakes it.

:class:`KeepaliveMixin` runs on :class:`helixhost.wire.link.InkjetLink` (its ``window``, ``port``, ``_status``,
``info``, ``_last_rx``, ``_last_tx``, ``_last_status_t``, ``_connected``, ``_send_raw``, ``_emit``, ``_pump``).
"""
from __future__ import annotations

import asyncio
import time

from .. import wire as P
from .errors import DriverLostError


class KeepaliveMixin:
    """The ticker of :class:`helixhost.wire.link.InkjetLink` (see the module docstring)."""

    TICK_LATE_S = 0.05      # the 10 ms ticker ran this much later than due: the host itself was starved
    TICK_S = 0.01           # ticker period while frames are in flight or a job runs (slower when idle)
    PROBE_S = 0.02          # heartbeat this soon after the last frame while frames are unacked (tail-loss probe)

    def _init_ticker(self) -> None:
        self._tick_task = None
        self._tick_waiter: asyncio.Future | None = None
        self._tick_t = 0.0                 # when the ticker last ran
        self._tick_skipped = False

    def _start_ticker(self) -> None:
        self._tick_task = self._loop.create_task(self._ticker(), name="inkjet-link-tick")

    async def _stop_ticker(self) -> None:
        if self._tick_task is not None:
            self._tick_task.cancel()
            try:
                await self._tick_task
            except (asyncio.CancelledError, Exception):
                pass
            self._tick_task = None

    def _idle_slow(self) -> bool:
        """Protocol 1.2 idle STATUS period (PROTOCOL.md 3): the driver said 1.2 (our HELLO asked for it), its last
        report holds no job that can fire or resume, and nothing of ours is unacked or waiting. Then it reports
        every ``IDLE_STATUS_S``, we heartbeat as often and call it lost after ``IDLE_LOST_S``."""
        st, info = self._status, self.info
        return (st is not None and info is not None and st.state in P.IDLE_STATUS_STATES
                and (info.get("version_major"), info.get("version_minor", 0)) >= (1, 2)
                and not self.window.busy)

    def _periods(self) -> tuple[float, float]:
        """(heartbeat period, driver-lost timeout) now: the spec's 100 ms / 1 s, or the 1.2 idle ones."""
        if self._idle_slow():
            return max(self.heartbeat_s, P.IDLE_STATUS_S), max(self.driver_timeout_s, P.IDLE_LOST_S)
        return self.heartbeat_s, self.driver_timeout_s

    def _tick_delay(self, now: float) -> float:
        """How long the ticker may sleep: TICK_S while frames are unacked or waiting (RTO, tail-loss probe,
        credit) or the driver holds a running or stopped job; otherwise until the next heartbeat or the
        driver-lost check is due (idle: ~10 wake-ups a second instead of 100). A frame to send wakes it at once."""
        st = self._status
        if self.window.busy or (st is not None and st.state in (P.State.ACTIVE, P.State.STOPPED)):
            return self.TICK_S
        hb, lost = self._periods()
        due = self._last_tx + hb
        if self._connected:
            due = min(due, self._last_rx + lost)
        return min(hb, max(self.TICK_S, due - now + 0.001))

    async def _tick_sleep(self, delay: float) -> float:
        """Sleep ``delay`` s (cut short by :meth:`_wake_ticker`); returns when the tick was due."""
        t0 = time.monotonic()
        if delay <= self.TICK_S:
            await asyncio.sleep(delay)
            return t0 + delay
        fut = self._loop.create_future()
        h = self._loop.call_later(delay, lambda: fut.done() or fut.set_result(False))
        self._tick_waiter = fut
        try:
            early = await fut
        finally:
            h.cancel()
            self._tick_waiter = None
        return time.monotonic() if early else t0 + delay

    def _wake_ticker(self) -> None:
        w = self._tick_waiter
        if w is not None and not w.done():
            w.set_result(True)

    async def _ticker(self):
        while True:
            due = await self._tick_sleep(self._tick_delay(time.monotonic()))
            now = time.monotonic()
            # a tick that comes late means this process did not run (CPU busy): acks may be waiting unread in
            # the port, so the timer is judged on the next tick, after they were taken
            late = now - due > self.TICK_LATE_S - self.TICK_S and not self._tick_skipped
            self._tick_t, self._tick_skipped = now, late
            self._stats["ticks"] += 1
            if late:
                self._stats["late_ticks"] += 1
            hb, lost = self._periods()
            if now - self._last_tx >= (self.PROBE_S if self.window.unacked else hb):
                # header ack = our next sequence number: a driver that has not seen every frame before it
                # NAKs. With frames unacked it goes out PROBE_S after the last one (tail-loss probe: the last
                # frame of a burst lost is found in ~PROBE_S + RTT, not after an RTO)
                self._send_raw(P.encode(P.Heartbeat(host_ms=int(now * 1000) & 0xFFFFFFFF), ack=self.window.seq))
            if self.port.ok and not late:
                self.window.check_timer(now, self._last_status_t)
            if self._connected and now - self._last_rx > lost:
                self._connected = False
                msg = (f"inkjet driver at {self.url} lost: no frame for {now - self._last_rx:.1f} s: stop the "
                       f"machine; check its power and cable")
                exc = DriverLostError(msg)
                self.window.fail_pending(exc)
                self.window.fail_unacked(exc)
                self._emit({"type": "driver_lost", "message": msg})
            if self.window.pending:
                self._pump()
