"""Revolutions made ready ahead of the arm, in worker processes.

The streaming event loop of :mod:`helixhost.printer` must never block, so everything
CPU-heavy for a revolution runs here, in worker processes started once per job:

    codec 1: slicer.runs(n) -> FiringPlanner drop levels (chunks of lines) -> encode_line_blocks
    codec 2: slicer.runs(n) -> encode_run_blocks (coverage runs; the driver holds the drop tile)

Each worker is initialised once with the model (a path the job store holds, or a
``trimesh.Trimesh`` in machine coordinates) and the machine profile; then
``produce(n, from_line)`` returns a :class:`RevolutionData`: the encoded, ready-to-send
LineBlocks of revolution ``n`` from absolute line ``from_line`` on (the whole revolution
by default; resume uses a later line), plus small extras: a downscaled preview of the
drop levels for the live picture and counts.  With a record dir the worker also writes
``sliced/rev_NNNNN.png`` (the drop levels the host sends, the format the simulated
driver writes to ``printed/``).  On the codec-2 path no drop levels are computed unless a
record dir is set (then they are computed from the runs and the tile, only for the PNG); the
preview is then the coverage, each nozzle group at the highest level its tile columns fire.

:class:`RevolutionPipeline` keeps at most ``lookahead_revs`` revolutions in flight or
waiting, hands them over strictly in order and reports how many lines are encoded and
waiting (the printer's lookahead).

Test-only: ``worker_delay_s`` (or the environment variable
``HELIXHOST_TEST_WORKER_DELAY_S``, read in the worker) sleeps that many wall seconds per
revolution, to starve the printer of data on purpose.
"""
from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import math
import multiprocessing
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import logging

import numpy as np

from ..geometry.machine import Machine
from .ledger_tally import tally_runs, worker_tally   # what each revolution fires (issue 23)

#: preview size (nozzle rows, line columns) of the live picture; max-pooled levels
PREVIEW_ROWS = 128
PREVIEW_COLS = 720


log = logging.getLogger("helixhost.pipeline")

class PipelineError(RuntimeError):
    """A worker failed to prepare a revolution; the message says which and why."""


class PipelineBroken(PipelineError):
    """The worker pool broke ``K`` times in a row (chaos finding 5): the job should pause, not fail; the
    pipeline has already started a fresh pool, so a resume can go on."""


@dataclass
class JobInfo:
    """What the host needs to know about a job before streaming it."""
    revolutions: range
    lines_per_rev: int
    num_nozzles: int
    bits_per_pixel: int
    bounds_mm: list            # [[xmin, ymin, zmin], [xmax, ymax, zmax]] of the sliced mesh
    parts: list = field(default_factory=list)   # [(index 1-based, label)] of the placed parts

    @property
    def first_line(self) -> int:
        """First absolute line of the job."""
        return self.revolutions.start * self.lines_per_rev

    @property
    def last_line(self) -> int:
        """Last absolute line of the job (inclusive)."""
        return self.revolutions.stop * self.lines_per_rev - 1

    @property
    def total_lines(self) -> int:
        return len(self.revolutions) * self.lines_per_rev


@dataclass
class RevolutionData:
    """One revolution, ready to send.

    ``blocks``: encoded LineBlocks covering absolute lines ``first_line`` .. ``end_line - 1``
    in order (codec ``codec``); ``preview``: uint8 (PREVIEW_ROWS', PREVIEW_COLS') max-pooled drop
    levels of the whole revolution, row 0 = outermost nozzle, column = line group; ``drops``:
    drops fired in the sent lines (None on the codec-2 path without a record dir: the host does
    not compute levels then); ``lines_with_drops`` (codec 2 without record dir: lines with
    coverage); ``covered``: covered nozzle samples in the sent lines; ``encoded_bytes`` (sum of
    the blocks' payload sizes where known); ``cpu_s``: worker CPU seconds spent on it.
    """
    n: int
    first_line: int
    end_line: int
    blocks: list
    preview: np.ndarray
    drops: int | None = 0
    lines_with_drops: int = 0
    encoded_bytes: int = 0
    codec: int = 1
    covered: int = 0
    cpu_s: float = 0.0
    wall_s: float = 0.0
    counts: object = None      # ledger_tally.RevCounts: the whole revolution's drops (issue 23, host.ledger)

    @property
    def lines(self) -> int:
        return self.end_line - self.first_line


