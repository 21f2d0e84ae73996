"""Drive maps (``config/drives/<name>.yaml``, documented in ``firmware_protocol/DRIVES.md``): everything that
differs between drives (registers, data types, word order, units and scaling, limits, zeroing) as data,
loaded and checked by :meth:`DriveMap.load`; raw register words <-> values."""
from __future__ import annotations

import os
from dataclasses import dataclass, replace

from ..config import Section, load_yaml_section, resolve_profile, available_profiles
from .cia402 import HOMING_CURRENT_POSITION
from .errors import DriveLimitError

# ----------------------------------------------------------------------------------------------
# Drive maps
# ----------------------------------------------------------------------------------------------

DATA_TYPES = {"u16": (1, False), "i16": (1, True), "u32": (2, False), "i32": (2, True)}

# register name -> (physical kind, access) ; kind decides the unit conversion
REGISTER_KINDS = {
    "controlword": ("raw", "rw"),
    "statusword": ("raw", "r"),
    "modes_of_operation": ("raw", "rw"),
    "modes_display": ("raw", "r"),
    "error_code": ("raw", "r"),
    "position_actual": ("position", "r"),
    "velocity_actual": ("velocity", "r"),
    "following_error": ("position", "r"),
    "target_velocity": ("velocity", "rw"),
    "profile_acceleration": ("acceleration", "rw"),
    "profile_deceleration": ("acceleration", "rw"),
    "quick_stop_deceleration": ("acceleration", "rw"),
    "homing_method": ("raw", "rw"),
    "home_offset": ("position", "rw"),
    "position_preset": ("position", "rw"),
}
REQUIRED_REGISTERS = ("controlword", "statusword", "position_actual", "velocity_actual", "target_velocity",
                      "profile_acceleration", "profile_deceleration", "quick_stop_deceleration")

# unit -> lead-screw-independent factor to *motor* revolutions (per s, per s^2); "counts" uses counts_per_rev
POSITION_UNITS = ("counts",)
VELOCITY_UNITS = {"counts_per_s": None, "rpm": 1 / 60.0, "rps": 1.0}
ACCEL_UNITS = {"counts_per_s2": None, "rpm_per_s": 1 / 60.0, "rps2": 1.0}


_LOADED: dict = {}   # (real path, mtime_ns, size) -> DriveMap parsed from it (DriveMap.load)


@dataclass(frozen=True)
class Register:
    """One mapped drive register.

    ``address`` is the 0-based Modbus register address (mbpoll's reference number is address + 1);
    ``table`` is "holding" (function codes 3/6/16) or "input" (function code 4); ``words`` 1 or 2.
    """
    name: str
    object_index: int         # CiA 402 object (e.g. 0x6041), for messages
    address: int
    table: str
    data: str
    kind: str
    access: str

    @property
    def words(self) -> int:
        return DATA_TYPES[self.data][0]

    @property
    def signed(self) -> bool:
        return DATA_TYPES[self.data][1]

    def describe(self) -> str:
        return (f"register 0x{self.object_index:04X} {self.name.replace('_', ' ')} "
                f"({self.table} register at address {self.address}, {self.data})")


