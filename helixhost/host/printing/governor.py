"""The speed governor: lookahead and link budget -> the arm's speed factor (<= 1 of print speed).

The arm must never reach a line the driver does not hold. The governor slows the arm BEFORE the
lookahead (lines buffered in the driver + encoded and waiting) runs out, raises it again when it has
recovered, caps it at what the workers sustain, and, feed-forward, at the speed where the link still
delivers every block not yet sent before the arm reaches its first line.

No I/O here: the controller measures (drive state, driver report, pipeline) and applies the factor.
"""
from __future__ import annotations

import numpy as np

from .base import block_range
from .segment import Segment


class RateMeter:
    """The arm's observed line rate, lines per wall second (an EMA over drive samples >= 50 ms apart).

    Independent of the simulator's time scale. ``value`` lasts across segments; :meth:`restart` forgets
    the previous sample at the start of a segment (the arm stood still in between).

    A step of the position that the drive's own velocity does not explain (an encoder glitch, a re-homed
    count) is no travel: taken as travel, a one-turn jump read the rate 10-40 times too high, and the sync
    window built on the segment's peak rate grew wider than the turn: the desync it should catch passed
    (CI, stop 26). The host does not know the time scale (a simulator's, or 1), so the meter learns it:
    ``k``, wall lines per second per drive turn per second, from the samples it takes. Once known, an
    interval whose rate lies off ``k`` x the drive's mean velocity by more than half (plus 0.05 turn over
    the interval, for standstill and stamping jitter) is a jump: the meter takes the sample as its new
    reference and keeps its rate and ``k``; three such intervals in a row are not a jump but a wrong ``k``
    (learned anew from the third)."""

    #: an interval off the drive's velocity by more than this share (plus JUMP_TURNS) is a jump
    JUMP_SHARE = 0.5
    JUMP_TURNS = 0.05

    def __init__(self, lines_per_rev: int):
        self.lines_per_rev = int(lines_per_rev)
        self.value = 0.0
        self.prev = None                                 # the reference sample (t_host, turns[, velocity_rps])
        self.k: float | None = None                      # wall lines/s per drive turn/s (L x the time scale)
        self.jumps = 0                                   # intervals taken as a jump, not travel
        self._in_row = 0                                 # ... in a row: 3 say k is wrong, not the drive

    def restart(self) -> None:
        self.prev = None

    def observe(self, st) -> float:
        """Feed one drive sample (``t_host``, ``turns``, ``velocity_rps`` if known; None is ignored); returns
        the rate."""
        if st is None:
            return self.value
        prev = self.prev
        if prev is None:
            self.prev = st
            return self.value
        dt = st.t_host - prev.t_host
        if dt <= 0.05:
            return self.value
        self.prev = st
        r = (st.turns - prev.turns) * self.lines_per_rev / dt
        v0, v1 = getattr(prev, "velocity_rps", None), getattr(st, "velocity_rps", None)
        vbar = None if v0 is None or v1 is None else 0.5 * (v0 + v1)
        if vbar is not None and self.k is not None:
            expect = self.k * vbar
            if abs(r - expect) > self.JUMP_SHARE * abs(expect) + self.JUMP_TURNS * self.lines_per_rev / dt:
                self._in_row += 1
                if self._in_row < 3:
                    self.jumps += 1
                    return self.value
                self.k = None                # a jump is one interval; three in a row: k was learned wrong
        self._in_row = 0
        self.value = r if self.value == 0 else 0.7 * self.value + 0.3 * r
        if vbar is not None and abs(vbar) > 1e-3 and r * vbar > 0:
            k = r / vbar
            self.k = k if self.k is None else 0.8 * self.k + 0.2 * k
        return self.value


def production_rate(pipe, workers: int, lines_per_rev: int) -> float:
    """Lines per wall second the workers produce (from their wall time per revolution); 0 = not known yet."""
    if pipe is None or pipe.revs_done == 0 or pipe.worker_wall_s <= 0:
        return 0.0
    per_rev = pipe.worker_wall_s / pipe.revs_done
    return workers * lines_per_rev / per_rev


