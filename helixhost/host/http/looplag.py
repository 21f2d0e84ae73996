"""The daemon-wide event-loop lag monitor: a task that sleeps ``period_s`` and records how much it overslept,
whether or not a job runs (the print engine's own meter, :class:`helixhost.host.printing.base.LoopLag`,
samples fast only with a job in hand).

* a cumulative histogram of the lag (``/metrics``: ``helixhost_event_loop_lag_seconds``, Prometheus buckets);
* a warning ``event loop blocked N ms`` once per burst, as Moonraker does: the first late wake-up of at least
  ``warn_ms`` is logged, the next ones are only counted until the loop has been on time for ``quiet_s``; the
  end of a burst of more than one says how many and the worst.
"""
from __future__ import annotations

import asyncio
import logging

from .jsonutil import cancel_and_wait

__all__ = ["LoopMonitor", "BUCKETS_S"]

log = logging.getLogger("helixhost.loop")

#: upper bounds of the histogram's buckets, in seconds (+Inf implied)
BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0)


class LoopMonitor:
    def __init__(self, period_s: float = 0.05, warn_ms: float = 100.0, quiet_s: float = 5.0):
        self.period_s, self.warn_ms, self.quiet_s = float(period_s), float(warn_ms), float(quiet_s)
        self.counts = [0] * (len(BUCKETS_S) + 1)     # per bucket (not cumulative); the last is +Inf
        self.sum_s = 0.0
        self.count = 0
        self.max_ms = 0.0
        self.blocked = 0                              # late wake-ups of at least warn_ms since start
        self.bursts = 0
        self._burst: tuple[int, float] | None = None  # (late wake-ups in the burst, worst ms)
        self._last_late = 0.0
        self._task: asyncio.Task | None = None

    def start(self) -> None:
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._run(), name="loop-monitor")

    async def stop(self) -> None:
        t, self._task = self._task, None
        await cancel_and_wait(t)

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            t0 = loop.time()
            await asyncio.sleep(self.period_s)
            now = loop.time()
            self.observe(max(0.0, now - t0 - self.period_s), now)

    def observe(self, lag_s: float, now: float) -> None:
        """Count one sample (``lag_s`` late at loop time ``now``); log the start and end of a burst."""
        i = next((k for k, b in enumerate(BUCKETS_S) if lag_s <= b), len(BUCKETS_S))
        self.counts[i] += 1
        self.sum_s += lag_s
        self.count += 1
        ms = lag_s * 1000.0
        self.max_ms = max(self.max_ms, ms)
        if ms >= self.warn_ms:
            self.blocked += 1
            self._last_late = now
            if self._burst is None:
                self.bursts += 1
                self._burst = (1, ms)
                log.warning("event loop blocked %d ms (something ran on the loop that belongs in a worker; "
                            "the print's sender, acks and drive poll waited)", round(ms))
            else:
                self._burst = (self._burst[0] + 1, max(self._burst[1], ms))
        elif self._burst is not None and now - self._last_late >= self.quiet_s:
            n, worst = self._burst
            self._burst = None
            if n > 1:
                log.warning("event loop was blocked %d times in that burst, the worst %d ms", n, round(worst))

    def histogram(self) -> tuple[list[tuple[str, int]], float, int]:
        """(cumulative [(le, count)] with "+Inf" last, sum in seconds, count) for a Prometheus histogram."""
        out, acc = [], 0
        for b, c in zip((*(repr(b) for b in BUCKETS_S), "+Inf"), self.counts):
            acc += c
            out.append((b, acc))
        return out, self.sum_s, self.count

    def snapshot(self) -> dict:
        return {"samples": self.count, "max_ms": round(self.max_ms, 3), "blocked": self.blocked,
                "bursts": self.bursts, "warn_ms": self.warn_ms}
