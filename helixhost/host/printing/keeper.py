"""Keeps the print controller connected to the machine while it is idle, by itself.

A daemon started before the machine is powered (the PC boots first) finds nobody listening; a machine
power-cycled while the daemon idles leaves it with a dead link and a driver that forgot it. Neither needs
the operator: :class:`ConnectionKeeper` retries the connection with a bounded exponential backoff
(:class:`Backoff`: 0.5 s doubling to 10 s), and once connected watches the link and the drive. When
either is lost while no job is in hand, it closes both and connects afresh (a new hello, a new Modbus
session), so the next job starts on a driver that knows us. Each step is said in the log and in the
controller's state and message (``disconnected``: "cannot connect ...; retrying in 4 s (attempt 3)",
then ``idle``: "connected to the machine after 3 attempts"), which the dashboard shows, and counted in
``status()["connection"]``.

A job in hand (printing, pausing, paused) is never touched here: its own stop and resume logic owns the
devices. An emergency stop is left alone too: it needs the operator's reset.
"""
from __future__ import annotations

import asyncio
import logging
import time
from ...aiotasks import stop_tasks

log = logging.getLogger("helixhost.printer")


class Backoff:
    """Delays ``first_s``, ``first_s * factor``, ... capped at ``max_s``; :meth:`reset` starts again."""

    def __init__(self, first_s: float = 0.5, max_s: float = 10.0, factor: float = 2.0):
        if not (0 < first_s <= max_s) or factor < 1:
            raise ValueError(f"backoff needs 0 < first_s <= max_s and factor >= 1, got {first_s}, {max_s}, {factor}")
        self.first_s, self.max_s, self.factor = float(first_s), float(max_s), float(factor)
        self._next = self.first_s

    def next(self) -> float:
        d = self._next
        self._next = min(self.max_s, self._next * self.factor)
        return d

    def reset(self) -> None:
        self._next = self.first_s


#: link / drive events that mean the machine is gone (or came back as a new device)
LINK_LOST_EVENTS = ("driver_lost", "port_error")
DRIVE_LOST_EVENTS = ("link_lost",)
#: controller states in which the keeper may (re)connect: no job in hand, no emergency stop
IDLE_STATES = ("disconnected", "idle", "error")


