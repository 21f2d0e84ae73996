"""The simulated lead-screw servo drive: a real Modbus TCP server behind a CiA 402 state machine.

:class:`DriveSim` serves the registers of a drive map (``config/drives/*.yaml``, the same maps the
host uses) on 127.0.0.1 as Modbus device id 1, through pymodbus 3.16's ``SimDevice(action=...)``:
every request runs the async action, which refreshes the registers from the motor model before
reads and feeds writes into the state machine and the motor model.

Motor model (all in *simulated* seconds of the shared :class:`helixsim.clock.SimClock`): a profile
velocity reference ramped with the profile acceleration / deceleration (quick-stop deceleration in
quick stop and fault reaction), a servo loop that follows the reference with a delay of
``follow_tau_s`` (so the following error is about velocity * tau), and a multi-turn encoder of
``counts_per_rev`` counts per motor revolution behind the map's gearbox.  ``DriveSim`` is the
machine's :class:`~helixsim.clock.Encoder`: ``turns_at(t)`` is the lead screw's position at
simulated time ``t``, which the simulated inkjet driver's line ticks come from.

By concern: the Modbus server and the link faults on it (transport) in :mod:`helixsim.modbus_serve`, the
motor's velocity reference in :mod:`helixsim.motor`, the CiA 402 device (state machine, registers, comm
watchdog, faults, ``reset()`` to the power-on state) here.

Faults: ``inject("drive_fault", code=0x2310)``, ``inject("drop_link", duration_s=1.0,
mode="close"|"silent")``, ``inject("encoder_glitch", counts=5000, duration_s=None)``; ``clear()``.
Communication watchdog: no Modbus request for ``comm_timeout_s`` *wall* seconds while operation is
enabled -> fault reaction (quick-stop ramp) and fault "communication lost" (error code 0x8130).
"""
from __future__ import annotations

import asyncio
import logging
import math
import time

from helixhost.motion.maps import DriveMap, wrap_raw
from helixhost.motion.cia402 import (CW_FAULT_RESET, FAULT, FAULT_REACTION_ACTIVE, MODE_HOMING,
                              MODE_PROFILE_VELOCITY, NOT_READY, OPERATION_ENABLED, QUICK_STOP_ACTIVE,
                              READY_TO_SWITCH_ON, STATE_STATUSWORD, SW_BIT12, SW_BIT13, SW_INTERNAL_LIMIT,
                              SW_TARGET_REACHED, SWITCH_ON_DISABLED, SWITCHED_ON, HOMING_CURRENT_POSITION)

from .clock import SimClock
from .motor import MotorModel, _Seg  # noqa: F401  (their old home)
from .modbus_serve import ModbusServeMixin

log = logging.getLogger("helixsim.drive")

ERR_COMM_LOST = 0x8130        # CANopen: life guard / heartbeat error (communication lost)
ERR_GENERIC = 0x1000
FAULTS = ("drive_fault", "drop_link", "encoder_glitch")


