"""The simulated machine's one clock and its one encoder.

Every simulated device reads time from the same :class:`SimClock` and the
lead-screw position from the same :class:`Encoder`, as on the real machine
where the inkjet driver's line trigger is wired to the servo motor's encoder.

Simulated time runs ``time_scale`` times faster than wall time, so a print can
be simulated faster than real time; every rate of the simulated devices (motor
speed, line rate, link byte rate) is defined in *simulated* seconds.
"""
from __future__ import annotations

import asyncio
import time
from typing import Protocol


class SimClock:
    """Simulated seconds since start: ``(monotonic() - t0) * time_scale``."""

    def __init__(self, time_scale: float = 1.0):
        if not (time_scale > 0):
            raise ValueError(f"time_scale must be > 0, got {time_scale!r}")
        self.time_scale = float(time_scale)
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.time_scale

    def to_wall(self, sim_seconds: float) -> float:
        return sim_seconds / self.time_scale

    async def sleep(self, sim_seconds: float) -> None:
        await asyncio.sleep(max(0.0, sim_seconds) / self.time_scale)


class Encoder(Protocol):
    """Multi-turn lead-screw position, in turns (1 turn = 1 arm revolution = one layer pitch)."""

    def turns_at(self, t: float) -> float:
        """Position at simulated time ``t`` (seconds on the shared SimClock)."""
        ...


class ConstantVelocityEncoder:
    """A stand-in encoder for device tests that need motion but no drive: turns = t0_turns + rps*(t - t_start)."""

    def __init__(self, rps: float, start_turns: float = 0.0, t_start: float = 0.0):
        self.rps = float(rps)
        self.start_turns = float(start_turns)
        self.t_start = float(t_start)

    def turns_at(self, t: float) -> float:
        return self.start_turns + self.rps * (t - self.t_start)
