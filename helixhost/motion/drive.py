"""The lead-screw drive: a CiA 402 servo drive over Modbus TCP or RTU (pymodbus 3.16).

One servo motor turns the lead screw; 1 turn of the lead screw = 1 arm revolution = one layer
pitch.  :class:`DriveClient` runs the CiA 402 state machine, profile velocity mode, zeroing to the
machine's z reference, a steady poll of position / velocity / statusword, and a watchdog that
reports a lost link or a drive fault (and quick-stops the drive where the link still works).

Everything that differs between drives (register addresses, register types, data types, word
order of 32-bit values, units and scaling, counts per revolution, gearbox, limits, how to zero) is
data: a drive map ``config/drives/<name>.yaml`` loaded by :meth:`DriveMap.load` (documented in
``firmware_protocol/DRIVES.md``).

    drive = DriveClient("tcp://127.0.0.1:5020", drive_map="generic-cia402", poll_hz=50)
    await drive.connect(); await drive.fault_reset(); await drive.enable(); await drive.zero(0.0)
    await drive.set_velocity(0.5)          # lead-screw turns per second
    ...; await drive.stop(); await drive.disable(); await drive.close()

Events (``add_listener(cb)``; ``cb(event: dict)``, plain function or coroutine function), each a
dict with ``type``, ``message`` and ``time`` (host monotonic seconds):
``link_lost``, ``reconnected``, ``drive_fault``, ``fault_cleared``, ``quick_stop``, ``position_jump``.
"""
from __future__ import annotations

import asyncio
import dataclasses
import inspect
import logging
import math
import os
import time
import urllib.parse
from dataclasses import dataclass
from typing import Any, Callable

from .cia402 import (CW_DISABLE_VOLTAGE, CW_ENABLE_OPERATION, CW_FAULT_RESET, CW_HOMING_START, CW_QUICK_STOP,
    CW_SHUTDOWN, CW_SWITCH_ON, FAULT_REACTION_ACTIVE, MODE_HOMING, MODE_PROFILE_VELOCITY, NOT_READY,
    OPERATION_ENABLED, QUICK_STOP_ACTIVE, READY_TO_SWITCH_ON, SWITCHED_ON, SWITCH_ON_DISABLED, SW_BIT12,
    SW_BIT13, SW_FAULT, SW_TARGET_REACHED, cia402_state)
from .errors import (DriveCommError, DriveError, DriveLimitError, DriveStateError, MODBUS_EXCEPTIONS,
    ModbusExceptionError)
from .maps import DriveMap, Register
from . import rtuline

log = logging.getLogger("helixhost.motion")   # the logger keeps its name: operators filter on it

# ----------------------------------------------------------------------------------------------
# The client
# ----------------------------------------------------------------------------------------------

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


def parse_url(url: str) -> tuple[str, dict]:
    """``tcp://host:port`` -> ("tcp", {host, port}); ``rtu://<pyserial url or device>?baudrate=..`` -> ("rtu", {...})."""
    if not isinstance(url, str) or "://" not in url:
        raise DriveError(f"drive url {url!r} is not tcp://HOST:PORT or rtu://DEVICE?baudrate=N "
                         f"(e.g. tcp://127.0.0.1:5020, rtu:///dev/ttyUSB1?baudrate=115200)")
    scheme, rest = url.split("://", 1)
    if scheme == "tcp":
        p = urllib.parse.urlsplit("tcp://" + rest)
        if not p.hostname:
            raise DriveError(f"drive url {url!r}: no host; use tcp://HOST:PORT")
        try:
            port = p.port or 502
        except ValueError:
            raise DriveError(f"drive url {url!r}: bad port; use tcp://HOST:PORT with 1..65535") from None
        return "tcp", {"host": p.hostname, "port": port}
    if scheme == "rtu":
        dev, _, query = rest.partition("?")
        q = urllib.parse.parse_qs(query)
        opts = {"port": dev}
        for key, conv in (("baudrate", int), ("bytesize", int), ("parity", str), ("stopbits", int)):
            if key in q:
                try:
                    opts[key] = conv(q.pop(key)[0])
                except ValueError:
                    raise DriveError(f"drive url {url!r}: {key} must be a number") from None
        if q:
            raise DriveError(f"drive url {url!r}: unknown option(s) {', '.join(q)}; "
                             f"known: baudrate, bytesize, parity, stopbits")
        if not dev:
            raise DriveError(f"drive url {url!r}: no serial device; use rtu:///dev/ttyUSB1?baudrate=115200")
        return "rtu", opts
    raise DriveError(f"drive url {url!r}: scheme {scheme!r} not supported; use tcp:// or rtu://")


