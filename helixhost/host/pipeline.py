"""Revolutions made ready ahead of the arm, in worker processes.

The streaming event loop of :mod:`helixhost.printer` must never block, so everything
CPU-heavy for a revolution runs here, in worker processes (:mod:`.pipeline_worker`): a warm pool
the daemon keeps from its start (:class:`WorkerPool`), or a pool started for the job:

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
import logging
import multiprocessing
import os
import threading
from pathlib import Path

from ..geometry.machine import Machine
from .pipeline_worker import (PREVIEW_COLS, PREVIEW_ROWS, JobInfo, PipelineBroken, PipelineError,  # noqa: F401
                              RevolutionData, _job_call, _worker_cpu, _worker_info, _worker_init, _worker_produce,
                              _worker_warm, builtin_model, image_to_levels, levels_to_image)

log = logging.getLogger("helixhost.pipeline")

# ---------------------------------------------------------------------------- host side
def _came_back(fut) -> bool:
    """A revolution finished with a result (not failed: a broken pool's futures are done, with an error)."""
    return fut.done() and not fut.cancelled() and fut.exception() is None


_SPAWNER: concurrent.futures.ThreadPoolExecutor | None = None
_spawner_lock = threading.Lock()


def _spawner() -> concurrent.futures.ThreadPoolExecutor:
    """The one thread that spawns slicing workers and hands them their first calls (issue 20: a spawn is a
    fork-exec and a pickle written to a child that imports numpy before it reads it all: seconds under load,
    never on the event loop). It lives as long as the process, as PR_SET_PDEATHSIG needs of the thread that
    spawned a worker (:func:`_watch_parent`); normal scheduling (its workers too), not the loop's elevated one."""
    global _SPAWNER
    with _spawner_lock:
        if _SPAWNER is None:
            from .scheduling import worker_priority
            _SPAWNER = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="helixhost-spawner",
                                                             initializer=worker_priority)
        return _SPAWNER


def _chain(inner, outer) -> None:
    """``outer`` ends as ``inner`` did; ``outer`` cancelled cancels ``inner``."""
    def done(f):
        try:
            if f.cancelled():
                outer.cancel()
            elif f.exception() is not None:
                outer.set_exception(f.exception())
            else:
                outer.set_result(f.result())
        except concurrent.futures.InvalidStateError:     # outer cancelled meanwhile
            pass
    outer.add_done_callback(lambda o: o.cancelled() and inner.cancel())
    inner.add_done_callback(done)


