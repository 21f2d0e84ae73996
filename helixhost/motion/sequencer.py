"""The drive's command sequencer: the CiA 402 sequences the host runs, each step checked against the
statusword the drive reports (spec ``firmware_protocol/DRIVES.md``).

``enable`` (shutdown 0x06 -> switch on 0x07 -> enable operation 0x0F, in profile velocity with the map's
ramps), ``fault_reset`` (a 0 -> 1 edge of controlword bit 7, repeated while the drive is still braking),
``quick_stop``, ``set_velocity`` / ``stop`` (profile velocity within the map's limits), ``disable`` and
``zero`` (homing on the current position, or the position preset). A step whose state does not come within
``state_timeout_s`` raises :class:`helixhost.motion.errors.DriveStateError` naming the state it is stuck in.

:class:`SequencerMixin` runs on :class:`helixhost.motion.drive.DriveClient` (its register access and poller).
"""
from __future__ import annotations

import asyncio
import math
import time
from typing import TYPE_CHECKING

from .cia402 import (CW_DISABLE_VOLTAGE, CW_ENABLE_OPERATION, CW_FAULT_RESET, CW_HOMING_START, CW_QUICK_STOP,
    CW_SHUTDOWN, CW_SWITCH_ON, FAULT_REACTION_ACTIVE, MODE_HOMING, MODE_PROFILE_VELOCITY, NOT_READY,
    OPERATION_ENABLED, QUICK_STOP_ACTIVE, READY_TO_SWITCH_ON, SWITCHED_ON, SWITCH_ON_DISABLED, SW_BIT12,
    SW_BIT13, SW_FAULT, SW_TARGET_REACHED, cia402_state)
from .errors import DriveCommError, DriveError, DriveLimitError, DriveStateError

if TYPE_CHECKING:
    from .poller import DriveState


class SequencerMixin:
    """The CiA 402 command sequences of :class:`helixhost.motion.drive.DriveClient` (see the module docstring)."""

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

    async def stop(self, decel_rps2: float | None = None, timeout: float | None = None) -> "DriveState":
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