class DriveClient:
    """Asyncio client for one CiA 402 drive (see the module docstring).

    ``poll_hz`` samples per second of the status block (0 = as fast as the drive answers);
    ``timeout_s`` per request; the link counts as lost after ``max_failed_polls`` failed polls in a
    row or no good answer for ``link_timeout_s``; ``auto_reconnect`` re-opens a lost link every
    ``reconnect_interval_s`` and reports it; ``safety_stop`` quick-stops a moving, enabled drive when
    the watchdog trips and the link (still, or again) works; ``jump_tolerance_turns`` (None = off)
    reports a ``position_jump`` when the position moves between two polls by more than the
    velocity explains; ``time_scale`` is the drive's seconds per wall second (1 for a real drive,
    ``--time-scale`` of helixhost-sim), used only by that check. On ``rtu://``: a request without a good
    answer is settled (:mod:`.rtuline`) and a command sent again up to ``rtu_retries`` times; the status
    poll is not (the next poll is its retry, and ``max_failed_polls`` in a row is the stated threshold).
    """

    def __init__(self, url: str, drive_map: "str | os.PathLike | DriveMap" = "generic-cia402",
                 device_id: int = 1, poll_hz: float = 50, *, timeout_s: float = 0.5,
                 max_failed_polls: int = 3, link_timeout_s: float | None = None,
                 state_timeout_s: float = 2.0, auto_reconnect: bool = True,
                 reconnect_interval_s: float = 0.25, safety_stop: bool = True,
                 jump_tolerance_turns: float | None = 0.05, time_scale: float = 1.0, rtu_retries: int = 2,
                 rtu_settle_s: float | None = None):
        self.url = url
        self.kind, self._opts = parse_url(url)
        self.map = DriveMap.load(drive_map)
        if not (isinstance(device_id, int) and 0 <= device_id <= 247):
            raise DriveError(f"device_id must be 0..247 (Modbus unit id), got {device_id!r}")
        if not (poll_hz == 0 or 0.1 <= poll_hz <= 10_000):
            raise DriveError(f"poll_hz must be 0 (as fast as possible) or 0.1..10000, got {poll_hz!r}")
        self.device_id = device_id
        self.poll_hz = float(poll_hz)
        # polls per second while the drive is neither operation-enabled nor turning (None: poll_hz always); the
        # controller sets it while idle: the comm watchdog is live only while enabled, a disabled drive cannot turn
        self.disabled_poll_hz: float | None = None
        self.timeout_s = float(timeout_s)
        self.max_failed_polls = int(max_failed_polls)
        period = 1.0 / poll_hz if poll_hz else 0.0
        self.link_timeout_s = float(link_timeout_s) if link_timeout_s else max(1.0, 5 * period, 2 * timeout_s)
        self.state_timeout_s = float(state_timeout_s)
        self.auto_reconnect = auto_reconnect
        self.reconnect_interval_s = float(reconnect_interval_s)
        self.safety_stop = safety_stop
        self.jump_tolerance_turns = jump_tolerance_turns
        if not time_scale > 0:
            raise DriveError(f"time_scale must be > 0 (1 for a real drive), got {time_scale!r}")
        self.time_scale = float(time_scale)
        self.state: DriveState | None = None
        self.connected = False
        self.polls = 0
        self.failed_polls = 0
        self.reconnects = 0
        self._client = None
        self._listeners: list[Callable] = []
        self._poll_task: asyncio.Task | None = None
        self._reconnect_task: asyncio.Task | None = None
        self._sample_cond: asyncio.Condition | None = None
        self._consecutive_fail = 0
        self._last_good = time.monotonic()
        self._closing = False
        self._fault_seen = False
        self._mode: int | None = None
        self._status_blocks = self.map.blocks(["statusword", "position_actual", "velocity_actual"])
        self._rtu_dirty = False            # rtu: a request failed (or the port reopened): settle before the next
        self.rtu_settles = 0
        self.rtu_retry_limit = int(rtu_retries)   # rtu: a command/read without a good answer is sent again this often
        self.rtu_retries = 0                      # ... and was, so many times
        # quiet time after a failed request: long enough for a late reply, short against the drive's comm
        # watchdog (typically 1 s: a response timeout + the settle + the next request must stay inside it)
        self.rtu_settle_s = float(rtu_settle_s) if rtu_settle_s is not None else min(self.timeout_s, 0.1)
        self._settle_task: asyncio.Future | None = None
        self.poll_fit: dict | None = None  # rtu: the status poll's line budget (rtuline.fit_poll_hz)

    # -- events -------------------------------------------------------------------
    def add_listener(self, cb: Callable[[dict], Any]) -> None:
        self._listeners.append(cb)

    def remove_listener(self, cb) -> None:
        if cb in self._listeners:
            self._listeners.remove(cb)

    def _emit(self, type_: str, message: str, **kw) -> dict:
        ev = {"type": type_, "message": message, "time": time.monotonic(), "url": self.url, **kw}
        (log.warning if type_ in ("link_lost", "drive_fault", "quick_stop", "position_jump") else log.info)(
            "drive %s: %s", type_, message)
        for cb in list(self._listeners):
            try:
                r = cb(ev)
                if inspect.isawaitable(r):
                    asyncio.ensure_future(r)
            except Exception:  # a listener's bug must not stop the watchdog
                log.exception("drive event listener failed")
        return ev

    # -- link ---------------------------------------------------------------------
    def _make_client(self):
        from pymodbus.client import AsyncModbusSerialClient, AsyncModbusTcpClient
        if self.kind == "tcp":
            return AsyncModbusTcpClient(self._opts["host"], port=self._opts["port"], timeout=self.timeout_s,
                                        retries=0, reconnect_delay=0, reconnect_delay_max=0)
        o = dict(self._opts)
        return AsyncModbusSerialClient(o.pop("port"), timeout=self.timeout_s, retries=0, reconnect_delay=0,
                                       reconnect_delay_max=0, **o)

    async def _open(self) -> None:
        if self._client is not None:
            self._client.close()
        self._client = self._make_client()
        try:
            ok = await asyncio.wait_for(self._client.connect(), timeout=max(1.0, 2 * self.timeout_s))
        except (asyncio.TimeoutError, OSError):
            ok = False
        if not ok:
            self._client.close()
            raise DriveCommError(f"cannot connect to the drive at {self.url}: nothing answers; check the address, "
                                 f"the cable and that the drive (or helixhost-sim) is running")
        # a real exchange proves the drive (not just a gateway or a socket) is there
        sw = await self._read_reg("statusword")
        self._fault_seen = bool(sw & SW_FAULT)

    async def connect(self) -> None:
        """Open the link, check the drive answers, and start the poll and watchdog."""
        self._closing = False
        if self._sample_cond is None:
            self._sample_cond = asyncio.Condition()
        await self._open()
        self.connected = True
        self._last_good = time.monotonic()
        self._consecutive_fail = 0
        self._fit_poll()
        await self._poll_once()
        if self._poll_task is None or self._poll_task.done():
            self._poll_task = asyncio.create_task(self._poll_loop(), name="drive-poll")

    def _fit_poll(self) -> None:
        """rtu: does ``poll_hz`` fit the line at its baud rate (:func:`rtuline.fit_poll_hz`)? If not, say so
        (log + ``status()["poll_fit"]``) and poll at the rate that fits (``poll_hz`` itself is left as set)."""
        if self.kind != "rtu":
            return
        hz, b, msg = rtuline.fit_poll_hz(self.poll_hz, self._status_blocks, self._opts, self.url)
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

    async def reconnect(self) -> None:
        """Re-open a dropped link now and report it (``reconnected`` event)."""
        self._rtu_dirty = self.kind == "rtu"       # a reply to a request before the drop may still come
        await self._open()
        was = self.connected
        self.connected = True
        self._consecutive_fail = 0
        self._last_good = time.monotonic()
        self.reconnects += 1
        await self._poll_once()
        if not was:
            self._emit("reconnected", f"link to the drive at {self.url} is back (state {self.state.state})",
                       state=self.state.state)
        await self._after_trip_safety("link was lost")

    async def close(self) -> None:
        """Stop the poll and close the link (the drive keeps its state; its comm watchdog may trip)."""
        self._closing = True
        for t in (self._poll_task, self._reconnect_task):
            if t is not None and not t.done():
                t.cancel()
                try:
                    await t
                except (asyncio.CancelledError, Exception):
                    pass
        self._poll_task = self._reconnect_task = None
        if self._client is not None:
            self._client.close()
            self._client = None
        self.connected = False

    async def __aenter__(self):
        await self.connect()
        return self

    async def __aexit__(self, *exc):
        await self.close()

    # -- register access ----------------------------------------------------------------
    def _exc_error(self, op: str, regs: list[Register], code: int) -> ModbusExceptionError:
        name, meaning = MODBUS_EXCEPTIONS.get(code, ("unknown exception", "not a standard Modbus exception"))
        r = regs[0]
        what = " / ".join(x.describe() for x in regs)
        if code == 0x02:
            meaning = (f"the drive has no register 0x{r.object_index:04X} at address {r.address}"
                       f" ({r.table})")
        msg = (f"drive {self.url} (device {self.device_id}) {op} {what}: exception 0x{code:02X} {name}: "
               f"{meaning}; check {self.map.source}")
        return ModbusExceptionError(msg, code, r.name)

    async def _exchange(self, make, what: str, retries: int | None = None):
        """One request (``make()`` -> its coroutine), settled first on rtu; on rtu a request without a good
        answer is sent again up to ``retries`` times (default ``rtu_retries``; the status poll passes 0: the
        next poll is its retry), each counted in ``status()["rtu_retries"]``."""
        from pymodbus.exceptions import ModbusException
        n = (self.rtu_retry_limit if retries is None else int(retries)) if self.kind == "rtu" else 0
        for attempt in range(n + 1):
            await self._rtu_settle()
            try:
                return await asyncio.wait_for(make(), timeout=self.timeout_s + 0.5)
            except (ModbusException, asyncio.TimeoutError, OSError, AttributeError) as e:
                self._rtu_dirty = self.kind == "rtu"
                if attempt < n and self._client is not None:
                    self.rtu_retries += 1
                    continue
                how = (f" ({attempt + 1} attempt{'s' if attempt else ''}; on RTU: no reply, or a reply with a bad "
                       f"CRC that was dropped)") if self.kind == "rtu" else ""
                raise DriveCommError(f"drive {self.url}: no answer {what}{how}: {type(e).__name__}: {e}") from None

    async def _raw_read(self, table: str, address: int, count: int, regs: list[Register],
                        retries: int | None = None) -> list[int]:
        c = self._client
        if c is None:
            raise DriveCommError(f"drive {self.url}: not connected; call connect()")
        fn = c.read_holding_registers if table == "holding" else c.read_input_registers
        rr = await self._exchange(lambda: fn(address, count=count, device_id=self.device_id),
                                  f"reading {regs[0].describe()}", retries)
        if rr.isError():
            raise self._exc_error("reading", regs, getattr(rr, "exception_code", 0))
        if len(rr.registers) != count:
            self._rtu_dirty = self.kind == "rtu"       # an answer to another request: the line is out of step
            raise DriveCommError(f"drive {self.url}: asked for {count} registers at {address}, got "
                                 f"{len(rr.registers)}")
        return list(rr.registers)

    async def _read_reg(self, name: str) -> int:
        r = self.map.registers[name]
        words = await self._raw_read(r.table, r.address, r.words, [r])
        return self.map.decode(r, words)

    async def read(self, name: str) -> float:
        """Read one mapped register in physical units (turns, turns/s, turns/s^2, or raw)."""
        if name not in self.map.registers:
            raise DriveError(f"drive map {self.map.name} has no register {name!r}; it has "
                             f"{', '.join(self.map.registers)}")
        return self.map.from_raw(name, await self._read_reg(name))

    async def _write_raw(self, name: str, raw: int) -> None:
        r = self.map.registers.get(name)
        if r is None:
            raise DriveError(f"drive map {self.map.name} ({self.map.source}) has no register {name!r}")
        c = self._client
        if c is None:
            raise DriveCommError(f"drive {self.url}: not connected; call connect()")
        words = self.map.encode(r, raw)

        def make():
            if len(words) == 1:
                return c.write_register(r.address, words[0], device_id=self.device_id)
            return c.write_registers(r.address, words, device_id=self.device_id)
        rr = await self._exchange(make, f"writing {raw} to {r.describe()}")
        if rr.isError():
            raise self._exc_error(f"writing {raw} to", [r], getattr(rr, "exception_code", 0))

    async def _rtu_settle(self) -> None:
        """rtu, after a failed request or a reopen: let a late reply come unasked, flush (:func:`rtuline.settle`)."""
        t = self._settle_task
        if (t is None or t.done()) and self._rtu_dirty and self._client is not None:
            self._rtu_dirty = False
            self.rtu_settles += 1
            t = self._settle_task = asyncio.ensure_future(rtuline.settle(self._client, self.rtu_settle_s))
        if t is not None and not t.done():
            await asyncio.shield(t)      # every request waits for it: none may go out while the line settles

    async def write(self, name: str, value: float) -> None:
        """Write one mapped register from physical units (turns, turns/s, turns/s^2, or raw)."""
        await self._write_raw(name, self.map.to_raw(name, value))

    # -- polling and watchdog -------------------------------------------------------------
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
        if (self.jump_tolerance_turns is not None and prev is not None and prev.connected
                and not prev.fault and not st.fault):
            dt = (st.t_host - prev.t_host) * self.time_scale        # in the drive's seconds
            expect = 0.5 * (prev.velocity_rps + st.velocity_rps) * dt
            dev = (st.turns - prev.turns) - expect
            # what ramps and answer-time jitter can explain: the host stamps a sample when its last
            # register arrives, so a busy host or link shifts it by tens of ms (50 ms allowed at the
            # higher of the two speeds)
            allowed = (self.jump_tolerance_turns + self.map.max_accel_rps2 * dt * dt
                       + 0.05 * self.time_scale * max(abs(prev.velocity_rps), abs(st.velocity_rps)))
            if abs(dev) > allowed and self._expect_jump_until < time.monotonic():
                self._emit("position_jump", f"the drive's position jumped by {dev:+.4f} turns between two polls "
                           f"({dt * 1e3:.1f} ms apart) beyond what its velocity explains; encoder glitch?",
                           jump_turns=dev)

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
        rtu = (f"; RTU line: {self.failed_polls} failed polls, {self.rtu_retries} commands retried, "
               f"{self.rtu_settles} settles since connect") if self.kind == "rtu" else ""
        return (f"; the drive at {self.url} had not answered for {silent:.2f} s ({self._consecutive_fail} failed "
                f"polls in a row{rtu}): check the drive's link")

    def _poll_failed(self, why: str) -> None:
        self.failed_polls += 1
        self._consecutive_fail += 1
        silent = time.monotonic() - self._last_good
        if self.connected and (self._consecutive_fail >= self.max_failed_polls or silent > self.link_timeout_s):
            self.connected = False
            s = self.state
            if s is not None:
                self.state = dataclasses.replace(s, connected=False)
            rtu = (f"; RTU line: {self.failed_polls} failed polls, {self.rtu_retries} commands retried, "
                   f"{self.rtu_settles} settles since connect") if self.kind == "rtu" else ""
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

    # -- CiA 402 commands -------------------------------------------------------------------
    def _need_link(self):
        if not self.connected or self._client is None:
            raise DriveCommError(f"drive {self.url}: the link is down; wait for the reconnect or call reconnect()")

    async def _state_now(self) -> tuple[int, str]:
        sw = await self._read_reg("statusword")
        return sw, cia402_state(sw)

    async def _step(self, cw: int, cw_name: str, want: str, timeout: float | None = None) -> int:
        await self._write_raw("controlword", cw)
        deadline = time.monotonic() + (timeout or self.state_timeout_s)
        while True:
            sw, st = await self._state_now()
            if st == want:
                return sw
            if time.monotonic() > deadline:
                raise DriveStateError(
                    f"drive {self.url}: after controlword 0x{cw:02X} ({cw_name}) the drive is stuck in "
                    f"'{st}' (statusword 0x{sw:04X}) for {timeout or self.state_timeout_s:.1f} s; expected '{want}'"
                    + ("; it is in fault: call fault_reset()" if sw & SW_FAULT else ""))
            await asyncio.sleep(0.005)

    async def enable(self) -> None:
        """CiA 402 power-up: shutdown 0x06 -> switch on 0x07 -> enable operation 0x0F, each step checked."""
        self._need_link()
        sw, st = await self._state_now()
        if st == OPERATION_ENABLED:
            return
        if sw & SW_FAULT:
            code = await self._read_reg("error_code") if "error_code" in self.map.registers else None
            raise DriveStateError(f"drive {self.url} is in '{st}' (statusword 0x{sw:04X}"
                                  f"{'' if code is None else f', error code 0x{code:04X}'}); "
                                  f"fix the cause and call fault_reset() before enable()")
        # start at standstill in profile velocity mode with the default ramps
        await self._write_raw("target_velocity", 0)
        await self._set_ramps(self.map.default_accel_rps2, self.map.default_accel_rps2)
        await self.write("quick_stop_deceleration", self.map.quick_stop_decel_rps2)
        await self._set_mode(MODE_PROFILE_VELOCITY)
        if st == QUICK_STOP_ACTIVE:
            await self._step(CW_DISABLE_VOLTAGE, "disable voltage", SWITCH_ON_DISABLED)
            st = SWITCH_ON_DISABLED
        if st in (SWITCH_ON_DISABLED, NOT_READY):
            await self._step(CW_SHUTDOWN, "shutdown", READY_TO_SWITCH_ON)
            st = READY_TO_SWITCH_ON
        if st == READY_TO_SWITCH_ON:
            await self._step(CW_SWITCH_ON, "switch on", SWITCHED_ON)
            st = SWITCHED_ON
        if st == SWITCHED_ON:
            await self._step(CW_ENABLE_OPERATION, "enable operation", OPERATION_ENABLED)
            await self._poll_once()
            return
        raise DriveStateError(f"drive {self.url}: cannot enable from state '{st}' (statusword 0x{sw:04X})")

    async def fault_reset(self) -> None:
        """Clear a drive fault: controlword bit 7 from 0 to 1 (no-op if there is no fault)."""
        self._need_link()
        sw, st = await self._state_now()
        if not sw & SW_FAULT:
            return
        deadline = time.monotonic() + self.state_timeout_s
        while st == FAULT_REACTION_ACTIVE and time.monotonic() < deadline:   # still braking: wait for it
            await asyncio.sleep(0.01)
            sw, st = await self._state_now()
        next_edge = 0.0
        while True:
            if time.monotonic() >= next_edge:      # a fresh 0 -> 1 edge (a drive may miss one mid-reaction)
                await self._write_raw("controlword", 0x00)
                await self._write_raw("controlword", CW_FAULT_RESET)
                next_edge = time.monotonic() + 0.25
            sw, st = await self._state_now()
            if not sw & SW_FAULT:
                await self._write_raw("controlword", 0x00)
                await self._poll_once()
                return
            if time.monotonic() > deadline:
                code = await self._read_reg("error_code") if "error_code" in self.map.registers else None
                raise DriveStateError(f"drive {self.url}: the fault persists after fault reset (state '{st}', "
                                      f"statusword 0x{sw:04X}{'' if code is None else f', error code 0x{code:04X}'})"
                                      f"; its cause is still present: check the drive")
            await asyncio.sleep(0.01)

    async def quick_stop(self, wait: bool = True) -> None:
        """Quick stop (controlword 0x02): the drive stops on its quick-stop ramp (0x6085)."""
        self._need_link()
        await self._write_raw("controlword", CW_QUICK_STOP)
        self._emit("quick_stop", "quick stop commanded by the host", reason="host")
        if wait:
            v = abs(self.state.velocity_rps) if self.state else self.map.max_speed_rps
            await self._poll_once()
            await self.wait_for(lambda s: abs(s.velocity_rps) <= self.map.standstill_rps,
                                v / self.map.quick_stop_decel_rps2 + 1.0 + 4.0 / max(self.poll_hz, 1),
                                "standstill after quick stop")

    async def _set_mode(self, mode: int) -> None:
        if "modes_of_operation" in self.map.registers and self._mode != mode:
            await self._write_raw("modes_of_operation", mode)
            self._mode = mode

    async def _set_ramps(self, accel: float, decel: float) -> None:
        await self.write("profile_acceleration", accel)
        await self.write("profile_deceleration", decel)

    def _check_accel(self, a: float | None, what: str) -> float:
        if a is None:
            return self.map.default_accel_rps2
        if not (isinstance(a, (int, float)) and math.isfinite(a) and a > 0):
            raise DriveLimitError(f"{what} must be a positive number of turns/s^2, got {a!r}")
        if a > self.map.max_accel_rps2:
            raise DriveLimitError(f"{what} {a} turns/s^2 is beyond the drive map's limit "
                                  f"{self.map.max_accel_rps2} turns/s^2 ({self.map.source}: limits.max_accel_rps2)")
        return float(a)

    async def set_velocity(self, rps: float, accel_rps2: float | None = None, wait: bool = False) -> None:
        """Profile velocity (mode 3): ramp to ``rps`` lead-screw turns/s at ``accel_rps2`` (both ramps).

        Refuses speeds and accelerations beyond the map's limits (DriveLimitError). ``wait`` waits
        until the drive reports the speed (within 1 %)."""
        if not (isinstance(rps, (int, float)) and math.isfinite(rps)):
            raise DriveLimitError(f"velocity must be a finite number of turns/s, got {rps!r}")
        if abs(rps) > self.map.max_speed_rps:
            raise DriveLimitError(f"velocity {rps} turns/s is beyond the drive map's limit "
                                  f"{self.map.max_speed_rps} turns/s ({self.map.source}: limits.max_speed_rps)")
        a = self._check_accel(accel_rps2, "acceleration")
        self._need_link()
        sw, st = await self._state_now()
        if st != OPERATION_ENABLED:
            raise DriveStateError(f"drive {self.url} is in '{st}' (statusword 0x{sw:04X}), not 'operation enabled'; "
                                  f"call enable() first" + (" (and fault_reset(): it is in fault)" if sw & SW_FAULT else ""))
        await self._set_mode(MODE_PROFILE_VELOCITY)
        await self._set_ramps(a, a)
        await self.write("target_velocity", rps)
        if wait:
            v0 = self.state.velocity_rps if self.state else 0.0
            tol = max(abs(rps) * 0.01, self.map.standstill_rps)
            await self.wait_for(lambda s: abs(s.velocity_rps - rps) <= tol, abs(rps - v0) / a + 1.0,
                                f"velocity {rps} turns/s")

    async def stop(self, decel_rps2: float | None = None, timeout: float | None = None) -> DriveState:
        """Controlled stop: ramp to 0 at ``decel_rps2`` and wait for standstill."""
        d = self._check_accel(decel_rps2, "deceleration")
        self._need_link()
        sw, st = await self._state_now()
        if st == OPERATION_ENABLED:
            await self.write("profile_deceleration", d)
            await self._write_raw("target_velocity", 0)
        v = abs(self.state.velocity_rps) if self.state else self.map.max_speed_rps
        return await self.wait_for(lambda s: abs(s.velocity_rps) <= self.map.standstill_rps,
                                   timeout or (v / d * 1.2 + 1.0 + 4.0 / max(self.poll_hz, 1)), "standstill")

    async def disable(self) -> None:
        """Stop (controlled, if moving) and switch the power stage off (shutdown 0x06 -> 'ready to switch on')."""
        self._need_link()
        sw, st = await self._state_now()
        if st == OPERATION_ENABLED and self.state and abs(self.state.velocity_rps) > self.map.standstill_rps:
            await self.stop()
        if not (sw & SW_FAULT or st in (SWITCH_ON_DISABLED, READY_TO_SWITCH_ON, NOT_READY)):
            await self._step(CW_SHUTDOWN, "shutdown", READY_TO_SWITCH_ON)
        await self._poll_once()

    async def zero(self, turns: float = 0.0) -> None:
        """Set the machine's z reference: the current position becomes ``turns`` lead-screw turns.

        ``zero.method: homing`` (map): homing mode 6, method 35/37 (current position) with home
        offset ``turns``; needs 'operation enabled' and standstill.  ``preset``: writes the position
        preset register (the drive sets its actual position to it)."""
        self._need_link()
        if not (isinstance(turns, (int, float)) and math.isfinite(turns)):
            raise DriveError(f"zero(turns): turns must be a finite number, got {turns!r}")
        sw, st = await self._state_now()
        if self.state and abs(self.state.velocity_rps) > self.map.standstill_rps:
            raise DriveStateError(f"drive {self.url}: zeroing needs standstill; the screw turns at "
                                  f"{self.state.velocity_rps:.4f} turns/s: stop() first")
        self._expect_jump_until = time.monotonic() + 1.0
        if self.map.zero_method == "preset":
            await self.write("position_preset", turns)
        else:
            if st != OPERATION_ENABLED:
                raise DriveStateError(f"drive {self.url} is in '{st}': homing (zero) needs 'operation enabled'; "
                                      f"call enable() first")
            await self._write_raw("homing_method", self.map.homing_method)
            await self.write("home_offset", turns)
            await self._set_mode(MODE_HOMING)
            await self._write_raw("controlword", CW_ENABLE_OPERATION)
            await self._write_raw("controlword", CW_ENABLE_OPERATION | CW_HOMING_START)
            deadline = time.monotonic() + self.state_timeout_s
            while True:
                sw = await self._read_reg("statusword")
                if sw & SW_BIT13:
                    raise DriveStateError(f"drive {self.url}: homing error (statusword 0x{sw:04X}); "
                                          f"check homing method {self.map.homing_method} in {self.map.source}")
                if sw & SW_BIT12 and sw & SW_TARGET_REACHED:
                    break
                if time.monotonic() > deadline:
                    raise DriveStateError(f"drive {self.url}: homing did not complete in {self.state_timeout_s} s "
                                          f"(statusword 0x{sw:04X}, state '{cia402_state(sw)}')")
                await asyncio.sleep(0.005)
            await self._write_raw("controlword", CW_ENABLE_OPERATION)
            await self._write_raw("target_velocity", 0)
            await self._set_mode(MODE_PROFILE_VELOCITY)
        got = await self.read("position_actual")
        tol = 2 * self.map.position_factor + 1e-9
        if abs(got - turns) > tol + 0.001:
            raise DriveError(f"drive {self.url}: after zeroing the position reads {got:.6f} turns, expected {turns}")
        await self._poll_once()
        self._expect_jump_until = time.monotonic() + 0.2

    # -- geometry ------------------------------------------------------------------------
    def position(self, machine) -> tuple[int, int, float, float]:
        """Latest position as (revolution, line, angle_rad, z_mm) on ``machine`` (a helixhost.machine.Machine)."""
        if self.state is None:
            raise DriveError("no poll sample yet: call connect()")
        return machine.turns_to_position(self.state.turns)

    def status(self) -> dict:
        s = self.state
        return {"url": self.url, "map": self.map.name, "connected": self.connected,
                "state": s.state if s else None, "fault": s.fault if s else None,
                "turns": s.turns if s else None, "velocity_rps": s.velocity_rps if s else None,
                "statusword": s.statusword if s else None, "polls": self.polls,
                "failed_polls": self.failed_polls, "reconnects": self.reconnects,
                **({"rtu_settles": self.rtu_settles, "rtu_retries": self.rtu_retries, "poll_fit": self.poll_fit}
                   if self.kind == "rtu" else {})}
