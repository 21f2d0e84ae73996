"""The simulated drive's motor: a profile velocity reference, evaluated exactly at any simulated time
(:class:`helixsim.drive.DriveSim` is its CiA 402 front; the servo delay and the encoder are applied there)."""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass


@dataclass
class _Seg:
    t0: float      # simulated start time
    p0: float      # reference position (turns) at t0
    v0: float      # reference velocity (turns/s) at t0
    a: float       # constant acceleration over the segment (turns/s^2)


class MotorModel:
    """Piecewise-constant-acceleration velocity reference, evaluated exactly at any simulated time.

    ``command(t, v_target, accel)`` replans from time t; ``ref(t) -> (position, velocity)``.
    Segments older than ``history_s`` before the newest command are dropped."""

    def __init__(self, history_s: float = 5.0):
        self.segs: list[_Seg] = [_Seg(0.0, 0.0, 0.0, 0.0)]
        self.starts = [0.0]
        self.history_s = history_s
        self.v_target = 0.0
        self.t_reach = 0.0

    def ref(self, t: float) -> tuple[float, float]:
        i = max(0, bisect.bisect_right(self.starts, t) - 1)
        s = self.segs[i]
        dt = max(0.0, t - s.t0)
        return s.p0 + s.v0 * dt + 0.5 * s.a * dt * dt, s.v0 + s.a * dt

    def command(self, t: float, v_target: float, accel: float) -> None:
        p, v = self.ref(t)
        i = bisect.bisect_right(self.starts, t)
        del self.segs[i:], self.starts[i:]
        dv = v_target - v
        if abs(dv) > 1e-12 and accel > 0:
            dur = abs(dv) / accel
            self._add(_Seg(t, p, v, math.copysign(accel, dv)))
            t1 = t + dur
            self._add(_Seg(t1, p + v * dur + 0.5 * math.copysign(accel, dv) * dur * dur, v_target, 0.0))
            self.t_reach = t1
        else:
            self._add(_Seg(t, p, v_target if accel > 0 else v, 0.0))
            self.t_reach = t
        self.v_target = v_target
        cut = bisect.bisect_right(self.starts, t - self.history_s) - 1
        if cut > 0:
            del self.segs[:cut], self.starts[:cut]

    def _add(self, seg: _Seg) -> None:
        self.segs.append(seg)
        self.starts.append(seg.t0)

    def shift(self, dp: float) -> None:
        """Move every reference position by ``dp`` (a change of coordinates: zeroing)."""
        for s in self.segs:
            s.p0 += dp