class WorkerPool:
    """Slicing worker processes kept from the daemon's start, warm (imports, the machine's firing planner,
    numba JIT) before the first job, so a job does not wait for processes to spawn and import: each worker
    sets itself up for a job on its first call of it (the model and its slicer: a cheap call; see
    :func:`_job_call`). A pipeline given ``pool=`` uses it instead of spawning its own; a worker that dies
    breaks the pool, and :meth:`replace` starts a fresh one (the pipeline's restart, as with its own pool).

    Nothing here blocks the event loop (issue 20): the processes are spawned on the spawner thread
    (:func:`_spawner`, which lives as long as the process: the workers die with it, PR_SET_PDEATHSIG,
    :func:`_watch_parent`); :meth:`submit` made before the spawn is done is handed to the pool by that thread
    once it is (the caller gets a future at once: a job started while the pool warms waits without blocking).
    ``initializer``/``initargs``: a pipeline's own per-job pool (:func:`_worker_init` with the job)."""

    def __init__(self, machine: Machine, workers: int = 2, mp_context: str = "spawn", *,
                 initializer=_worker_warm, initargs: tuple | None = None):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.machine, self.workers = machine, int(workers)
        self._ctx = multiprocessing.get_context(mp_context)
        self._init = initializer
        self._initargs = (machine.to_dict(),) if initargs is None else tuple(initargs)
        self._lock = threading.Lock()
        self._gen: concurrent.futures.Future | None = None   # the current pool's spawn (its result: the pool)
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None   # that pool, once it exists
        self.spawned = 0                 # pools started (1 + restarts after a worker died)
        self._warming: list = []         # the warm-up calls of the current pool

    def start(self) -> None:
        """Spawn the workers now, on the spawner thread (returns at once; they warm up by themselves)."""
        self.current()

    def current(self) -> concurrent.futures.Future:
        """The current pool's spawn (a spawn started if there is none, or if the last one failed: the next call
        tries again, as a pool created on demand did): a token for :meth:`replace`."""
        with self._lock:
            gen = self._gen
            if gen is None or (gen.done() and gen.exception() is not None):
                self.spawned += 1
                self._gen = _spawner().submit(self._spawn, self.spawned)
            return self._gen

    def _spawn(self, n: int) -> concurrent.futures.ProcessPoolExecutor:
        """On the spawner thread: pool ``n`` with every worker spawned and warming (the initializer) now; none
        spawned where it was replaced or closed before its turn."""
        pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=self.workers, mp_context=self._ctx, initializer=self._init, initargs=self._initargs)
        warming: list = []
        with self._lock:
            if self._gen is None or self.spawned != n:
                return pool
            self._pool, self._warming = pool, warming
        # with spawn, each submit while no worker is idle spawns one: ``workers`` calls spawn them all, here
        try:
            for _ in range(self.workers):
                warming.append(pool.submit(_worker_cpu))
        except OSError as e:             # the child died while it was handed its start (a kill): a broken pool
            pool.shutdown(wait=False, cancel_futures=True)
            raise concurrent.futures.process.BrokenProcessPool(f"a slicing worker died while it was spawned: "
                                                               f"{type(e).__name__}: {e}") from e
        return pool

    def submit(self, fn, *args) -> concurrent.futures.Future:
        """``fn(*args)`` on a worker; never blocks on the spawn (see the class). Raises BrokenProcessPool at
        once where the pool is spawned and broken (a worker died), as ``ProcessPoolExecutor.submit``."""
        gen = self.current()
        if gen.done() and gen.exception() is None:
            return gen.result().submit(fn, *args)
        outer: concurrent.futures.Future = concurrent.futures.Future()

        def hand_over(g):                # on the spawner thread, right after the spawn (or here, if it ended)
            if outer.cancelled():
                return
            try:
                _chain(g.result().submit(fn, *args), outer)
            except BaseException as e:   # the spawn failed, or the pool broke meanwhile
                try:
                    outer.set_exception(e)
                except concurrent.futures.InvalidStateError:
                    pass
        gen.add_done_callback(hand_over)
        return outer

    def executor(self) -> concurrent.futures.ProcessPoolExecutor:
        """The current pool, spawned (waits for its spawn: not for the event loop before :meth:`status` says
        its workers are warm)."""
        return self.current().result()

    def pids(self) -> list[int]:
        """The current pool's worker processes spawned so far."""
        procs = getattr(self._pool, "_processes", None) or {}
        return list(procs)

    def status(self) -> dict:
        """``{"workers", "warm", "pools"}``: processes, how many are warm (their warm-up call came back), pools
        started."""
        warm = sum(1 for f in list(self._warming) if f.done() and not f.cancelled() and f.exception() is None)
        return {"workers": self.workers, "warm": warm, "pools": self.spawned}

    def _shut(self, gen, wait: bool = False) -> None:
        """Shut a generation's pool down without waiting on the loop: at once if spawned (cheap with
        ``wait=False``), else on the spawner thread once it is (its spawn holds the pool's lock)."""
        def shut(g):
            if g.exception() is None:
                g.result().shutdown(wait=wait, cancel_futures=True)
        gen.add_done_callback(shut)

    def replace(self, broken=None) -> concurrent.futures.Future:
        """A fresh pool for ``broken`` (a token of :meth:`current`: its worker died); the current one if it was
        replaced already. Returns the new token; never blocks."""
        with self._lock:
            old = None
            if broken is None or self._gen is broken:
                old, self._gen, self._pool, self._warming = self._gen, None, None, []
        if old is not None:
            self._shut(old)
        return self.current()

    def close(self) -> None:
        with self._lock:
            old, self._gen, self._pool = self._gen, None, None
        if old is not None:
            self._shut(old)

    async def aclose(self) -> None:
        with self._lock:
            old, self._gen, self._pool = self._gen, None, None
        if old is None:
            return
        try:
            pool = await asyncio.wrap_future(old)
        except Exception:                # the spawn failed: nothing to wait for
            return
        pool.shutdown(wait=False, cancel_futures=True)
        await asyncio.get_running_loop().run_in_executor(None, pool.shutdown, True)