@dataclass
class DriveMap:
    """A drive's register map and units, from ``config/drives/<name>.yaml``.

    Conversions (all vectorisable over numpy arrays as well as scalars):
    ``raw * position_factor`` = lead-screw turns; ``raw * velocity_factor`` = turns/s;
    ``raw * accel_factor`` = turns/s^2.
    """
    name: str
    description: str
    source: str
    word_order: str                 # "big" (high word first) or "little" (low word first)
    counts_per_rev: int             # encoder counts per motor revolution
    gear_ratio: float               # motor revolutions per lead-screw turn
    position_factor: float
    velocity_factor: float
    accel_factor: float
    max_speed_rps: float
    max_accel_rps2: float
    default_accel_rps2: float
    quick_stop_decel_rps2: float
    standstill_rps: float
    zero_method: str                # "homing" or "preset"
    homing_method: int
    registers: dict
    units: dict

    @classmethod
    def load(cls, name_or_path: "str | os.PathLike | DriveMap" = "generic-cia402") -> "DriveMap":
        """Load a shipped map by name or a YAML file by path (a DriveMap is returned as it is)."""
        if isinstance(name_or_path, DriveMap):
            return name_or_path
        path = resolve_profile("drives", name_or_path)
        try:
            st = os.stat(path)
            key = (os.path.realpath(path), st.st_mtime_ns, st.st_size)
        except OSError:
            key = None                      # load_yaml_section says what is wrong with the path
        m = _LOADED.get(key) if key else None
        if m is None:
            m = cls.from_section(load_yaml_section(path))
            if key:
                _LOADED[key] = m
        # a DriveClient is made on the event loop (at every reconnect): the YAML is parsed once per file version
        # (15-30 ms CPU each time before); each caller gets its own dicts (the Registers are frozen)
        return replace(m, registers=dict(m.registers), units=dict(m.units))

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> "DriveMap":
        return cls.from_section(Section(data, source))

    @staticmethod
    def available() -> list[str]:
        return available_profiles("drives")

    @classmethod
    def from_section(cls, sec: Section) -> "DriveMap":
        name = sec.getstr("name")
        description = sec.getstr("description", "")
        word_order = sec.getchoice("word_order", {"high_word_first": "big", "low_word_first": "little"})
        cpr = sec.getint("counts_per_rev", minval=1, maxval=1 << 30)
        gear = sec.getfloat("gear_ratio", 1.0, above=0.0, maxval=10_000.0)
        u = sec.getsection("units")
        pos_unit = u.getstr("position", "counts", choices=POSITION_UNITS)
        pos_scale = u.getfloat("position_scale", 1.0, above=0.0)
        vel_unit = u.getstr("velocity", choices=list(VELOCITY_UNITS))
        vel_scale = u.getfloat("velocity_scale", 1.0, above=0.0)
        acc_unit = u.getstr("acceleration", choices=list(ACCEL_UNITS))
        acc_scale = u.getfloat("acceleration_scale", 1.0, above=0.0)
        lim = sec.getsection("limits")
        vmax = lim.getfloat("max_speed_rps", above=0.0, maxval=1000.0)
        amax = lim.getfloat("max_accel_rps2", above=0.0, maxval=100_000.0)
        adef = lim.getfloat("default_accel_rps2", min(1.0, amax), above=0.0, maxval=amax)
        aqs = lim.getfloat("quick_stop_decel_rps2", amax, above=0.0, maxval=100_000.0)
        still = lim.getfloat("standstill_rps", 0.002, above=0.0, maxval=1.0)
        z = sec.getsection("zero")
        zmethod = z.getstr("method", choices=["homing", "preset"])
        hmethod = z.getint("homing_method", 35, minval=-128, maxval=127)
        if zmethod == "homing" and hmethod not in HOMING_CURRENT_POSITION:
            raise z.error("homing_method", f"zeroing homes on the current position: method 35 (DSP 402) or 37 "
                                           f"(IEC 61800-7-201), got {hmethod}")
        regs_sec = sec.getsection("registers")
        registers: dict[str, Register] = {}
        for rname in regs_sec.keys():
            if rname not in REGISTER_KINDS:
                regs_sec.get(rname)
                raise regs_sec.error(rname, f"unknown register name; known: {', '.join(REGISTER_KINDS)}")
            r = regs_sec.getsection(rname)
            kind, access = REGISTER_KINDS[rname]
            addr = r.getint("address", minval=0, maxval=65535)
            obj = r.getint("object", addr if addr >= 0x1000 else 0, minval=0, maxval=0xFFFF)
            table = r.getstr("type", "holding", choices=["holding", "input"])
            data = r.getstr("data", choices=list(DATA_TYPES))
            if access == "rw" and table == "input":
                raise r.error("type", f"{rname} is written by the host, so it must be a holding register "
                                      f"(input registers are read-only)")
            reg = Register(rname, obj, addr, table, data, kind, access)
            if addr + reg.words - 1 > 65535:
                raise r.error("address", f"{rname} ({reg.words} words) runs past address 65535")
            registers[rname] = reg
        sec.check_unused()
        missing = [r for r in REQUIRED_REGISTERS if r not in registers]
        if zmethod == "homing":
            missing += [r for r in ("modes_of_operation", "homing_method", "home_offset") if r not in registers]
        else:
            missing += [r for r in ("position_preset",) if r not in registers]
        if missing:
            raise sec.error("registers", f"missing register(s) {', '.join(missing)} (needed for profile velocity "
                                         f"and zero.method {zmethod!r}); see firmware_protocol/DRIVES.md")
        # overlapping registers within one table are a typo
        spans = sorted((r.table, r.address, r.address + r.words, r.name) for r in registers.values())
        for a, b in zip(spans, spans[1:]):
            if a[0] == b[0] and b[1] < a[2]:
                raise regs_sec.error(b[3], f"address {b[1]} overlaps {a[3]} ({a[0]} registers {a[1]}..{a[2] - 1})")
        counts_per_turn = cpr * gear
        pos_f = pos_scale / counts_per_turn
        vf = VELOCITY_UNITS[vel_unit]
        vel_f = vel_scale / counts_per_turn if vf is None else vel_scale * vf / gear
        af = ACCEL_UNITS[acc_unit]
        acc_f = acc_scale / counts_per_turn if af is None else acc_scale * af / gear
        return cls(name=name, description=description, source=sec.source, word_order=word_order,
                   counts_per_rev=cpr, gear_ratio=gear, position_factor=pos_f, velocity_factor=vel_f,
                   accel_factor=acc_f, max_speed_rps=vmax, max_accel_rps2=amax, default_accel_rps2=adef,
                   quick_stop_decel_rps2=aqs, standstill_rps=still, zero_method=zmethod, homing_method=hmethod,
                   registers=registers,
                   units={"position": pos_unit, "position_scale": pos_scale, "velocity": vel_unit,
                          "velocity_scale": vel_scale, "acceleration": acc_unit, "acceleration_scale": acc_scale})

    # -- conversions ---------------------------------------------------------------
    def factor(self, reg: "Register | str") -> float:
        """Lead-screw units (turns, turns/s, turns/s^2) per raw register LSB; 1.0 for raw registers."""
        reg = self.registers[reg] if isinstance(reg, str) else reg
        return {"position": self.position_factor, "velocity": self.velocity_factor,
                "acceleration": self.accel_factor}.get(reg.kind, 1.0)

    def to_raw(self, reg: "Register | str", value: float) -> int:
        """A physical value (turns, turns/s, turns/s^2, or the raw number) -> the register's integer value."""
        reg = self.registers[reg] if isinstance(reg, str) else reg
        raw = int(round(value / self.factor(reg)))
        bits = 16 * reg.words
        lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if reg.signed else (0, (1 << bits) - 1)
        if not lo <= raw <= hi:
            raise DriveLimitError(f"{value!r} is {raw} in {reg.describe()}, outside {lo}..{hi}; "
                                  f"check the units in {self.source}")
        return raw

    def from_raw(self, reg: "Register | str", raw: int) -> float:
        reg = self.registers[reg] if isinstance(reg, str) else reg
        return raw * self.factor(reg) if reg.kind != "raw" else raw

    def encode(self, reg: "Register | str", raw: int) -> list[int]:
        """Integer value -> register words in the map's word order."""
        reg = self.registers[reg] if isinstance(reg, str) else reg
        return _encode_words(raw, reg.data, self.word_order)

    def decode(self, reg: "Register | str", words) -> int:
        reg = self.registers[reg] if isinstance(reg, str) else reg
        return _decode_words(list(words), reg.data, self.word_order)

    def blocks(self, names) -> list[tuple[str, int, int, list[Register]]]:
        """Group registers into as few reads as possible: [(table, address, count, [registers])].

        Two registers share a read when every address between them belongs to another mapped
        register of the same table (a real drive may reject reads that touch unmapped addresses)."""
        covered = {(r.table, r.address + i) for r in self.registers.values() for i in range(r.words)}
        regs = sorted((self.registers[n] for n in names), key=lambda r: (r.table, r.address))
        out: list[list] = []
        for r in regs:
            if out and out[-1][0] == r.table and all((r.table, a) in covered
                                                     for a in range(out[-1][1] + out[-1][2], r.address)):
                b = out[-1]
                b[2] = max(b[2], r.address + r.words - b[1])
                b[3].append(r)
            else:
                out.append([r.table, r.address, r.words, [r]])
        return [tuple(b) for b in out]


def _pymodbus_dt(data: str):
    from pymodbus.client import ModbusTcpClient
    D = ModbusTcpClient.DATATYPE
    return {"u16": D.UINT16, "i16": D.INT16, "u32": D.UINT32, "i32": D.INT32}[data]


def _encode_words(raw: int, data: str, word_order: str) -> list[int]:
    from pymodbus.client import ModbusTcpClient
    return ModbusTcpClient.convert_to_registers(int(raw), _pymodbus_dt(data), word_order=word_order)


def _decode_words(words: list[int], data: str, word_order: str) -> int:
    from pymodbus.client import ModbusTcpClient
    return int(ModbusTcpClient.convert_from_registers(words, _pymodbus_dt(data), word_order=word_order))


def wrap_raw(raw: int, data: str) -> int:
    """Wrap an integer into the range of the data type (multi-turn counters wrap like the drive's do)."""
    bits = 16 * DATA_TYPES[data][0]
    raw &= (1 << bits) - 1
    if DATA_TYPES[data][1] and raw >= 1 << (bits - 1):
        raw -= 1 << bits
    return raw
