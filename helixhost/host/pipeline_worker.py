"""The worker side of the revolution pipeline (:mod:`helixhost.host.pipeline`): what runs in the slicing worker
processes, and the records they hand back.

A per-job pool's workers are initialised once with the job (:func:`_worker_init`); a warm pool's
(:class:`helixhost.host.pipeline.WorkerPool`) once with the machine (:func:`_worker_warm`: imports, the firing
planner, numba JIT), and each sets itself up for a job by its first call of it (:func:`_job_call`). Then
:func:`_worker_produce` makes one revolution: slicer runs -> codec 1 drop levels or codec 2 coverage runs ->
encoded blocks, a preview, counts and (with a record dir) ``sliced/rev_NNNNN.png``.
"""
from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..geometry.machine import Machine
from .ledger_tally import tally_runs, worker_tally   # what each revolution fires (issue 23)
from .parentwatch import _die_with_parent, _watch_parent  # noqa: F401  (the workers' guard)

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
    """Runs once in each worker process of a per-job pool: build the slicer and the firing planner."""
    _watch_parent()
    _setup_job(model, machine_dict, record_dir, chunk_lines, delay_s, units, codec, mark_texts)


#: firing planners by machine (name, dict repr), kept across jobs in a warm worker (0.2-0.5 s to build)
_PLANNERS: dict = {}


def _planner_for(machine: Machine, machine_dict: dict):
    from ..datapath import FiringPlanner
    key = repr(sorted(machine_dict.items()))
    pl = _PLANNERS.get(key)
    if pl is None:
        _PLANNERS.clear()
        pl = _PLANNERS[key] = FiringPlanner(machine)
    return pl


def _setup_job(model, machine_dict: dict, record_dir, chunk_lines: int, delay_s: float,
               units: str | None = None, codec: int = 1, mark_texts: dict | None = None) -> None:
    """Set this worker up for a job: the model (a file path, ``builtin:NAME`` or a mesh), its slicer (with the
    parts' serial marks cut in, issue 22) and the machine's firing planner (kept from the last job of the
    same machine)."""
    from ..geometry import marks, slicer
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
        if isinstance(model, str) and model.startswith("builtin:"):
            model = builtin_model(model, machine)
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
        _W["planner"] = _planner_for(machine, machine_dict)     # warm before the clock starts
        rd = _W["record_dir"]
        if rd is not None and not (rd / "model.stl").exists():
            tmp = rd / f"model.{os.getpid()}.stl"
            model.export(tmp)
            os.replace(tmp, rd / "model.stl")
    except Exception as e:      # reported by the first call instead of a broken pool
        _W["error"] = f"{type(e).__name__}: {e}"


def builtin_model(spec: str, machine: Machine):
    """The mesh of a built-in model ``builtin:NAME`` (:mod:`helixhost.geometry.builtin`) for ``machine``;
    ValueError naming the known ones when there is none."""
    from ..geometry import builtin
    fn = getattr(builtin, spec.split(":", 1)[1], None)
    if fn is None or not callable(fn) or spec.split(":", 1)[1].startswith("_"):
        raise ValueError(f"no built-in model {spec!r} (there is builtin:propeller)")
    return fn(machine)


#: a warm worker compiles the slicer's compiled sweep once no job has called it for this long (a first job
#: right after the daemon's start, e.g. helixhost demo's, is not slowed by seconds of compiling on its cores),
#: or at the latest this long after its warm-up (a long job started at once gets it mid-job)
JIT_IDLE_S = 5.0
JIT_MAX_WAIT_S = 60.0
_CALLS = {"busy": 0, "last": 0.0}           # job calls running in this worker, and when the last one ended


def _idle() -> bool:
    return not _CALLS["busy"] and time.monotonic() - _CALLS["last"] >= JIT_IDLE_S


def _worker_warm(machine_dict: dict) -> None:
    """Initializer of a warm pool (:class:`WorkerPool`): the imports, the machine's firing planner and one
    revolution of the built-in propeller, before any job needs them. The slicer's compiled sweep (numba)
    compiles, or loads from numba's cache, in a thread once the worker is idle (``JIT_IDLE_S``; seconds of a
    core on a fresh install, which a first job, e.g. ``helixhost demo``'s, neither waits for nor shares its
    cores with; its revolutions take the numpy sweep meanwhile, the same runs)."""
    _watch_parent()
    from ..geometry import sweep_jit
    bg = sweep_jit.defer()                  # not compiled yet: no slicing here compiles, the thread below does
    s = n = None
    try:
        machine = Machine.from_dict(machine_dict, source=machine_dict.get("name", "<machine>"))
        _setup_job("builtin:propeller", machine_dict, None, 2048, 0.0, None, 2)
        s = _W.get("slicer")
        if s is not None and len(s.revolutions):
            n = s.revolutions.start
            from ..wire import encode_run_blocks
            runs = _W["planner"].check_runs(s.runs(n), n)
            encode_run_blocks(n * machine.lines_per_rev, runs, machine.num_nozzles, machine.bits_per_pixel)
    except Exception as e:                        # a job's own set-up reports what is wrong with it
        log.warning("warming a slicing worker failed: %s: %s", type(e).__name__, e)
    if bg:
        if n is not None:         # s is the thread's from here; it waits for the worker to be idle
            _CALLS["last"] = time.monotonic()
            sweep_jit.compile_in_background(s, n, when=_idle, max_wait_s=JIT_MAX_WAIT_S)
        else:
            sweep_jit.undefer()                       # nothing to compile it on: the first job compiles it
    _W.clear()



def _job_call(key, args: tuple, what: str, *a):
    """In a warm worker: set up for job ``key`` (``args`` of :func:`_setup_job`) unless this worker already is,
    then run ``what`` (``info`` or ``produce``)."""
    _CALLS["busy"] += 1
    try:
        if _W.get("job_key") != key:
            _setup_job(*args)
            _W["job_key"] = key
        return _worker_info() if what == "info" else _worker_produce(*a)
    finally:
        _CALLS["busy"] -= 1
        _CALLS["last"] = time.monotonic()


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