class SpeedGovernor:
    """Decides the speed factor; see the module docstring. Thresholds are class attributes."""

    #: lookahead marks in wall seconds of printing at the current speed
    LOW_WATER_S = 0.6
    HIGH_WATER_S = 1.5
    #: share of the nominal byte rate (baud / 10) left for line data after framing, acks and status
    LINK_EFFICIENCY = 0.8

    def __init__(self, lines_per_rev: int, print_rps: float, baudrate: int, lookahead_revs: int,
                 speed_margin: float):
        self.lines_per_rev = int(lines_per_rev)
        self.print_rps = float(print_rps)
        self.baudrate = int(baudrate)
        self.lookahead_revs = int(lookahead_revs)
        self.speed_margin = float(speed_margin)

    # ------------------------------------------------------------------ the link budget
    def link_rate(self, seg: Segment, st, wall_rate: float) -> float | None:
        """Bytes per wall second the link can carry: LINK_EFFICIENCY x baudrate / 10, times the time
        scale observed from the drive (wall turns per second over the drive's reported velocity: 1 on
        a real machine, X on a simulator running X times faster). None until the arm moves."""
        if st is not None and abs(st.velocity_rps) > 0.05 * self.print_rps and wall_rate > 0:
            ts = wall_rate / (abs(st.velocity_rps) * self.lines_per_rev)
            if 1e-3 < ts < 1e4:
                old = seg.ts_est
                seg.ts_est = ts if old is None else 0.8 * old + 0.2 * ts
        ts = seg.ts_est
        if ts is None:
            return None
        return self.LINK_EFFICIENCY * self.baudrate / 10.0 * ts

    def link_limit(self, seg: Segment, st, wall_rate: float, full_rate: float, now: float,
                   next_rev=None) -> float | None:
        """Feed-forward: the largest speed factor at which the link delivers every block not yet sent
        (of the revolution in hand and ``next_rev``, the next one ready) before the arm reaches its
        first line. None: no limit known."""
        B = self.link_rate(seg, st, wall_rate)
        if B is None or st is None or seg.firsts is None or full_rate <= 0:
            return None
        L = self.lines_per_rev
        i = seg.idx
        firsts, cum = seg.firsts[i:], seg.cum[i:] - (seg.cum[i - 1] if i > 0 else 0)
        if next_rev is not None:
            f2 = np.array([block_range(b)[0] for b in next_rev.blocks[:400]], dtype=np.int64)
            c2 = np.cumsum([getattr(b, "nbytes", 0) + 16 for b in next_rev.blocks[:400]], dtype=np.int64)
            firsts = np.concatenate([firsts, f2])
            cum = np.concatenate([cum, c2 + (cum[-1] if len(cum) else 0)])
        if not len(firsts):
            return None
        arm = st.turns * L + wall_rate * max(0.0, now - st.t_host)
        ahead = firsts - arm
        # only blocks still to send: seg.idx stays on the last block of a revolution once it is sent
        # (the sender then waits for the next one), and a sent block needs no link time
        ok = (ahead > 0) & (firsts >= seg.sent_to)
        if not ok.any():
            return None
        v = ahead[ok] / (cum[ok] / B + 0.15)
        return float(v.min() / full_rate)

    # ------------------------------------------------------------------ the decision
    def target(self, factor: float, wall_rate: float, remaining: int, ahead: int, buffered: int, free: int,
               production: float, link_cap: float | None) -> float:
        """The speed factor to run at, from the current ``factor``, the observed ``wall_rate`` (lines/s,
        > 1), the lines ``remaining`` to the job's end, the lookahead ``ahead`` (lines), the driver's
        ``buffered`` and ``free`` lines, the workers' ``production`` (lines/s, 0 = unknown) and the
        link's cap (:meth:`link_limit`)."""
        rate = wall_rate
        if ahead >= remaining:                       # everything to the end is ready
            target = 1.0 if factor < 1.0 and ahead >= remaining else factor
        else:
            secs = ahead / rate
            full_rate = rate / max(factor, 1e-3)      # wall lines/s at factor 1
            buf_cap = buffered + free
            cap_s = (buf_cap + self.lookahead_revs * self.lines_per_rev) / full_rate
            low = min(self.LOW_WATER_S, 0.4 * cap_s)
            high = min(self.HIGH_WATER_S, 0.75 * cap_s)
            sustain = self.speed_margin * production / full_rate if production > 0 else None
            # the driver's own buffer: if it drains while data is ready, the link/sender is the
            # bottleneck (a busy CPU): slow down as well
            buf_low = min(0.3, 0.35 * buf_cap / full_rate) if buf_cap else 0.0
            starving = buffered / rate < buf_low
            target = factor
            if starving and secs >= low:
                target = max(0.05, factor * 0.75)
            elif secs < low:
                want = sustain if sustain is not None else factor * 0.7
                target = max(0.05, min(factor * 0.8, want))
            elif factor < 1.0:
                up = min(1.0, factor * 1.15)
                if sustain is not None:
                    up = min(up, max(factor, sustain))
                # raise only if the lookahead and the driver's buffer last at the raised speed too
                if ahead / (full_rate * up) > high and buffered / (full_rate * up) > 2 * buf_low:
                    target = up
        if link_cap is not None:
            cap = max(0.05, min(1.0, 0.85 * link_cap))
            if cap < target:
                target = cap if cap < factor * 0.97 or target <= factor else factor
        return target

    @staticmethod
    def changes(target: float, factor: float) -> bool:
        """Is ``target`` worth a new velocity command (hysteresis of 0.02; back to full speed exactly)?"""
        return abs(target - factor) > 0.02 or (target == 1.0 and factor != 1.0)
