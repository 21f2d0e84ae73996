"""Commissioning of a lead-screw servo drive: ``helixhost check-drive URL --map NAME [--yes]``.

Checks a drive map (``config/drives/*.yaml``, ``firmware_protocol/DRIVES.md``) against the drive it is meant
for, through :class:`helixhost.motion.DriveClient`:

1. *map*: the map loads; the speed and ramp limits fit their registers at a usable resolution.
2. *statusword*: the register answers with a CiA 402 state; *modes*: writing mode 3 reads back in the display.
3. *state machine*: fault reset, shutdown, switch on, enable operation, disable voltage, each checked.
4. *word order* (the first motion, 1 register LSB backwards: ``target_velocity`` = -1 is 0xFFFFFFFF in either word
   order, so it is safe whatever the map says): the raw position words are decoded both ways; the order in
   which the position creeps smoothly is the drive's.
5. *jog* (slowly, ``--jog-rps``, only after the operator confirms or ``--yes``): direction, position against the
   velocity register (this measures the counts per motor revolution when velocity is in rpm/rps), following
   error; *quick stop* from the jog; the drive's *communication watchdog* (the host goes quiet while enabled).

Every finding is reported; corrections of the map are printed as a unified diff of its YAML file. What the drive
alone cannot tell (the gear ratio, counts_per_rev when velocity is in counts/s) is said so, to be confirmed by
watching the arm.
"""
from __future__ import annotations

import asyncio
import copy
import difflib
import re
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

from .. import motion as M
from .verdict import counts, exit_code as verdict_exit_code

DATA_BITS = {"u16": 16, "i16": 16, "u32": 32, "i32": 32}


@dataclass
class Finding:
    name: str
    title: str
    status: str = "SKIP"       # PASS, FAIL, WARN, SKIP, INFO
    detail: str = ""

    def as_dict(self) -> dict:
        return dict(name=self.name, title=self.title, status=self.status, detail=self.detail)


def nice(x: float, tol: float = 0.005) -> float:
    """A measured value snapped to the number an integrator would write: a power of two or a 2-digit value
    within ``tol`` (0.5 %), else 3 significant digits."""
    import math
    if x <= 0 or not math.isfinite(x):
        return x
    p2 = 2.0 ** round(math.log2(x))
    if p2 >= 64 and abs(p2 / x - 1) <= tol:
        return p2
    two = float(f"{x:.2g}")
    return two if abs(two / x - 1) <= tol else float(f"{x:.3g}")


def _signed(v: int, bits: int) -> int:
    return v - (1 << bits) if v >= 1 << (bits - 1) else v