# ---------------------------------------------------------------------------- worker side
_W: dict = {}


def _worker_init(model, machine_dict: dict, record_dir, chunk_lines: int, delay_s: float,
                 units: str | None = None, codec: int = 1, mark_texts: dict | None = None) -> None:
    """Runs once in each worker process: build the slicer and the firing planner for the job."""
    _watch_parent()
    from ..geometry import marks, slicer     # the slicer, and the parts' serial marks (issue 22)
    machine = Machine.from_dict(machine_dict, source=machine_dict.get("name", "<machine>"))
    _W.clear()
    _W["machine"] = machine
    _W["model"] = model
    _W["chunk_lines"] = int(chunk_lines)
    _W["record_dir"] = Path(record_dir) if record_dir else None
    _W["codec"] = int(codec)
    env = os.environ.get("HELIXHOST_TEST_WORKER_DELAY_S")
    _W["delay_s"] = float(env) if env else float(delay_s)
    try:
        if isinstance(model, str):
            from ..geometry.model import prepare
            pm = prepare(model, machine, **({"units": units} if units else {}))
            model, _W["prepared"] = pm.mesh, pm
            _W["part_meshes"] = list(pm.part_meshes or [model])
            _W["parts"] = [(int(p.index), str(p.label)) for p in pm.parts]
        elif machine.compensation.scales:           # a built-in model: shrink-scaled like a file (issue 14)
            from ..geometry.shrink import apply_scale
            model = apply_scale(model.copy(), machine)
        _W["mesh"] = model
        _W["slicer"] = marks.marking(slicer.HelixSlicer(model, machine), _W.get("prepared"), machine, mark_texts)
        from ..datapath import FiringPlanner
        _W["planner"] = FiringPlanner(machine)          # warm before the clock starts
        rd = _W["record_dir"]
        if rd is not None and not (rd / "model.stl").exists():
            tmp = rd / f"model.{os.getpid()}.stl"
            model.export(tmp)
            os.replace(tmp, rd / "model.stl")
    except Exception as e:      # reported by the first call instead of a broken pool
        _W["error"] = f"{type(e).__name__}: {e}"


def _watch_parent() -> None:
    """Exit when the host process dies (kill -9 leaves no orphaned workers behind): on Linux the kernel
    SIGKILLs the worker when its parent dies (prctl PR_SET_PDEATHSIG; the workers are spawned by the pool's
    submit() on the daemon's event-loop thread, which lives as long as the daemon); elsewhere, and as a
    second guard, a thread that polls the parent pid."""
    import threading
    # the pid the pool spawned us from (not getppid(): a host killed while this worker was still starting
    # has already left it to init, and the watch would then wait for init to die)
    parent = getattr(multiprocessing.parent_process(), "pid", None) or os.getppid()
    _die_with_parent(parent)

    def run():
        while True:
            time.sleep(0.5)
            if os.getppid() != parent:
                os._exit(0)
    threading.Thread(target=run, name="parent-watch", daemon=True).start()


def _die_with_parent(parent: int) -> bool:
    """PR_SET_PDEATHSIG = SIGKILL for this process (Linux; False elsewhere or when it cannot be set)."""
    import sys
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes
        import signal
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(1, int(signal.SIGKILL), 0, 0, 0) != 0:         # 1 = PR_SET_PDEATHSIG
            return False
    except (OSError, AttributeError):
        return False
    if os.getppid() != parent:              # the parent died before the call: the signal will not come
        os._exit(0)
    return True


def _slicer():
    if "error" in _W:
        raise PipelineError(f"the model cannot be sliced: {_W['error']}")
    return _W["slicer"]


def _worker_info() -> JobInfo:
    s = _slicer()
    m = _W["machine"]
    b = np.asarray(_W["mesh"].bounds, dtype=float)
    return JobInfo(revolutions=s.revolutions, lines_per_rev=m.lines_per_rev, num_nozzles=m.num_nozzles,
                   bits_per_pixel=m.bits_per_pixel, bounds_mm=b.tolist(),
                   parts=list(_W.get("parts") or [(1, "model")]))