class DriveSim(ModbusServeMixin):
    """A simulated CiA 402 servo drive on Modbus TCP (see the module docstring).

    ``drive_map``: a map name, path or :class:`helixhost.motion.DriveMap`. ``comm_timeout_s`` (wall
    seconds, 0 = off); ``follow_tau_s`` servo delay in simulated seconds; ``device_id`` (1)."""

    def __init__(self, clock: SimClock, drive_map="generic-cia402", *, device_id: int = 1,
                 comm_timeout_s: float = 1.0, follow_tau_s: float = 0.002, start_turns: float = 0.0):
        self.clock = clock
        self.map = DriveMap.load(drive_map)
        self.device_id = device_id
        self.comm_timeout_s = float(comm_timeout_s)
        self.tau = float(follow_tau_s)
        self.start_turns = float(start_turns)     # the position at power-up (an absolute multi-turn encoder)
        self.requests = 0                         # Modbus requests since the simulator started (a reset keeps it)
        self.resets = 0
        self.link_up = True
        self.link_silent = False
        self.link_restore_at: float | None = None
        self._power_on()
        self.host = "127.0.0.1"
        self.port: int | None = None
        self._server = None
        self._tasks: list[asyncio.Task] = []
        self._silence_over: asyncio.Event | None = None
        self._regs_by_addr = {}
        for r in self.map.registers.values():
            for i in range(r.words):
                self._regs_by_addr[r.address + i] = r

    def _power_on(self) -> None:
        """The drive as it powers up: switch-on disabled, standstill at ``start_turns``, default ramps."""
        m = self.map
        self.motor = MotorModel()
        self.motor.segs[0].p0 = self.start_turns
        self.state = SWITCH_ON_DISABLED
        self.controlword = 0
        self.mode = MODE_PROFILE_VELOCITY
        self.target_velocity_raw = 0
        self.accel = m.default_accel_rps2
        self.decel = m.default_accel_rps2
        self.qs_decel = m.quick_stop_decel_rps2
        self.homing_method = 0
        self.home_offset = 0.0
        self.homing_done = False
        self.error_code = 0
        self.fault_reason = ""
        self.stop_at: float | None = None        # sim time the current quick stop / fault reaction ends
        self.glitch_counts = 0
        self.glitch_until: float | None = None   # wall time
        self.last_request_wall = time.monotonic()
        self.last_position_change_wall: float | None = None
        self.events: list[dict] = []
        self.__dict__.pop("silence", None)       # the moving-while-silent record starts again (_watch_silence)

    async def reset(self) -> dict:
        """Back to the power-on state between tests of a shared rig: link and encoder faults cleared (the link
        restored), the state machine, ramps, homing and motor as at power-up (standstill at ``start_turns``).
        A host's Modbus session stays open. Kept: ``requests`` and ``resets`` (since the simulator started)."""
        await self.clear()
        self._power_on()
        self.resets += 1
        self._event("reset", f"reset to the power-on state (reset {self.resets} since start)")
        return {"reset": True, "state": self.state, "turns": self.start_turns, "requests": self.requests,
                "resets": self.resets}

    # -- the Encoder ----------------------------------------------------------------
    def turns_at(self, t: float) -> float:
        """Lead-screw multi-turn position (turns, machine reference) at simulated time ``t``."""
        return self.motor.ref(t - self.tau)[0]

    def velocity_at(self, t: float) -> float:
        return self.motor.ref(t - self.tau)[1]

    # -- state machine ------------------------------------------------------------------
    def _event(self, kind: str, msg: str) -> None:
        self.events.append({"t_wall": time.monotonic(), "kind": kind, "message": msg})
        del self.events[:-50]
        log.info("drive sim: %s: %s", kind, msg)

    def _update(self) -> float:
        """Advance time-driven transitions (end of quick stop / fault reaction); returns sim now."""
        now = self.clock.now()
        if self.stop_at is not None and now >= self.stop_at:
            self.stop_at = None
            if self.state == QUICK_STOP_ACTIVE:
                self.state = SWITCH_ON_DISABLED       # quick stop option code 2
            elif self.state == FAULT_REACTION_ACTIVE:
                self.state = FAULT
        if self.glitch_until is not None and time.monotonic() >= self.glitch_until:
            self.glitch_until = None
            self.glitch_counts = 0
        return now

    def _ramp_to_stop(self, now: float, decel: float) -> None:
        _, v = self.motor.ref(now)
        self.motor.command(now, 0.0, decel)
        self.stop_at = now + abs(v) / decel + self.tau

    def _power_off(self, now: float) -> None:
        """Leaving operation enabled without a quick stop: the drive brakes on its quick-stop ramp."""
        if abs(self.motor.ref(now)[1]) > 0 or self.motor.v_target != 0:
            self.motor.command(now, 0.0, self.qs_decel)

    def _target_rps(self) -> float:
        v = self.map.from_raw("target_velocity", self.target_velocity_raw)
        return max(-self.map.max_speed_rps, min(self.map.max_speed_rps, v))

    def _apply_motion(self, now: float) -> None:
        """Operation enabled in profile velocity: ramp to the target velocity."""
        if self.state != OPERATION_ENABLED or self.mode != MODE_PROFILE_VELOCITY:
            return
        v_t = self._target_rps()
        _, v = self.motor.ref(now)
        if v_t == self.motor.v_target:
            return
        speeding_up = abs(v_t) > abs(v) and (v_t * v >= 0)
        self.motor.command(now, v_t, self.accel if speeding_up else self.decel)

    def fault(self, reason: str, code: int = ERR_GENERIC) -> None:
        """Enter fault reaction (quick-stop ramp), then fault."""
        now = self._update()
        if self.state in (FAULT, FAULT_REACTION_ACTIVE):
            return
        self.error_code = code
        self.fault_reason = reason
        moving = self.state in (OPERATION_ENABLED, QUICK_STOP_ACTIVE)
        self.state = FAULT_REACTION_ACTIVE
        if moving:
            self._ramp_to_stop(now, self.qs_decel)
        else:
            self.stop_at = now
        self._event("fault", f"{reason} (error code 0x{code:04X})")
        self._update()

    def _controlword(self, cw: int, now: float) -> None:
        prev = self.controlword
        self.controlword = cw
        st = self.state
        if st in (FAULT, FAULT_REACTION_ACTIVE):
            if st == FAULT and cw & CW_FAULT_RESET and not prev & CW_FAULT_RESET:
                self.state = SWITCH_ON_DISABLED
                self.error_code = 0
                self.fault_reason = ""
                self._event("fault_reset", "fault reset (controlword bit 7 edge)")
            return
        if cw & 0x82 == 0x00:                                   # disable voltage
            if st == OPERATION_ENABLED:
                self._power_off(now)
            if st == QUICK_STOP_ACTIVE:
                self.stop_at = None
                self._power_off(now)
            self.state = SWITCH_ON_DISABLED
        elif cw & 0x86 == 0x02:                                 # quick stop
            if st == OPERATION_ENABLED:
                self.state = QUICK_STOP_ACTIVE
                self._ramp_to_stop(now, self.qs_decel)
                self._event("quick_stop", "quick stop commanded")
            elif st in (READY_TO_SWITCH_ON, SWITCHED_ON):
                self.state = SWITCH_ON_DISABLED
        elif cw & 0x87 == 0x06:                                 # shutdown
            if st in (SWITCH_ON_DISABLED, SWITCHED_ON, OPERATION_ENABLED):
                if st == OPERATION_ENABLED:
                    self._power_off(now)
                self.state = READY_TO_SWITCH_ON
        elif cw & 0x8F == 0x07:                                 # switch on / disable operation
            if st == READY_TO_SWITCH_ON:
                self.state = SWITCHED_ON
            elif st == OPERATION_ENABLED:
                self._power_off(now)
                self.state = SWITCHED_ON
        elif cw & 0x8F == 0x0F:                                 # enable operation
            if st in (READY_TO_SWITCH_ON, SWITCHED_ON):
                self.state = OPERATION_ENABLED
                self.motor.v_target = float("nan")              # force a replan to the target velocity
                self._apply_motion(now)
            elif st == QUICK_STOP_ACTIVE and self.stop_at is None:
                self.state = OPERATION_ENABLED
            if self.state == OPERATION_ENABLED and self.mode == MODE_HOMING:
                if cw & 0x10 and not prev & 0x10:
                    self._home(now)
        if self.state == OPERATION_ENABLED:
            self.last_request_wall = time.monotonic()

    def _home(self, now: float) -> None:
        self.homing_done = False
        if self.homing_method not in HOMING_CURRENT_POSITION:
            self._event("homing", f"homing method {self.homing_method} not supported (only 35/37)")
            return
        cur = self.turns_at(now)
        self.motor.shift(self.home_offset - cur)
        self.homing_done = True
        self.last_position_change_wall = time.monotonic()
        self._event("homing", f"homed on the current position: now {self.home_offset} turns")

    # -- registers ----------------------------------------------------------------------------
    def statusword(self, now: float | None = None) -> int:
        if now is None:
            now = self._update()
        sw = STATE_STATUSWORD[self.state]
        if self.state == OPERATION_ENABLED:
            if self.mode == MODE_PROFILE_VELOCITY:
                _, v = self.motor.ref(now)
                if now >= self.motor.t_reach:
                    sw |= SW_TARGET_REACHED
                if abs(self.velocity_at(now)) < self.map.standstill_rps:
                    sw |= SW_BIT12
                if abs(self.map.from_raw("target_velocity", self.target_velocity_raw)) > self.map.max_speed_rps:
                    sw |= SW_INTERNAL_LIMIT
            elif self.mode == MODE_HOMING:
                if self.homing_done:
                    sw |= SW_BIT12 | SW_TARGET_REACHED
                elif self.homing_method not in HOMING_CURRENT_POSITION and self.controlword & 0x10:
                    sw |= SW_BIT13
        return sw

    def _value(self, name: str, now: float) -> int:
        m = self.map
        if name == "statusword":
            return self.statusword(now)
        if name == "controlword":
            return self.controlword
        if name in ("modes_of_operation", "modes_display"):
            return self.mode
        if name == "error_code":
            return self.error_code
        if name == "position_actual":
            return wrap_raw(int(math.floor(self.turns_at(now) / m.position_factor + 0.5)) + self.glitch_counts,
                            m.registers[name].data)
        if name == "velocity_actual":
            return wrap_raw(int(round(self.velocity_at(now) / m.velocity_factor)), m.registers[name].data)
        if name == "following_error":
            fe = self.motor.ref(now)[0] - self.turns_at(now)
            return wrap_raw(int(round(fe / m.position_factor)), m.registers[name].data)
        if name == "target_velocity":
            return self.target_velocity_raw
        if name == "profile_acceleration":
            return m.to_raw(name, self.accel)
        if name == "profile_deceleration":
            return m.to_raw(name, self.decel)
        if name == "quick_stop_deceleration":
            return m.to_raw(name, self.qs_decel)
        if name == "homing_method":
            return self.homing_method
        if name == "home_offset":
            return m.to_raw(name, self.home_offset)
        if name == "position_preset":
            return wrap_raw(int(round(self.turns_at(now) / m.position_factor)), m.registers[name].data)
        return 0

    def _refresh(self, start: int, registers: list[int], now: float) -> None:
        for r in self.map.registers.values():
            o = r.address - start
            if 0 <= o and o + r.words <= len(registers):
                registers[o:o + r.words] = self.map.encode(r, self._value(r.name, now))

    def _write(self, name: str, raw: int, now: float):
        """Apply one written register; returns an ExcCodes on refusal."""
        from pymodbus.constants import ExcCodes
        m = self.map
        if name == "controlword":
            self._controlword(raw, now)
        elif name == "modes_of_operation":
            if raw not in (MODE_PROFILE_VELOCITY, MODE_HOMING):
                return ExcCodes.ILLEGAL_VALUE
            if raw != self.mode:
                self.mode = raw
                if self.state == OPERATION_ENABLED:
                    if raw == MODE_HOMING:
                        self.motor.command(now, 0.0, self.decel)
                    else:
                        self.motor.v_target = float("nan")
                        self._apply_motion(now)
                self.homing_done = False
        elif name == "target_velocity":
            self.target_velocity_raw = raw
            self._apply_motion(now)
        elif name in ("profile_acceleration", "profile_deceleration", "quick_stop_deceleration"):
            a = m.from_raw(name, raw)
            if a <= 0:
                return ExcCodes.ILLEGAL_VALUE
            setattr(self, {"profile_acceleration": "accel", "profile_deceleration": "decel",
                           "quick_stop_deceleration": "qs_decel"}[name], a)
        elif name == "homing_method":
            self.homing_method = raw
        elif name == "home_offset":
            self.home_offset = m.from_raw(name, raw)
        elif name == "position_preset":
            cur = self.turns_at(now)
            self.motor.shift(m.from_raw(name, raw) - cur)
            self.last_position_change_wall = time.monotonic()
            self._event("preset", f"position preset to {m.from_raw(name, raw)} turns")
        else:
            return ExcCodes.ILLEGAL_ADDRESS
        return None

    async def _watchdog(self) -> None:
        while True:
            await asyncio.sleep(0.02)
            self._update()
            wall = time.monotonic()
            self._watch_silence(wall)
            if self.link_restore_at is not None and wall >= self.link_restore_at:
                await self._restore_link()
            if (self.comm_timeout_s > 0 and self.state == OPERATION_ENABLED
                    and wall - self.last_request_wall > self.comm_timeout_s):
                self.fault(f"communication lost: no Modbus request for {wall - self.last_request_wall:.2f} s "
                           f"(comm timeout {self.comm_timeout_s} s)", ERR_COMM_LOST)

    def _watch_silence(self, wall: float) -> None:
        """The drive's own record for "the arm stops when the host goes quiet" (bench/chaos.py checks it):
        the longest wall time the motor was still moving since the last Modbus request, whatever the state
        machine thought; ``status()["silence"]``. Judged against comm_timeout_s + the quick-stop ramp."""
        rec = self.__dict__.setdefault("silence", {"max_moving_silent_s": 0.0, "at_wall": None, "samples": 0})
        rec["samples"] += 1
        gap = wall - self.last_request_wall
        if gap > rec["max_moving_silent_s"] and abs(self.velocity_at(self.clock.now())) > 1e-4:
            rec["max_moving_silent_s"], rec["at_wall"] = gap, wall

    # -- faults -----------------------------------------------------------------------------
    async def inject_async(self, fault: str, **kw) -> dict:
        """Inject a fault (see the module docstring); returns what was done, with the wall time."""
        if fault == "drop_link":
            mode = kw.pop("mode", "close")
            dur = kw.pop("duration_s", 1.0)
            self._no_extra(fault, kw)
            if mode not in ("close", "silent"):
                raise ValueError(f"drop_link mode must be 'close' or 'silent', got {mode!r}")
            if dur is not None and not (isinstance(dur, (int, float)) and 0 < dur <= 3600):
                raise ValueError(f"drop_link duration_s must be 0 < s <= 3600 (or null = until clear), got {dur!r}")
            await self._drop_link(dur, mode)
            return {"fault": fault, "mode": mode, "duration_s": dur, "t_wall": time.monotonic()}
        return self.inject(fault, **kw)

    def inject(self, fault: str, **kw) -> dict:
        """Synchronous form for drive_fault and encoder_glitch (drop_link schedules a task)."""
        if fault == "drive_fault":
            code = kw.pop("code", 0x2310)
            reason = kw.pop("reason", "injected drive fault (over current)")
            self._no_extra(fault, kw)
            if not (isinstance(code, int) and 0 <= code <= 0xFFFF):
                raise ValueError(f"drive_fault code must be 0..0xFFFF, got {code!r}")
            self.fault(str(reason), code)
            return {"fault": fault, "code": code, "t_wall": time.monotonic()}
        if fault == "encoder_glitch":
            counts = kw.pop("counts", 5000)
            dur = kw.pop("duration_s", None)
            self._no_extra(fault, kw)
            if not isinstance(counts, int) or isinstance(counts, bool):
                raise ValueError(f"encoder_glitch counts must be a whole number, got {counts!r}")
            if dur is not None and not (isinstance(dur, (int, float)) and dur > 0):
                raise ValueError(f"encoder_glitch duration_s must be > 0 or null (until clear), got {dur!r}")
            self.glitch_counts += counts
            self.glitch_until = None if dur is None else time.monotonic() + dur
            self.last_position_change_wall = time.monotonic()
            self._event("encoder_glitch", f"reported position jumps by {counts} counts")
            return {"fault": fault, "counts": counts, "duration_s": dur, "t_wall": self.last_position_change_wall}
        if fault == "drop_link":
            asyncio.get_running_loop().create_task(self.inject_async(fault, **kw))
            return {"fault": fault, "scheduled": True, "t_wall": time.monotonic()}
        raise ValueError(f"unknown drive fault {fault!r}; known: {', '.join(FAULTS)}")

    @staticmethod
    def _no_extra(fault, kw):
        if kw:
            raise ValueError(f"{fault}: unknown parameter(s) {', '.join(kw)}")

    async def clear(self) -> None:
        """Undo injected link and encoder faults (a drive fault stays until the host's fault reset)."""
        self.glitch_counts = 0
        self.glitch_until = None
        if not self.link_up:
            await self._restore_link()

    def status(self) -> dict:
        now = self._update()
        p, v = self.turns_at(now), self.velocity_at(now)
        return {"map": self.map.name, "device_id": self.device_id, "port": self.port, "state": self.state,
                "statusword": self.statusword(now), "mode": self.mode, "turns": p, "velocity_rps": v,
                "target_velocity_rps": self.map.from_raw("target_velocity", self.target_velocity_raw),
                "following_error_turns": self.motor.ref(now)[0] - p,
                "fault": self.state in (FAULT, FAULT_REACTION_ACTIVE), "error_code": self.error_code,
                "fault_reason": self.fault_reason, "link_up": self.link_up, "requests": self.requests,
                "glitch_counts": self.glitch_counts, "sim_time_s": now, "time_scale": self.clock.time_scale,
                "comm_timeout_s": self.comm_timeout_s, "events": self.events[-10:],
                "quick_stop_decel_rps2": self.qs_decel, "silence": dict(getattr(self, "silence", {}))}