class DriveCommissioning:
    def __init__(self, url: str, drive_map: str, *, jog_rps: float = 0.1, jog_s: float = 2.0,
                 watchdog_wait_s: float = 3.0, time_scale: float = 1.0, log=None):
        self.url = url
        self.map_arg = drive_map
        self.map = M.DriveMap.load(drive_map)
        self.path = Path(self.map.source)
        self.text = self.path.read_text()
        self.data = yaml.safe_load(self.text)
        self.fixed = copy.deepcopy(self.data)          # the map with every correction found
        self.jog_rps = float(jog_rps)
        self.jog_s = float(jog_s)
        self.watchdog_wait_s = float(watchdog_wait_s)
        self.time_scale = float(time_scale)
        self.findings: list[Finding] = []
        self.log = log or (lambda s: None)
        self.client: M.DriveClient | None = None

    # ------------------------------------------------------------------ helpers
    def add(self, name, title, status, detail) -> Finding:
        f = Finding(name, title, status, detail)
        self.findings.append(f)
        self.log(f"{status:4} {name:14} {detail}")
        return f

    def _client(self, dmap) -> M.DriveClient:
        return M.DriveClient(self.url, dmap, poll_hz=50, jump_tolerance_turns=None, time_scale=self.time_scale,
                             safety_stop=True)

    async def _reopen(self, dmap) -> None:
        if self.client is not None:
            await self.client.close()
        self.client = self._client(dmap)
        await self.client.connect()

    async def _raw_words(self, name: str) -> list[int]:
        r = self.client.map.registers[name]
        return await self.client._raw_read(r.table, r.address, r.words, [r])

    async def _step(self, cw: int, what: str, want: str) -> str:
        await self.client._write_raw("controlword", cw)
        deadline = time.monotonic() + 2.0
        while True:
            sw, st = await self.client._state_now()
            if st == want:
                return st
            if time.monotonic() > deadline:
                raise M.DriveStateError(f"controlword 0x{cw:02X} ({what}): stuck in '{st}' (statusword 0x{sw:04X}), "
                                        f"expected '{want}'")
            await asyncio.sleep(0.01)

    # ------------------------------------------------------------------ run
    async def run(self, confirm=None) -> list[Finding]:
        self.check_map_static()
        try:
            self.client = self._client(self.map)
            await self.client.connect()
        except M.DriveError as e:
            self.add("link", "the drive answers on Modbus", "FAIL", str(e))
            return self.findings
        try:
            ok = await self.check_statusword()
            if ok:
                await self.check_modes()
                ok = await self.check_state_machine()
            if ok:
                if confirm is not None and not confirm():
                    for n in ("word_order", "jog", "following_error", "quick_stop", "watchdog"):
                        self.add(n, "needs motion", "SKIP", "not confirmed: the drive was not moved")
                else:
                    if await self.check_word_order():
                        await self.check_jog()
                        await self.check_quick_stop()
                        await self.check_watchdog()
            self.check_unmeasurable()
        except M.DriveError as e:
            self.add("drive", "the drive follows the commands", "FAIL", f"{type(e).__name__}: {e}")
        finally:
            try:
                if self.client is not None and self.client.connected:
                    await self.client.stop()
                    await self.client.disable()
            except M.DriveError:
                pass
            if self.client is not None:
                await self.client.close()
        return self.findings

    # ------------------------------------------------------------------ checks
    def check_map_static(self) -> None:
        m = self.map
        problems = []
        for reg, value, what in (("target_velocity", m.max_speed_rps, "max_speed_rps"),
                                 ("profile_acceleration", m.max_accel_rps2, "max_accel_rps2"),
                                 ("quick_stop_deceleration", m.quick_stop_decel_rps2, "quick_stop_decel_rps2")):
            try:
                m.to_raw(reg, value)
            except M.DriveLimitError as e:
                problems.append(f"limits.{what} {value} does not fit {reg}: {e}")
        for reg, value, what in (("target_velocity", self.jog_rps, "the jog speed"),
                                 ("profile_acceleration", m.default_accel_rps2, "default_accel_rps2")):
            raw = abs(value / m.factor(reg))
            if raw < 10:
                problems.append(f"{what} {value} is only {raw:.2f} LSB of {reg}: the unit is too coarse "
                                f"(units.{'velocity' if reg == 'target_velocity' else 'acceleration'}_scale)")
        cpt = m.counts_per_rev * m.gear_ratio
        detail = (f"{m.name}: {cpt:g} counts per lead-screw turn ({m.counts_per_rev} x gear {m.gear_ratio:g}), "
                  f"{'high_word_first' if m.word_order == 'big' else 'low_word_first'}, velocity LSB = {m.velocity_factor:.3g} turns/s")
        self.add("map", "limits fit the registers at a usable resolution", "FAIL" if problems else "PASS",
                 "; ".join(problems) if problems else detail)

    async def check_statusword(self) -> bool:
        sw, st = await self.client._state_now()
        if st not in M.STATE_STATUSWORD:
            self.add("statusword", "statusword decodes to a CiA 402 state", "FAIL",
                     f"statusword 0x{sw:04X} is no CiA 402 state (bits 0-3, 5, 6): is registers.statusword the "
                     f"right address ({self.map.registers['statusword'].describe()})?")
            return False
        self.add("statusword", "statusword decodes to a CiA 402 state", "PASS", f"0x{sw:04X} = '{st}'")
        return True

    async def check_modes(self) -> None:
        if "modes_of_operation" not in self.map.registers:
            self.add("modes", "modes of operation", "INFO", "no modes_of_operation register: the drive must be in "
                                                            "profile velocity (3) by its own configuration")
            return
        await self.client._write_raw("modes_of_operation", M.MODE_PROFILE_VELOCITY)
        self.client._mode = M.MODE_PROFILE_VELOCITY
        if "modes_display" in self.map.registers:
            d = await self.client._read_reg("modes_display")
            if d != M.MODE_PROFILE_VELOCITY:
                self.add("modes", "mode 3 (profile velocity) reads back", "FAIL",
                         f"wrote modes_of_operation 3, modes_display reads {d}: check both addresses")
                return
            self.add("modes", "mode 3 (profile velocity) reads back", "PASS", "modes_display = 3")
        else:
            self.add("modes", "mode 3 (profile velocity) reads back", "INFO", "no modes_display register to check")

    async def check_state_machine(self) -> bool:
        c = self.client
        walked = []
        try:
            sw, st = await c._state_now()
            if sw & M.SW_FAULT:
                await c.fault_reset()
                walked.append("fault reset")
            sw, st = await c._state_now()
            if st not in (M.SWITCH_ON_DISABLED, M.READY_TO_SWITCH_ON, M.SWITCHED_ON, M.OPERATION_ENABLED):
                await self._step(M.CW_DISABLE_VOLTAGE, "disable voltage", M.SWITCH_ON_DISABLED)
            if st == M.OPERATION_ENABLED:
                await c.stop()
            await c._write_raw("target_velocity", 0)
            for cw, what, want in ((M.CW_DISABLE_VOLTAGE, "disable voltage", M.SWITCH_ON_DISABLED),
                                   (M.CW_SHUTDOWN, "shutdown", M.READY_TO_SWITCH_ON),
                                   (M.CW_SWITCH_ON, "switch on", M.SWITCHED_ON),
                                   (M.CW_ENABLE_OPERATION, "enable operation", M.OPERATION_ENABLED),
                                   (M.CW_SHUTDOWN, "shutdown", M.READY_TO_SWITCH_ON),
                                   (M.CW_DISABLE_VOLTAGE, "disable voltage", M.SWITCH_ON_DISABLED)):
                await self._step(cw, what, want)
                walked.append(f"{what} -> {want}")
        except M.DriveError as e:
            self.add("state_machine", "CiA 402 state machine", "FAIL", f"{e} (walked: {', '.join(walked) or '-'})")
            return False
        self.add("state_machine", "CiA 402 state machine", "PASS", "; ".join(walked))
        return True

    async def check_word_order(self) -> bool:
        """Creep 1 LSB backwards (target_velocity raw -1: all ones, the same in both word orders) and decode
        the raw position words both ways."""
        c = self.client
        r = c.map.registers["position_actual"]
        if r.words == 1:
            self.add("word_order", "32-bit word order", "PASS", "position is a 16-bit register: no word order")
            return True
        if not c.map.registers["target_velocity"].signed:
            self.add("word_order", "32-bit word order", "SKIP", "target_velocity is unsigned: no safe 1-LSB creep")
            return True
        await c.enable()
        await c._write_raw("target_velocity", -1)
        samples = []
        t_end = time.monotonic() + max(2.0, 2.5 / self.time_scale)
        while time.monotonic() < t_end:
            samples.append(await self._raw_words("position_actual"))
            await asyncio.sleep(0.05)
        await c._write_raw("target_velocity", 0)
        bits = DATA_BITS[r.data]
        sgn = r.signed

        def dec(w, hi_first):
            v = (w[0] << 16 | w[1]) if hi_first else (w[1] << 16 | w[0])
            return _signed(v, bits) if sgn else v
        steps = {}
        for order, hi in (("high_word_first", True), ("low_word_first", False)):
            vals = [dec(w, hi) for w in samples]
            steps[order] = [b - a for a, b in zip(vals, vals[1:]) if b != a]
        mine = "high_word_first" if c.map.word_order == "big" else "low_word_first"
        other = "low_word_first" if mine == "high_word_first" else "high_word_first"
        if not steps[mine] and not steps[other]:
            self.add("word_order", "32-bit word order", "FAIL",
                     f"the position did not change in {len(samples)} reads at 1 LSB of velocity: word order not "
                     f"verified, so no faster jog either (check with mbpoll -t 4:int with and without -B while "
                     f"turning the screw by hand, DRIVES.md)")
            return False
        big = lambda s: max(abs(x) for x in s) >= 1 << 15 if s else False   # noqa: E731
        if big(steps[mine]) and not big(steps[other]):
            self.add("word_order", "32-bit word order", "FAIL",
                     f"decoded as {mine} the position jumps by {max(abs(x) for x in steps[mine])} counts per read; "
                     f"as {other} it creeps by {max(abs(x) for x in steps[other])}: the drive sends {other}")
            self.fixed["word_order"] = other
            dmap = M.DriveMap.from_dict(self.fixed, str(self.path))
            await c.stop()
            await self._reopen(dmap)           # the rest of the checks with the right word order
            return True
        self.add("word_order", "32-bit word order", "PASS",
                 f"{mine}: the position creeps by {sorted(set(abs(x) for x in steps[mine]))[:3]} counts per read "
                 f"at 1 LSB backwards")
        return True

    async def check_jog(self) -> None:
        c = self.client
        m = c.map
        v = self.jog_rps
        await c.enable()
        await c.set_velocity(v, wait=True)
        p0 = await c._read_reg("position_actual")
        t0 = time.monotonic()
        vel, fe = [], []
        while time.monotonic() - t0 < self.jog_s:
            vel.append(await c.read("velocity_actual"))
            if "following_error" in m.registers:
                fe.append(await c.read("following_error"))
            await asyncio.sleep(0.02)
        p1 = await c._read_reg("position_actual")
        dt = (time.monotonic() - t0) * self.time_scale            # drive seconds
        self.jog_state = (v, await c.read("velocity_actual"))
        d_counts = p1 - p0
        turns_pos = d_counts * m.position_factor
        v_mean = sum(vel) / len(vel)
        turns_vel = v_mean * dt
        if turns_pos == 0 or (turns_pos > 0) != (v > 0):
            self.add("direction", "a positive command turns the screw forward", "FAIL",
                     f"commanded +{v} turns/s, the position moved {turns_pos:+.4f} turns: invert the motor direction "
                     f"in the drive (polarity, 0x607E) so that positive = the arm rises")
        else:
            self.add("direction", "a positive command turns the screw forward", "PASS",
                     f"+{v} turns/s: position {turns_pos:+.4f} turns in {dt:.2f} s")
        if abs(v_mean / v - 1) > 0.05:
            self.add("velocity", "the velocity register follows the command", "FAIL",
                     f"commanded {v} turns/s, velocity_actual reads {v_mean:.4f}: the drive limits the speed or "
                     f"target_velocity and velocity_actual differ in unit")
        f = turns_pos / turns_vel if turns_vel else float("nan")
        unit = m.units["velocity"]
        if abs(f - 1) <= 0.03:
            if unit in ("rpm", "rps"):
                cpr = d_counts / (v_mean * dt * m.gear_ratio)
                detail = f"{cpr:.0f} counts per motor revolution measured (map: {m.counts_per_rev})"
            else:
                detail = "position and velocity agree (both in counts: counts_per_rev is not measurable here)"
            self.add("scaling", "position and velocity units agree", "PASS", detail)
        else:
            if unit in ("rpm", "rps"):
                cpr = int(nice(m.counts_per_rev * f))             # a measurement: snapped
                self.fixed["counts_per_rev"] = cpr
                detail = (f"the position moved {turns_pos:.4f} turns while velocity_actual integrates to "
                          f"{turns_vel:.4f} (factor {f:.3f}): the encoder gives {cpr} counts per motor revolution, "
                          f"the map says {m.counts_per_rev} (if {m.counts_per_rev} is the encoder's datasheet value, "
                          f"units.velocity_scale should be {nice(m.units['velocity_scale'] * f):g} instead)")
            else:
                vs = nice(m.units["velocity_scale"] * f)
                self.fixed.setdefault("units", {})["velocity_scale"] = float(f"{vs:.6g}")
                detail = (f"the position moved {turns_pos:.4f} turns while velocity_actual integrates to "
                          f"{turns_vel:.4f} (factor {f:.3f}): units.velocity_scale should be {vs:g}")
            self.add("scaling", "position and velocity units agree", "FAIL", detail)
        if fe:
            worst = max(abs(x) for x in fe)
            st = "PASS" if worst <= 0.01 else "WARN"
            self.add("following_error", "following error while jogging", st,
                     f"max {worst:.5f} turns ({worst * 360:.2f} deg) at {v} turns/s"
                     + ("" if st == "PASS" else ": tune the drive's position/velocity loop (> 0.01 turns)"))
        else:
            self.add("following_error", "following error while jogging", "INFO", "no following_error register")

    async def check_quick_stop(self) -> None:
        c = self.client
        v = self.jog_rps
        t0 = time.monotonic()
        p0 = await c.read("position_actual")
        await c._write_raw("controlword", M.CW_QUICK_STOP)
        states = []
        deadline = t0 + v / c.map.quick_stop_decel_rps2 / self.time_scale + 2.0
        stopped = None
        while time.monotonic() < deadline:
            s = await c.read_status()
            states.append(s.state)
            if abs(s.velocity_rps) <= c.map.standstill_rps and s.state != M.QUICK_STOP_ACTIVE:
                stopped = s
                break
            await asyncio.sleep(0.01)
        if stopped is None:
            self.add("quick_stop", "quick stop (controlword 0x02)", "FAIL",
                     f"not at standstill {deadline - t0:.1f} s after quick stop (states {sorted(set(states))})")
            return
        dt = time.monotonic() - t0
        dist = stopped.turns - p0
        ok = M.QUICK_STOP_ACTIVE in states or stopped.state == M.SWITCH_ON_DISABLED
        self.add("quick_stop", "quick stop (controlword 0x02)", "PASS" if ok else "FAIL",
                 f"standstill in {dt * 1000:.0f} ms, {dist:+.5f} turns, state '{stopped.state}'"
                 + ("" if ok else " (expected 'quick stop active', then 'switch on disabled')"))

    async def check_watchdog(self) -> None:
        c = self.client
        await c.fault_reset()
        await c.enable()
        dmap = c.map
        await c.close()                          # the host goes quiet with the drive enabled at standstill
        t0 = time.monotonic()
        await asyncio.sleep(self.watchdog_wait_s)
        self.client = self._client(dmap)
        await self.client.connect()
        sw, st = await self.client._state_now()
        quiet = time.monotonic() - t0
        if sw & M.SW_FAULT:
            code = await self.client._read_reg("error_code") if "error_code" in dmap.registers else None
            self.add("watchdog", "the drive faults when the host goes quiet", "PASS",
                     f"in fault after {quiet:.1f} s without requests"
                     + (f" (error code 0x{code:04X})" if code is not None else ""))
            await self.client.fault_reset()
        else:
            self.add("watchdog", "the drive faults when the host goes quiet", "FAIL",
                     f"still '{st}' after {quiet:.1f} s without Modbus requests: set the drive's communication-loss "
                     f"timeout (vendor parameter) to about 1 s so a dead host stops the arm (DRIVES.md)")

    def check_unmeasurable(self) -> None:
        m = self.map
        what = ["gear_ratio"]
        if m.units["velocity"] not in ("rpm", "rps"):
            what.append("counts_per_rev")
        self.add("by_eye", "what the drive cannot tell", "INFO",
                 f"{' and '.join(what)} {'cancel' if len(what) > 1 else 'cancels'} out between commands and readings: "
                 f"jog one turn "
                 f"(1/{self.jog_rps:g} s at {self.jog_rps} turns/s) and check the arm made exactly one revolution")

    # ------------------------------------------------------------------ suggestions
    def fixed_text(self) -> str:
        """The map file's text with every correction found (the text itself when there are none)."""
        new = self.text
        for key in ("word_order", "counts_per_rev"):
            if self.fixed.get(key) != self.data.get(key):
                new = re.sub(rf"(?m)^({key}:\s*)(\S+)", lambda mt: mt.group(1) + str(self.fixed[key]), new, count=1)
        vs_new = self.fixed.get("units", {}).get("velocity_scale")
        if vs_new is not None and vs_new != self.data.get("units", {}).get("velocity_scale"):
            if re.search(r"(?m)^\s+velocity_scale:", new):
                new = re.sub(r"(?m)^(\s+velocity_scale:\s*)(\S+)", lambda mt: mt.group(1) + f"{vs_new:g}", new,
                             count=1)
            else:
                new = re.sub(r"(?m)^(\s+)(velocity:\s*\S+.*)$",
                             lambda mt: f"{mt.group(1)}{mt.group(2)}\n{mt.group(1)}velocity_scale: {vs_new:g}", new,
                             count=1)
        return new

    def diff(self) -> str:
        """The corrections found, as a unified diff of the map file ('' when there are none)."""
        new = self.fixed_text()
        if new == self.text:
            return ""
        name = str(self.path)
        return "".join(difflib.unified_diff(self.text.splitlines(True), new.splitlines(True), name, name + " (fixed)"))


def table(findings: list[Finding]) -> str:
    w = max(len(f.name) for f in findings)
    out = [f"{'check':{w}}  result  detail", "-" * (w + 60)]
    out += [f"{f.name:{w}}  {f.status:6}  {f.detail}" for f in findings]
    n = counts((f.status for f in findings), ("PASS", "FAIL", "WARN", "SKIP"))
    out.append(f"{n['PASS']} passed, {n['FAIL']} failed, {n['WARN']} warnings, {n['SKIP']} skipped")
    return "\n".join(out)


def exit_code(findings: list[Finding]) -> int:
    return verdict_exit_code(f.status for f in findings)