def _excluding(s, exclusions):
    """The slicer, or one leaving the excluded parts out (helixhost.host.exclusion)."""
    if not exclusions:
        return s
    from .exclusion import ExcludingSlicer, RunFilter
    f = _W.get("run_filter")
    if f is None:
        f = _W["run_filter"] = RunFilter(_W["machine"], _W.get("part_meshes") or [_W["mesh"]])
    return ExcludingSlicer(s, f, exclusions)


def _pool_edges(total: int, parts: int) -> np.ndarray:
    """Start indices of ``min(parts, total)`` nearly equal groups of ``range(total)``."""
    parts = max(1, min(parts, total))
    return (np.arange(parts) * total) // parts


def levels_to_image(levels: np.ndarray, bits_per_pixel: int) -> np.ndarray:
    """Drop levels uint8 (L, N) -> greyscale image uint8 (N, L): x = line k, y = 0 at the outermost
    nozzle (row N-1-j), level 0 white, the highest level black, linear in between."""
    top = (1 << bits_per_pixel) - 1
    img = 255 - (levels.astype(np.uint16) * 255 // top).astype(np.uint8)
    return np.ascontiguousarray(img.T[::-1])


def image_to_levels(img: np.ndarray, bits_per_pixel: int) -> np.ndarray:
    """Inverse of :func:`levels_to_image`: image uint8 (N, L) -> levels uint8 (L, N)."""
    top = (1 << bits_per_pixel) - 1
    lv = np.rint((255 - img.astype(np.float32)) * top / 255.0).astype(np.uint8)
    return np.ascontiguousarray(lv[::-1].T)


def _block_size(b) -> int:
    nb = getattr(b, "nbytes", None)
    if isinstance(nb, int):
        return nb
    for name in ("data",):
        v = getattr(b, name, None)
        if isinstance(v, (bytes, bytearray, memoryview)):
            return len(v)
    return 0


def _write_record(n: int, levels: np.ndarray, bpp: int, exclusions=()) -> None:
    path = _W["record_dir"] / "sliced" / f"rev_{n:05d}.png"
    # re-produced after an exclusion, the picture must show it; a stale producer never overwrites (.sliced_record)
    from .sliced_record import generation, write_sliced
    write_sliced(path, levels_to_image(levels, bpp), generation(exclusions, n, _W["machine"].lines_per_rev))


def _group_top(planner, rows: np.ndarray) -> np.ndarray:
    """uint8 (groups,): the highest level any nozzle of each preview group fires in the tile (cached)."""
    key = ("group_top", len(rows))
    top = _W.get(key)
    if top is None:
        top = _W[key] = np.maximum.reduceat(planner.tile.max(axis=0), rows).astype(np.uint8)
    return top


def _coverage_preview(runs, L: int, N: int, rows: np.ndarray, cols_n: int, top: np.ndarray) -> np.ndarray:
    """Preview (groups, cols) from CSR runs without levels: a group/column cell that any run touches gets
    the group's top level. Vectorised: a difference array over groups per column."""
    offsets, start, stop = runs
    G = len(rows)
    out = np.zeros((cols_n, G), dtype=np.uint8)
    if not len(start):
        return out.T.copy()
    line = np.repeat(np.arange(L, dtype=np.int64), np.diff(offsets))
    keep = stop > start
    line, st, sp = line[keep], start[keep], stop[keep]
    col = (line * cols_n) // L
    g0 = np.searchsorted(rows, st, side="right") - 1
    g1 = np.searchsorted(rows, sp - 1, side="right") - 1
    W = G + 1
    d = np.bincount(col * W + g0, minlength=cols_n * W) - np.bincount(col * W + g1 + 1, minlength=cols_n * W)
    hit = np.cumsum(d.reshape(cols_n, W)[:, :G], axis=1) > 0
    out[hit] = np.broadcast_to(top, (cols_n, G))[hit]
    return out.T.copy()


def _produce_tile(n: int, k_from: int, t_wall: float, t_cpu: float, s=None, exclusions=()) -> RevolutionData:
    """Codec 2: the revolution's coverage runs as codec-2 blocks; no levels unless recording."""
    from ..wire import encode_run_blocks
    s = _slicer() if s is None else s
    m: Machine = _W["machine"]
    L, N, bpp = m.lines_per_rev, m.num_nozzles, m.bits_per_pixel
    base = n * L
    planner = _W["planner"]
    runs = planner.check_runs(s.runs(n), n)
    offsets, start, stop = runs
    rows = _pool_edges(N, PREVIEW_ROWS)
    cols_n = min(PREVIEW_COLS, L)
    preview = np.ascontiguousarray(_coverage_preview(runs, L, N, rows, cols_n, _group_top(planner, rows))[::-1])
    blocks = encode_run_blocks(base + k_from, runs, N, bpp, k0=k_from, k1=L)
    i0 = int(offsets[k_from])
    covered = int((stop[i0:] - start[i0:]).sum())
    per_line = np.diff(offsets[k_from:])
    lines_with = int(np.count_nonzero(per_line))
    drops = None
    if _W["record_dir"] is not None:
        full = np.empty((L, N), dtype=np.uint8)
        step = _W["chunk_lines"]
        for k0 in range(0, L, step):
            k1 = min(L, k0 + step)
            full[k0:k1] = planner.levels_from_runs(runs, n, k0, k1, checked=True)
        nz = np.count_nonzero(full[k_from:], axis=1)
        drops, lines_with = int(nz.sum()), int(np.count_nonzero(nz))
        _write_record(n, full, bpp, exclusions)
    counts = tally_runs(_W, s, n, runs, full if _W["record_dir"] is not None else None)
    delay = _W["delay_s"]
    if delay > 0:
        time.sleep(delay)
    return RevolutionData(n=n, first_line=base + k_from, end_line=base + L, blocks=blocks, preview=preview,
                          drops=drops, lines_with_drops=lines_with, covered=covered, codec=2, counts=counts,
                          encoded_bytes=sum(_block_size(b) for b in blocks),
                          cpu_s=time.process_time() - t_cpu, wall_s=time.perf_counter() - t_wall)


def _worker_produce(n: int, from_line: int | None, exclusions=()) -> RevolutionData:
    """Revolution ``n`` from absolute line ``from_line`` (None = its first line); ``exclusions``:
    ``(part, from_line)`` pairs whose runs are left out (helixhost.host.exclusion)."""
    from ..datapath import FiringPlanner
    from ..wire import encode_line_blocks
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    s = _excluding(_slicer(), exclusions)
    m: Machine = _W["machine"]
    L, N, bpp = m.lines_per_rev, m.num_nozzles, m.bits_per_pixel
    base = n * L
    k_from = 0 if from_line is None else int(from_line) - base
    if not 0 <= k_from < L:
        raise PipelineError(f"line {from_line} is not in revolution {n} (lines {base}..{base + L - 1})")
    planner = _W.get("planner")
    if planner is None:
        planner = _W["planner"] = FiringPlanner(m)
    if _W.get("codec", 1) == 2:
        return _produce_tile(n, k_from, t_wall, t_cpu, s, exclusions)
    rows = _pool_edges(N, PREVIEW_ROWS)
    cols_n = min(PREVIEW_COLS, L)
    preview = np.zeros((len(rows), cols_n), dtype=np.uint8)
    record = _W["record_dir"]
    full = np.zeros((L, N), dtype=np.uint8) if record is not None else None
    blocks: list = []
    drops = 0
    lines_with = 0
    tally = worker_tally(_W, s, n)
    for k0, lv in planner.revolution(s, n, chunk_lines=_W["chunk_lines"]):
        lv = np.asarray(lv, dtype=np.uint8)
        tally.add(k0, lv)
        cnt = lv.shape[0]
        if full is not None:
            full[k0:k0 + cnt] = lv
        # preview: max over nozzle groups, then over line groups (columns = k * cols_n // L)
        if lv.any():
            g = np.maximum.reduceat(lv, rows, axis=1)                    # (cnt, rows)
            col = (np.arange(k0, k0 + cnt) * cols_n) // L
            starts = np.flatnonzero(np.r_[True, col[1:] != col[:-1]])
            pooled = np.maximum.reduceat(g, starts, axis=0)              # (ncols, rows)
            np.maximum.at(preview.T, col[starts], pooled)
        # encode only the lines to send
        if k0 + cnt <= k_from:
            continue
        cut = max(0, k_from - k0)
        part = lv[cut:]
        nz = np.count_nonzero(part, axis=1)
        drops += int(nz.sum())
        lines_with += int(np.count_nonzero(nz))
        blocks.extend(encode_line_blocks(base + k0 + cut, part, bpp))
    # the preview is flipped so row 0 is the outermost nozzle group, as the flattened images
    preview = np.ascontiguousarray(preview[::-1])
    if record is not None:
        _write_record(n, full, bpp, exclusions)
    delay = _W["delay_s"]
    if delay > 0:
        time.sleep(delay)
    return RevolutionData(n=n, first_line=base + k_from, end_line=base + L, blocks=blocks, preview=preview,
                          drops=drops, lines_with_drops=lines_with, counts=tally.done(),
                          encoded_bytes=sum(_block_size(b) for b in blocks),
                          cpu_s=time.process_time() - t_cpu, wall_s=time.perf_counter() - t_wall)


def _worker_cpu() -> float:
    """CPU seconds this worker process has used (user + system)."""
    t = os.times()
    return t.user + t.system


# ---------------------------------------------------------------------------- host side
def _came_back(fut) -> bool:
    """A revolution finished with a result (not failed: a broken pool's futures are done, with an error)."""
    return fut.done() and not fut.cancelled() and fut.exception() is None



class RevolutionPipeline:
    """Worker processes that slice, fire and encode revolutions ahead of the arm.

    ``model``: a mesh/job path or a ``trimesh.Trimesh`` in machine coordinates; ``machine``: a
    :class:`Machine`; ``workers``: processes; ``lookahead_revs``: revolutions in flight or waiting
    (bounded: memory and wasted work on abort); ``record_dir``: write ``sliced/rev_NNNNN.png``;
    ``codec``: 1 (drop levels, DRLE) or 2 (coverage runs on the driver's tile, protocol 1.1).

    Use from one asyncio task::

        pipe = RevolutionPipeline(path, machine, workers=2, lookahead_revs=4)
        info = await pipe.start()                 # JobInfo (revolutions, first/last line)
        pipe.seek(info.first_line)                # where to stream from
        while (rev := await pipe.next()) is not None:
            for block in rev.blocks: ...
        pipe.close()
    """

    def __init__(self, model, machine: Machine, *, workers: int = 2, lookahead_revs: int = 4,
                 record_dir: str | os.PathLike | None = None, chunk_lines: int = 2048,
                 worker_delay_s: float = 0.0, mp_context: str = "spawn", units: str | None = None,
                 codec: int = 1):
        if codec not in (1, 2):
            raise ValueError(f"codec must be 1 (drop levels) or 2 (coverage runs on the tile), got {codec!r}")
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        if lookahead_revs < 1:
            raise ValueError(f"lookahead_revs must be >= 1, got {lookahead_revs}")
        self.model = os.fspath(model) if isinstance(model, (str, os.PathLike)) else model
        self.machine = machine
        self.workers = int(workers)
        self.lookahead_revs = int(lookahead_revs)
        self.record_dir = os.fspath(record_dir) if record_dir else None
        self.chunk_lines = int(chunk_lines)
        self.worker_delay_s = float(worker_delay_s)
        self.units = units
        self.codec = int(codec)
        self._ctx = multiprocessing.get_context(mp_context)
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        self.info: JobInfo | None = None
        self._queue: collections.deque = collections.deque()   # (n, from_line, future)
        self._next_rev = 0
        self._from_line: int | None = None
        self.revs_done = 0
        self.worker_cpu_s = 0.0
        self.worker_wall_s = 0.0
        self.exclusions: list = []      # [(part, from_line)] applied to every revolution submitted
        self.pool_restarts = 0          # worker pools restarted after a worker died (BrokenProcessPool)
        self._broken_in_row = 0         # breaks since the last revolution that came back

    # a worker killed (OOM killer, an operator's kill) breaks the whole pool; slicing is deterministic,
    # so a fresh pool re-does the revolutions in flight; only this many breaks in a row give up
    MAX_BROKEN_IN_ROW = 3

    def _new_pool(self) -> concurrent.futures.ProcessPoolExecutor:
        return concurrent.futures.ProcessPoolExecutor(
            max_workers=self.workers, mp_context=self._ctx, initializer=_worker_init,
            initargs=(self.model, self.machine.to_dict(), self.record_dir, self.chunk_lines,
                      self.worker_delay_s, self.units, self.codec, getattr(self, "mark_texts", None)))

    def _restart_pool(self, n: int, err) -> None:
        """The pool broke preparing revolution ``n``: start a fresh one and submit again every revolution
        in flight (same lines, same exclusions).  Raises PipelineBroken after MAX_BROKEN_IN_ROW in a row."""
        old, self._pool = self._pool, self._new_pool()
        if old is not None:
            old.shutdown(wait=False, cancel_futures=True)
        self.pool_restarts += 1
        self._broken_in_row += 1
        self._queue = collections.deque((m, fl, self._pool.submit(_worker_produce, m, fl, tuple(self.exclusions)))
                                        for m, fl, _ in self._queue)
        log.warning("a slicing worker died preparing revolution %d (%s): worker pool restarted (%d so far, "
                    "%d in a row), %d revolutions submitted again", n, err or "BrokenProcessPool",
                    self.pool_restarts, self._broken_in_row, len(self._queue))
        if self._broken_in_row >= self.MAX_BROKEN_IN_ROW:
            self._broken_in_row = 0
            raise PipelineBroken(f"the slicing workers died {self.MAX_BROKEN_IN_ROW} times in a row preparing "
                                 f"revolution {n} ({err or 'BrokenProcessPool'}); the pool was restarted: "
                                 f"check memory (dmesg: OOM killer) and resume")

    async def start(self) -> JobInfo:
        """Start the workers (once per job) and learn the job's revolutions."""
        if self.record_dir:
            Path(self.record_dir, "sliced").mkdir(parents=True, exist_ok=True)
        loop = asyncio.get_running_loop()
        for attempt in range(1, self.MAX_BROKEN_IN_ROW + 1):
            old, self._pool = self._pool, self._new_pool()
            if old is not None:
                old.shutdown(wait=False, cancel_futures=True)
            try:
                self.info = await loop.run_in_executor(self._pool, _worker_info)
                # warm the other workers (imports, slicer set-up) before the clock starts
                await asyncio.gather(*(loop.run_in_executor(self._pool, _worker_cpu) for _ in range(self.workers)))
                return self.info
            except concurrent.futures.process.BrokenProcessPool as e:
                # a worker killed while the pool starts (nothing is in flight yet): a fresh pool, as mid-job
                self.pool_restarts += 1
                log.warning("a slicing worker died while the workers started (%s): worker pool restarted "
                            "(attempt %d of %d)", e, attempt, self.MAX_BROKEN_IN_ROW)
                err = e
        raise PipelineError(f"the slicing workers died {self.MAX_BROKEN_IN_ROW} times in a row while starting "
                            f"({err}): check memory (dmesg: OOM killer) and start the job again")

    def seek(self, abs_line: int) -> None:
        """Stream from absolute line ``abs_line`` on: drops everything queued, refills from there."""
        info = self._require_info()
        if not info.first_line <= abs_line <= info.last_line + 1:
            raise PipelineError(f"line {abs_line} is outside the job (lines {info.first_line}..{info.last_line})")
        for _, _, fut in self._queue:
            fut.cancel()
        self._queue.clear()
        L = info.lines_per_rev
        self._next_rev = abs_line // L
        self._from_line = abs_line if abs_line % L else None
        self._fill()

    def _require_info(self) -> JobInfo:
        if self.info is None or self._pool is None:
            raise PipelineError("pipeline not started: await start() first")
        return self.info

    def _fill(self) -> None:
        info = self._require_info()
        while len(self._queue) < self.lookahead_revs and self._next_rev < info.revolutions.stop:
            n, fl = self._next_rev, self._from_line
            try:
                fut = self._pool.submit(_worker_produce, n, fl, tuple(self.exclusions))
            except concurrent.futures.process.BrokenProcessPool as e:
                self._restart_pool(n, e)           # a worker died: fresh pool, the queue submitted again
                fut = self._pool.submit(_worker_produce, n, fl, tuple(self.exclusions))
            self._queue.append((n, fl, fut))
            self._next_rev += 1
            self._from_line = None

    @property
    def exhausted(self) -> bool:
        """True when every revolution up to the end of the job has been handed out."""
        return not self._queue and self.info is not None and self._next_rev >= self.info.revolutions.stop

    def ready_lines(self) -> int:
        """Lines encoded and waiting (finished, not yet handed out), counted in order from the head
        of the queue: a finished revolution behind an unfinished one cannot be sent yet."""
        L = self.info.lines_per_rev if self.info else 0
        total = 0
        for n, fl, fut in self._queue:
            if not _came_back(fut):
                break
            total += (n + 1) * L - (fl if fl is not None else n * L)
        return total

    def queued_lines(self) -> int:
        """Lines in flight or waiting in the pipeline."""
        L = self.info.lines_per_rev if self.info else 0
        return sum((n + 1) * L - (fl if fl is not None else n * L) for n, fl, _ in self._queue)

    def full_and_ready(self) -> bool:
        """Every revolution the lookahead allows (up to the end of the job) is encoded and waiting."""
        self._fill()
        return all(f.done() for _, _, f in self._queue)

    def head_ready(self) -> bool:
        return bool(self._queue) and _came_back(self._queue[0][2])

    async def next(self) -> RevolutionData | None:
        """The next revolution in order (waits for its worker), or None at the end of the job."""
        self._fill()
        if not self._queue:
            return None
        while True:
            n, fl, fut = self._queue[0]
            try:
                rev = await asyncio.wrap_future(fut)
            except asyncio.CancelledError:
                if self._queue and self._queue[0][2] is not fut:
                    continue                 # re-submitted by exclude() while we waited
                raise
            except concurrent.futures.process.BrokenProcessPool as e:
                if self._queue and self._queue[0][2] is not fut:
                    continue
                self._restart_pool(n, e)
                continue
            except Exception:
                if self._queue and self._queue[0][2] is not fut:
                    continue
                return await self._next_failed(n, fut)
            if self._queue and self._queue[0][2] is not fut:
                continue                     # re-encoded for an exclusion while we waited: take the new one
            break
        self._queue.popleft()
        self._broken_in_row = 0
        self.revs_done += 1
        self.worker_cpu_s += rev.cpu_s
        self.worker_wall_s += rev.wall_s
        self._fill()
        return rev

    def exclusion_line(self) -> int:
        """The first line not yet handed out: where an exclusion made now takes effect."""
        info = self._require_info()
        if self._queue:
            n, fl, _ = self._queue[0]
            return fl if fl is not None else n * info.lines_per_rev
        return min(self._next_rev * info.lines_per_rev, info.last_line + 1)

    def exclude(self, part: int, from_line: int) -> None:
        """Leave part ``part`` out from absolute line ``from_line`` on: revolutions already submitted that
        reach that line are submitted again with the exclusion (their old encoding is dropped)."""
        self.exclusions.append((int(part), int(from_line)))
        L = self._require_info().lines_per_rev
        redo = []
        for n, fl, fut in self._queue:
            if (n + 1) * L > from_line:
                fut.cancel()
                fut = self._pool.submit(_worker_produce, n, fl, tuple(self.exclusions))
            redo.append((n, fl, fut))
        self._queue = collections.deque(redo)

    async def _next_failed(self, n: int, fut):
        try:
            fut.result()
        except concurrent.futures.process.BrokenProcessPool as e:
            raise PipelineError(f"a slicing worker died preparing revolution {n}: {e}") from None
        except PipelineError:
            raise
        except Exception as e:
            raise PipelineError(f"preparing revolution {n} failed: {type(e).__name__}: {e}") from e
        raise PipelineError(f"preparing revolution {n} failed")

    def worker_pids(self) -> list[int]:
        procs = getattr(self._pool, "_processes", None) or {}
        return list(procs)

    def close(self) -> None:
        """Stop the workers; pending revolutions are dropped."""
        for _, _, fut in self._queue:
            fut.cancel()
        self._queue.clear()
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    async def aclose(self) -> None:
        """Stop the workers and wait for them to exit (off the event loop)."""
        pool = self._pool
        self.close()
        if pool is not None:
            await asyncio.get_running_loop().run_in_executor(None, pool.shutdown, True)