class ConnectionKeeper:
    """Connects ``ctl`` (a :class:`~.controller.PrintController`) and keeps it connected while idle.

    ``on_connected``: coroutine run after each successful connection (the controller's recovery of a
    print it left behind). ``status()`` -> {connected, attempts, reconnects, last_error, retry_in_s}."""

    CONNECT_TIMEOUT_S = 15.0

    def __init__(self, ctl, on_connected, first_s: float = 0.5, max_s: float = 10.0):
        self.ctl = ctl
        self.on_connected = on_connected
        self.backoff = Backoff(first_s, max_s)
        self.attempts = 0               # failed attempts since the last success
        self.connects = 0               # successful connections (the first one included)
        self.reconnects = 0             # connections after a loss seen while idle
        self.last_error: str | None = None
        self.retry_at: float | None = None
        self._lost = asyncio.Event()
        self._lost_why = ""
        self._task: asyncio.Task | None = None
        #: held while the devices are being connected or dropped: the keeper and the operator's reset()
        #: (which comes through connect_once) never open two links or two drive sessions at once
        self.lock = asyncio.Lock()
        self._heard: tuple = ()            # the (link, drive) pair our listeners are on
        self._stop_task: asyncio.Task | None = None    # the stop on connect (stop_if_moving), outside the lock

    # ---------------------------------------------------------------- public
    def start(self) -> None:
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._run(), name="machine-keeper")

    async def stop(self) -> None:
        t, self._task = self._task, None
        await stop_tasks(t, self._stop_task)

    def status(self) -> dict:
        ctl = self.ctl
        return {"connected": ctl.link is not None and ctl.drive is not None, "attempts": self.attempts,
                "connects": self.connects, "reconnects": self.reconnects, "last_error": self.last_error,
                "retry_in_s": None if self.retry_at is None else round(max(0.0, self.retry_at - time.monotonic()), 2)}

    async def connect_once(self) -> bool:
        """One attempt: connect both devices (closing a half-open pair first). True when connected.
        Under :attr:`lock`; when the other caller (the keeper or a reset) connected them meanwhile, True at once."""
        ctl = self.ctl
        async with self.lock:
            if self._connected():
                self._listen()
                return True
            try:
                await asyncio.wait_for(ctl._connect(), self.CONNECT_TIMEOUT_S)
            except asyncio.CancelledError:
                raise
            except Exception as e:
                await self._drop()
                self.attempts += 1
                self.last_error = f"{type(e).__name__}: {e}" if not str(e) else str(e)
                return False
            self._listen()
        # no print streaming: the arm must not turn. Outside the lock (it can take 5 s: a reset or the other
        # connector must not wait for it); a job waits for it instead (drive_settled)
        self._stop_on_connect()
        return True

    def _stop_on_connect(self) -> None:
        ctl = self.ctl
        if ctl.state in ("printing", "pausing", "starting") or not self._connected():
            return
        t = self._stop_task
        if t is not None and not t.done():
            return
        from .drivestop import stop_if_moving
        self._stop_task = asyncio.get_running_loop().create_task(stop_if_moving(ctl, "connected to the drive"),
                                                                 name="keeper-stop-on-connect")

    async def drive_settled(self, timeout_s: float = 7.0) -> str | None:
        """Before a job starts: the stop on connect (if one runs) has ended and the arm's standstill is not in
        doubt. None when the drive may move, else why not (for the operator: wait a moment, then start again)."""
        t = self._stop_task
        if t is not None and not t.done():
            try:
                await asyncio.wait_for(asyncio.shield(t), timeout_s)
            except asyncio.TimeoutError:
                return ("the drive was turning when the host connected and its standstill is not confirmed yet; "
                        "wait a moment, then start again")
            except asyncio.CancelledError:
                raise
            except Exception:
                pass
        guard = getattr(self.ctl, "stopguard", None)
        if guard is not None and guard.active:
            return f"the arm's standstill is not confirmed yet ({guard.why}); wait a moment, then start again"
        return None

    def _listen(self) -> None:
        ctl = self.ctl
        if self._heard == (ctl.link, ctl.drive):
            return
        self._heard = (ctl.link, ctl.drive)
        for dev, cb in ((ctl.link, self._on_link_event), (ctl.drive, self._on_drive_event)):
            try:
                dev.add_listener(cb)
            except Exception:
                log.exception("machine keeper: cannot listen to %s", dev)

    # ---------------------------------------------------------------- internals
    def _idle(self) -> bool:
        ctl = self.ctl
        return ctl.state in IDLE_STATES and (ctl._task is None or ctl._task.done())

    def _on_link_event(self, ev) -> None:
        kind = str(ev.get("type", "")) if isinstance(ev, dict) else str(ev)
        if kind in LINK_LOST_EVENTS:
            self._lose(str(ev.get("message", kind)) if isinstance(ev, dict) else kind)

    def _on_drive_event(self, ev) -> None:
        kind = str(ev.get("type", "")) if isinstance(ev, dict) else str(ev)
        if kind in DRIVE_LOST_EVENTS:
            self._lose(str(ev.get("message", kind)) if isinstance(ev, dict) else kind)

    def _lose(self, why: str) -> None:
        if not self._lost.is_set():
            self._lost_why = why
            self._lost.set()

    async def _drop(self) -> None:
        """Close both devices (the listeners go with them). They leave the controller first, before any await:
        closing takes a while (a ``socket://`` port's close sleeps 0.3 s, on a worker thread), and a job started
        meanwhile must find the controller not connected, not begin on a link being closed (its frames were
        never sent, and its paused task kept this keeper from ever reconnecting)."""
        ctl = self.ctl
        devs, ctl.link, ctl.drive = (ctl.link, ctl.drive), None, None
        for dev in devs:
            if dev is not None:
                try:
                    await asyncio.wait_for(dev.close(), 10)
                except Exception as e:
                    log.warning("machine keeper: closing %s failed: %s", type(dev).__name__, e)

    def _connected(self) -> bool:
        return self.ctl.link is not None and self.ctl.drive is not None

    async def _run(self) -> None:
        ctl = self.ctl
        lost_before = False
        while True:
            if not self._connected():
                if not self._idle():
                    await asyncio.sleep(0.5)        # a job or an e-stop owns the devices now
                    continue
                self._lost.clear()
                if self.attempts:
                    delay = self.backoff.next()
                    self.retry_at = time.monotonic() + delay
                    ctl._set_state("disconnected",
                                   f"cannot connect to the machine: {self.last_error}; retrying in {delay:g} s "
                                   f"(attempt {self.attempts}); check inkjet.url ({ctl.cfg.inkjet_url}), "
                                   f"drive.url ({ctl.cfg.drive_url}) and that the machine is powered")
                    await asyncio.sleep(delay)
                    if not self._idle():
                        continue
                if await self.connect_once():
                    self.connects += 1
                    self.reconnects += int(lost_before)
                    n, self.attempts, self.retry_at = self.attempts, 0, None
                    self.backoff.reset()
                    what = "reconnected to" if lost_before else "connected to"
                    msg = f"{what} the machine" + (f" after {n + 1} attempts" if n else "")
                    log.info("%s (inkjet %s, drive %s)", msg, ctl.cfg.inkjet_url, ctl.cfg.drive_url)
                    lost_before = False
                    ctl._set_state("idle", msg)
                    try:
                        await self.on_connected()
                    except asyncio.CancelledError:
                        raise
                    except Exception:
                        log.exception("after connecting to the machine")
                continue
            await self._lost.wait()
            if not self._idle():
                # a job in hand handles its own interruption; look again once it is over
                while not self._idle():
                    await asyncio.sleep(0.5)
                if self._connected() and ctl.link.connected and ctl.drive.connected:
                    self._lost.clear()
                    continue
            why = self._lost_why
            log.warning("lost the machine while idle (%s): closing both links and reconnecting", why)
            ctl._set_state("disconnected", f"lost the machine while idle: {why}; reconnecting")   # not idle meanwhile
            async with self.lock:
                await self._drop()
            lost_before = True
