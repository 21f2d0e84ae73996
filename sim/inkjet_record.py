"""The simulated inkjet driver's witness: what it fired, line by line, kept apart from the board it watches.

:class:`FiringRecord` is what a test judges a print by (``InkjetSim.status()["record"]``, ``fired_ranges()``,
``fired_levels()``, the revolution PNGs): every fired line in firing order, and per job id the lines fired
(sorted, merged ranges), the firings (a line fired twice counts twice) and the lines fired twice, a section
per board boot, and with ``record_dir`` ``printed/rev_NNNNN.png`` per completed revolution (x = line k,
y = N-1-j, level 0 white .. max level black, mode "L"), written in a thread and merged into the file on disk
when a revolution written partially fires on later (a resume). It holds no board state: the board passes
the job (its CONFIGURE) in, so the record can be tested with no link, no clock and no encoder.
"""
from __future__ import annotations

import asyncio
import bisect
import logging
import os
import threading
from pathlib import Path

import numpy as np

log = logging.getLogger("helixsim.inkjet")
NO_LINE = -(2 ** 31)          # PROTOCOL.md: the last_fired of a board that fired nothing


class FiringRecord:
    """Fired lines of one simulated board (see the module docstring)."""

    def __init__(self, record_dir=None, keep_levels: bool | None = None):
        self.record_dir = Path(record_dir) if record_dir else None
        self.keep_levels = (self.record_dir is not None) if keep_levels is None else bool(keep_levels)
        self._fired = []                   # [first_line, last_line] ranges in firing order (merged)
        self._fired_levels = []            # (first_line, levels view) when keep_levels
        self._rev_parts: dict[int, list] = {}
        self.key = None                    # (job_id, nozzles, lines_per_rev, bpp) the job record belongs to
        self._ranges: list[list[int]] = []       # lines fired in this job: sorted, disjoint [first, last]
        self._revs_on_disk: set[int] = set()     # revolutions of this job with a PNG written (merge into it)
        self._rev_last_write: dict[int, tuple] = {}  # rev -> (threading.Event, [ok]) of its latest PNG write
        self.lines_fired_twice = 0         # lines fired again in the same job (a host fault; must stay 0)
        self.firings = 0                   # line firings in this job's record (repeats counted)
        self.twice = 0                     # of them, lines fired again in this job
        self.pngs_written = []
        self.png_tasks = set()
        self._boot_sections: list[dict] = []     # one per reboot: the boot that ended, what it fired of the job
        self._boot_firings0 = 0                  # firings when this boot began

    # ------------------------------------------------------------------ the board's calls
    def start_job(self, key) -> None:
        """A CONFIGURE was taken: the same key (job id and geometry) continues the job's record (a resume),
        another starts a fresh one."""
        if key != self.key:
            self.key = key
            self._ranges = []
            self._revs_on_disk = set()
            self.firings = self.twice = 0

    def boot_ended(self, boot_id: int, last_fired: int) -> None:
        """The board rebooted: close the section of the boot that ended."""
        self._boot_sections.append({"key": self.key, "boot_id": boot_id,
                                    "firings": int(self.firings - self._boot_firings0),
                                    "last_fired": None if last_fired == NO_LINE else int(last_fired)})
        self._boot_firings0 = self.firings

    def record(self, job, a: int, lv: np.ndarray) -> None:
        """Lines a .. a + len(lv) - 1 of ``job`` (its Configure) fired with levels ``lv`` (count, N)."""
        last = a + lv.shape[0] - 1
        again = self._mark_fired(a, last)
        self.firings += lv.shape[0]
        if again:
            self.lines_fired_twice += again
            self.twice += again
            log.error("job %s: %d of lines %d..%d had fired before in this job (fired twice; the host resumed "
                      "before last_fired + 1)", job.job_id if job else None, again, a, last)
        if self._fired and self._fired[-1][1] == a - 1:
            self._fired[-1][1] = last
        else:
            self._fired.append([a, last])
        if self.keep_levels:
            self._fired_levels.append((a, lv))
        if self.record_dir is not None:
            L = job.lines_per_rev
            a0 = a
            while a <= last:
                n = a // L
                e = min(last, (n + 1) * L - 1)
                self._rev_parts.setdefault(n, []).append((a - n * L, lv[a - a0:e - a0 + 1]))
                if e == (n + 1) * L - 1:
                    self._write_rev(job, n)
                a = e + 1

    def finish(self, job) -> None:
        """The job ended, was aborted or is configured again: write its partial revolutions."""
        for n in sorted(self._rev_parts):
            self._write_rev(job, n)

    @property
    def pngs_pending(self) -> int:
        return len(self.png_tasks) + len(self._rev_parts)

    async def settle(self) -> None:
        """Wait for the PNG writes in flight."""
        if self.png_tasks:
            await asyncio.gather(*self.png_tasks, return_exceptions=True)

    # ------------------------------------------------------------------ what a test reads
    def summary(self, job, boot_id: int, last_fired: int, max_ranges: int = 64) -> dict:
        """The current job's record: what this driver fired, each line once or not."""
        R, key = self._ranges, self.key
        job = job if job is not None and key and job.job_id == key[0] else None
        return {"job_id": key[0] if key else None,
                "codec": int(job.codec) if job is not None else None,
                "lines": int(sum(b - a + 1 for a, b in R)), "firings": int(self.firings),
                "fired_twice": int(self.twice), "ranges": [[int(a), int(b)] for a, b in R[:max_ranges]],
                "ranges_count": len(R), "boot_id": boot_id,
                "boots": [{k: v for k, v in b.items() if k != "key"} for b in self._boot_sections
                          if b["key"] == key and key is not None]
                + [{"boot_id": boot_id, "firings": int(self.firings - self._boot_firings0),
                    "last_fired": None if last_fired == NO_LINE else int(last_fired)}]}

    def fired_ranges(self) -> list[tuple[int, int]]:
        """Fired absolute lines as merged [first, last] ranges, in firing order."""
        return [tuple(r) for r in self._fired]

    def fired_lines(self) -> np.ndarray:
        """Every fired absolute line, in firing order (int64)."""
        if not self._fired:
            return np.zeros(0, np.int64)
        return np.concatenate([np.arange(a, b + 1, dtype=np.int64) for a, b in self._fired])

    def fired_levels(self, nozzles: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(lines int64 (K,), levels uint8 (K, N)) of every fired line (needs keep_levels=True)."""
        if not self._fired_levels:
            return np.zeros(0, np.int64), np.zeros((0, nozzles), np.uint8)
        lines = np.concatenate([np.arange(a, a + lv.shape[0]) for a, lv in self._fired_levels])
        return lines, np.concatenate([lv for _, lv in self._fired_levels])

    # ------------------------------------------------------------------ inside
    def _mark_fired(self, a: int, b: int) -> int:
        """Add lines a..b to the job's fired ranges; returns how many of them had fired before in this job."""
        R = self._ranges
        if not R or R[-1][1] < a - 1:
            R.append([a, b])                        # the usual case: firing moves forward
            return 0
        i = max(bisect.bisect_right(R, a, key=lambda r: r[0]) - 1, 0)
        j, lo, hi, again = i, a, b, 0
        while j < len(R) and R[j][0] <= b + 1:
            s, e = R[j]
            if e >= a - 1:
                again += max(0, min(e, b) - max(s, a) + 1)
                lo, hi = min(lo, s), max(hi, e)
                j += 1
            elif j == i:
                i = j = j + 1                       # R[i] ends before a: not touched
            else:
                break
        R[i:j] = [[lo, hi]]
        return again

    def _write_rev(self, job, n: int):
        parts = self._rev_parts.pop(n, None)
        if not parts or job is None:
            return
        path = self.record_dir / "printed" / f"rev_{n:05d}.png"
        maxlev = (1 << job.bits_per_pixel) - 1
        merge = n in self._revs_on_disk             # written before in this job: merge into that file
        self._revs_on_disk.add(n)
        prev = self._rev_last_write.get(n)          # writes of one revolution run in order, each after the last
        done, ok = threading.Event(), [False]
        self._rev_last_write[n] = (done, ok)

        def work():
            from PIL import Image

            from helixhost.wire.recpng import write_grey_png
            try:
                img = None
                if prev is not None:
                    prev[0].wait()                  # submitted earlier to the same FIFO pool: running or done
                if merge and (prev is None or prev[1][0]):
                    try:
                        old = np.asarray(Image.open(path))
                        if old.shape == (job.nozzles, job.lines_per_rev):
                            img = old.copy()
                        else:
                            log.error("%s is %s, not %s: the earlier part of this revolution is lost", path,
                                      old.shape, (job.nozzles, job.lines_per_rev))
                    except OSError as e:
                        log.error("cannot read %s to merge into it (%s): the earlier part of this revolution "
                                  "is lost", path, e)
                if img is None:
                    img = np.full((job.nozzles, job.lines_per_rev), 255, np.uint8)
                for k0, lv in parts:
                    grey = (255 - (lv.astype(np.uint16) * 255) // maxlev).astype(np.uint8)
                    img[:, k0:k0 + lv.shape[0]] = grey.T[::-1]
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(".tmp.png")
                write_grey_png(tmp, img)            # the host's writer of sliced/ (the same pixels, the same bytes)
                os.replace(tmp, path)
                ok[0] = True
                return str(path)
            finally:
                done.set()

        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            self.pngs_written.append(work())
            return
        fut = asyncio.ensure_future(loop.run_in_executor(None, work))
        self.png_tasks.add(fut)
        fut.add_done_callback(lambda f: (self.png_tasks.discard(f),
                                         self.pngs_written.append(f.result()) if not f.exception() else
                                         log.error("cannot write %s: %s", path, f.exception())))
