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

By concern: the link and register access here (open, reconnect, close, read/write a mapped register);
the poller and watchdog in :mod:`.poller` (``DriveState`` samples, ``link_lost``, ``wait_for``); the CiA 402
command sequencer in :mod:`.sequencer` (``enable``, ``fault_reset``, ``set_velocity``, ``stop``, ``zero``...);
the request path over an RS-485 line in :mod:`.rtuline` (settle after a timeout, command retries, the poll's
line budget).

Events (``add_listener(cb)``; ``cb(event: dict)``, plain function or coroutine function), each a
dict with ``type``, ``message`` and ``time`` (host monotonic seconds):
``link_lost``, ``reconnected``, ``drive_fault``, ``fault_cleared``, ``quick_stop``, ``position_jump``.
"""
from __future__ import annotations

import asyncio
import importlib
import inspect
import logging
import os
import time
import urllib.parse
from typing import Any, Callable

from .cia402 import SW_FAULT
from .errors import DriveCommError, DriveError, MODBUS_EXCEPTIONS, ModbusExceptionError
from .maps import DriveMap, Register
from .poller import DriveState, PollerMixin  # noqa: F401  (DriveState: its old home, kept)
from .rtuline import RtuLineMixin
from .sequencer import SequencerMixin

log = logging.getLogger("helixhost.motion")   # the logger keeps its name: operators filter on it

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


class DriveClient(PollerMixin, SequencerMixin, RtuLineMixin):
    """Asyncio client for one CiA 402 drive (see the module docstring).

    ``poll_hz`` samples per second of the status block (0 = as fast as the drive answers);
    ``timeout_s`` per request; the link counts as lost after ``max_failed_polls`` failed polls in a
    row, or two in a row and no good answer for ``link_timeout_s``; ``auto_reconnect`` re-opens a lost link every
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
        if not (isinstance(timeout_s, (int, float)) and 0 < timeout_s <= 60):
            raise DriveError(f"timeout_s must be > 0 and <= 60 seconds (a Modbus response timeout), got {timeout_s!r}")
        if isinstance(max_failed_polls, bool) or not (isinstance(max_failed_polls, int) and max_failed_polls >= 1):
            raise DriveError(f"max_failed_polls must be a whole number >= 1, got {max_failed_polls!r}")
        if isinstance(rtu_retries, bool) or not (isinstance(rtu_retries, int) and rtu_retries >= 0):
            raise DriveError(f"rtu_retries must be a whole number >= 0, got {rtu_retries!r}")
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
        # pymodbus is imported on first use (the CLI starts without it), on a worker thread: an import on the loop
        # took seconds on a busy PC (the .py files read, the GIL shared with the reader and slicing threads)
        await asyncio.to_thread(importlib.import_module, "pymodbus.client")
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
        # rtu: the port may hold a reply to a request sent before it was opened (by this client before a drop,
        # or by the daemon that had the line before this one); the first request settles the line first
        self._rtu_dirty = self.kind == "rtu"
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

    async def reconnect(self) -> None:
        """Re-open a dropped link now and report it (``reconnected`` event)."""
        await self._open()                         # settles first on rtu: a reply from before the drop may come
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

    async def _raw_read(self, table: str, address: int, count: int, regs: list[Register],
                        retries: int | None = None) -> list[int]:
        c = self._client
        if c is None:
            raise DriveCommError(f"drive {self.url}: not connected; call connect()")
        fn = c.read_holding_registers if table == "holding" else c.read_input_registers
        # an answer of the wrong size answers another request (rtu has no transaction id): the line is out of
        # step; it is settled and the read sent again like one with no answer
        rr = await self._exchange(lambda: fn(address, count=count, device_id=self.device_id),
                                  f"reading {regs[0].describe()}", retries,
                                  check=lambda rr: rr.isError() or len(rr.registers) == count,
                                  wrong=lambda rr: f"asked for {count} registers at {address}, got "
                                                   f"{len(rr.registers)}")
        if rr.isError():
            raise self._exc_error("reading", regs, getattr(rr, "exception_code", 0))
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

    async def write(self, name: str, value: float) -> None:
        """Write one mapped register from physical units (turns, turns/s, turns/s^2, or raw)."""
        await self._write_raw(name, self.map.to_raw(name, value))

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