_JOB_KEYS = iter(range(1, 1 << 62))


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
                 codec: int = 1, pool: WorkerPool | None = None):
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
        self._mp_context = mp_context
        self._pool = None               # the token of the pool submitted to (WorkerPool.current), once started
        self._workers: WorkerPool | None = None     # that pool: the daemon's warm one, or this job's own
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
        self._warm = pool               # a WorkerPool kept by the daemon (None: this pipeline spawns its own)
        self._key = (os.getpid(), next(_JOB_KEYS))

    # a worker killed (OOM killer, an operator's kill) breaks the whole pool; slicing is deterministic,
    # so a fresh pool re-does the revolutions in flight; only this many breaks in a row give up
    MAX_BROKEN_IN_ROW = 3

    def _args(self) -> tuple:
        return (self.model, self.machine.to_dict(), self.record_dir, self.chunk_lines, self.worker_delay_s,
                self.units, self.codec, getattr(self, "mark_texts", None))

    def _submit(self, n: int, fl):
        if self._warm is not None:
            return self._workers.submit(_job_call, self._key, self._jargs, "produce", n, fl, tuple(self.exclusions))
        return self._workers.submit(_worker_produce, n, fl, tuple(self.exclusions))

    def _new_pool(self, broken=None):
        """The token of a fresh pool for ``broken`` (a worker died), else of the current one; never blocks:
        the spawn runs on the spawner thread and submits made meanwhile wait for it (:class:`WorkerPool`)."""
        return self._workers.replace(broken) if broken is not None else self._workers.current()

    def _restart_pool(self, n: int, err) -> None:
        """The pool broke preparing revolution ``n``: start a fresh one and submit again every revolution
        in flight (same lines, same exclusions).  Raises PipelineBroken after MAX_BROKEN_IN_ROW in a row."""
        self._pool = self._new_pool(broken=self._pool)
        self.pool_restarts += 1
        self._broken_in_row += 1
        self._queue = collections.deque((m, fl, self._submit(m, fl)) for m, fl, _ in self._queue)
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
        self._jargs = self._args()
        if self._warm is not None:
            self._workers = self._warm
        else:                                    # this job's own pool, its workers set up with the job
            if self._workers is not None:
                self._workers.close()
            self._workers = WorkerPool(self.machine, self.workers, self._mp_context, initializer=_worker_init,
                                       initargs=self._jargs)
        call = self._workers.submit
        for attempt in range(1, self.MAX_BROKEN_IN_ROW + 1):
            self._pool = self._new_pool(broken=self._pool if attempt > 1 else None)
            try:
                if self._warm is not None:       # warm workers: set up for this job by its first call
                    self.info = await asyncio.wrap_future(call(_job_call, self._key, self._jargs, "info"))
                    return self.info
                self.info = await asyncio.wrap_future(call(_worker_info))
                # warm the other workers (imports, slicer set-up) before the clock starts
                await asyncio.gather(*(asyncio.wrap_future(call(_worker_cpu)) for _ in range(self.workers)))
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
                fut = self._submit(n, fl)
            except concurrent.futures.process.BrokenProcessPool as e:
                self._restart_pool(n, e)           # a worker died: fresh pool, the queue submitted again
                fut = self._submit(n, fl)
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
                fut = self._submit(n, fl)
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
        return self._workers.pids() if self._workers is not None and self._pool is not None else []

    def close(self) -> None:
        """Stop the workers; pending revolutions are dropped."""
        for _, _, fut in self._queue:
            fut.cancel()
        self._queue.clear()
        if self._pool is not None:
            if self._warm is None:               # a daemon's warm pool stays for the next job
                self._workers.close()
            self._pool = None

    async def aclose(self) -> None:
        """Stop the workers and wait for them to exit (off the event loop)."""
        own = self._workers if self._warm is None and self._pool is not None else None
        self._pool = None
        self.close()
        if own is not None:
            await own.aclose()
