"""What a revolution fires, counted in the pipeline's worker processes (issue 23; read by :mod:`.ledger`).

A :class:`RevCounts` holds the drops of one whole revolution (every line, whatever line the producer started
sending from: a resume mid-revolution still counts its first lines, so the ledger can count lines fired
before a crash from the revolution the restarted daemon produces), exactly per line and level, per part
(per run, attributed as the exclusion filter attributes runs) and per nozzle in ``CHUNKS`` line chunks.
From these the ledger counts any range of lines exactly (per nozzle: whole chunks).

Worker side only: numpy work over a revolution never runs on the event loop.  ``derive_init`` /
``derive_rev`` re-derive a revolution's counts in a separate process after a crash (slicing is
deterministic; the job's exclusions are applied as the pipeline applies them).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: nozzle counts are kept per this many chunks of a revolution (exact per chunk)
CHUNKS = 32


@dataclass
class RevCounts:
    n: int                       # revolution
    L: int                       # lines per revolution
    first_job_line: int          # the job's first absolute line (its first revolution's line 0)
    line_levels: np.ndarray      # uint32 (L, levels): drops of each level on each line
    chunk_edges: np.ndarray      # int64 (C+1,): line offsets of the nozzle chunks in the revolution
    nozzle_chunks: np.ndarray    # uint32 (C, N): drops per nozzle per chunk
    part_of_line: tuple | None = None   # None: all to ``single_part``; else (part int64[M], k int64[M], counts (M, levels))
    single_part: int = 1

    def levels_in(self, k0: int, k1: int) -> np.ndarray:
        return self.line_levels[k0:k1].sum(axis=0, dtype=np.int64)

    def parts_in(self, k0: int, k1: int) -> dict:
        """{part: counts per level (int64)} of lines k0..k1-1."""
        if self.part_of_line is None:
            return {self.single_part: self.levels_in(k0, k1)}
        part, k, cnt = self.part_of_line
        sel = (k >= k0) & (k < k1)
        out: dict = {}
        for p in np.unique(part[sel]):
            out[int(p)] = cnt[sel & (part == p)].sum(axis=0, dtype=np.int64)
        return out


_LO = np.uint64(0x0101010101010101)


def _words(lv: np.ndarray):
    """The first N - N % 8 columns as uint64 words (8 nozzles each, byte i = nozzle 8w + i), and the rest."""
    n8 = lv.shape[1] - lv.shape[1] % 8
    return np.ascontiguousarray(lv[:, :n8]).view(np.uint64), lv[:, n8:]


def line_level_counts(lv: np.ndarray, levels: int) -> np.ndarray:
    """uint32 (lines, levels): drops of each level on each line (column 0: samples without a drop)."""
    out = np.zeros((lv.shape[0], levels), dtype=np.uint32)
    if levels > 4:                                           # 4 bits per pixel: plainly
        for v in range(1, levels):
            out[:, v] = np.count_nonzero(lv == v, axis=1)
        return out
    w, rest = _words(lv)                                     # 1 or 2 bits: 8 samples per word (SWAR)
    b0 = w & _LO                                             # bytes 0/1: bit 0 of the level (levels 1, 3)
    b1 = np.right_shift(w, np.uint64(1)) & _LO               # bit 1 (levels 2, 3)
    c0, c1 = _byte_sums(b0), _byte_sums(b1)
    c3 = _byte_sums(np.bitwise_and(b0, b1, out=b0)) if levels > 2 else np.zeros_like(c0)
    out[:, 1] = c0 - c3
    if levels > 2:
        out[:, 2], out[:, 3] = c1 - c3, c3
    if rest.shape[1]:
        for v in range(1, levels):
            out[:, v] += np.count_nonzero(rest == v, axis=1).astype(np.uint32)
    return out


def _byte_sums(m: np.ndarray) -> np.ndarray:
    """Per row, the sum of all bytes of ``m`` (uint64 words whose bytes are 0/1): words summed 255 at a time
    (no byte lane overflows), then their bytes."""
    if m.shape[1] == 0:
        return np.zeros(m.shape[0], dtype=np.int64)
    g = np.add.reduceat(m, np.arange(0, m.shape[1], 255), axis=1, dtype=np.uint64)
    return np.ascontiguousarray(g).view(np.uint8).reshape(m.shape[0], -1).sum(axis=1, dtype=np.int64)


def nozzle_counts(lv: np.ndarray) -> np.ndarray:
    """uint32 (N,): drops per nozzle over the lines of ``lv`` (levels of at most 2 bits summed 8 at a time)."""
    if lv.size and int(lv.max()) > 3:
        return np.count_nonzero(lv, axis=0).astype(np.uint32)
    w, rest = _words(lv)
    nz = (w | (w >> np.uint64(1))) & _LO
    out = np.zeros(lv.shape[1], dtype=np.uint32)
    n8 = w.shape[1] * 8
    for r in range(0, nz.shape[0], 255):                     # a byte lane holds up to 255 rows
        out[:n8] += nz[r:r + 255].sum(axis=0, dtype=np.uint64).view(np.uint8)
    if rest.shape[1]:
        out[n8:] = np.count_nonzero(rest, axis=0)
    return out


class Tally:
    """Accumulates a revolution's drop levels chunk by chunk (in the order the planner yields them).

    ``runs``: the revolution's CSR runs (only needed with more than one part); ``who``: run -> 1-based part
    (``RunFilter.who``) or None for a single-part job."""

    def __init__(self, machine, n: int, first_job_line: int, runs=None, who=None):
        self.L, self.N = machine.lines_per_rev, machine.num_nozzles
        self.levels = 1 << machine.bits_per_pixel
        self.n, self.first = int(n), int(first_job_line)
        self.line_levels = np.zeros((self.L, self.levels), dtype=np.uint32)
        self.edges = (np.arange(CHUNKS + 1, dtype=np.int64) * self.L) // CHUNKS
        self.nozzles = np.zeros((CHUNKS, self.N), dtype=np.uint32)
        self.runs = runs if who is not None else None
        self.who = who
        self._parts: list = []

    def add(self, k0: int, lv: np.ndarray) -> None:
        lv = np.asarray(lv)
        rows = np.flatnonzero(lv.any(axis=1)) if lv.shape[0] else ()
        if len(rows) == 0:                 # nothing fires here (most chunks of a sparse build)
            return
        r0, r1 = int(rows[0]), int(rows[-1]) + 1
        cols = np.flatnonzero(lv[r0:r1].any(axis=0))     # the box that fires: counted 8 nozzles a word
        j0, j1 = int(cols[0]) & ~7, int(cols[-1]) + 1
        box = lv[r0:r1, j0:j1]
        k0 += r0
        self.line_levels[k0:k0 + box.shape[0]] = line_level_counts(box, self.levels)
        c0 = int(np.searchsorted(self.edges, k0, side="right")) - 1
        while c0 < CHUNKS and self.edges[c0] < k0 + box.shape[0]:
            a, b = max(k0, int(self.edges[c0])), min(k0 + box.shape[0], int(self.edges[c0 + 1]))
            self.nozzles[c0, j0:j1] += nozzle_counts(box[a - k0:b - k0])
            c0 += 1
        if self.runs is not None:
            self._add_parts(k0 - r0, lv)

    def _add_parts(self, k0: int, lv: np.ndarray) -> None:
        offsets, start, stop = self.runs
        cnt, N = lv.shape
        i0, i1 = int(offsets[k0]), int(offsets[k0 + cnt])
        if i0 == i1:
            return
        k = np.repeat(np.arange(k0, k0 + cnt, dtype=np.int64), np.diff(offsets[k0:k0 + cnt + 1]))
        st, sp = np.asarray(start[i0:i1], np.int64), np.asarray(stop[i0:i1], np.int64)
        part = np.asarray(self.who(self.n, k, (st + sp - 1) // 2), dtype=np.int64)
        flat0, flat1 = (k - k0) * N + st, (k - k0) * N + sp
        counts = np.zeros((len(k), self.levels), dtype=np.int64)
        flat = lv.reshape(-1)
        for v in range(1, self.levels):
            c = np.zeros(flat.size + 1, dtype=np.int64)
            np.cumsum(flat == v, out=c[1:])
            counts[:, v] = c[flat1] - c[flat0]
        self._parts.append((part, k, counts))

    def done(self) -> RevCounts:
        pol = None
        if self.runs is not None and self._parts:
            part = np.concatenate([p[0] for p in self._parts])
            k = np.concatenate([p[1] for p in self._parts])
            cnt = np.concatenate([p[2] for p in self._parts])
            key = part * self.L + k                     # one row per (part, line)
            u, inv = np.unique(key, return_inverse=True)
            agg = np.zeros((len(u), self.levels), dtype=np.int64)
            np.add.at(agg, inv, cnt)
            pol = (u // self.L, u % self.L, agg)
        elif self.runs is not None:
            pol = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, self.levels), np.int64))
        return RevCounts(n=self.n, L=self.L, first_job_line=self.first, line_levels=self.line_levels,
                         chunk_edges=self.edges, nozzle_chunks=self.nozzles, part_of_line=pol)


# ------------------------------------------------------------------ called from helixhost.host.pipeline's workers
def worker_tally(W: dict, s, n: int, runs=None) -> Tally:
    """A Tally for revolution ``n`` in a pipeline worker (``W``: the worker's state, ``s``: its slicer);
    with more than one part the runs are attributed to parts (``runs`` given, or sliced again)."""
    m = W["machine"]
    meshes = W.get("part_meshes") or []
    who = None
    if len(meshes) > 1:
        f = W.get("ledger_filter")
        if f is None:
            from .exclusion import RunFilter
            f = W["ledger_filter"] = RunFilter(m, meshes)
        who = f.who
        if runs is None:
            runs = W["planner"].check_runs(s.runs(n), n)
    return Tally(m, n, s.revolutions.start * m.lines_per_rev, runs=runs, who=who)


def tally_runs(W: dict, s, n: int, runs, full=None) -> RevCounts:
    """Codec 2: count revolution ``n`` from its checked runs (levels from the tile, chunk by chunk)."""
    t = worker_tally(W, s, n, runs)
    planner, L, step = W["planner"], t.L, int(W.get("chunk_lines") or 2048)
    for k0 in range(0, L, step):
        k1 = min(L, k0 + step)
        lv = full[k0:k1] if full is not None else planner.levels_from_runs(runs, n, k0, k1, checked=True)
        t.add(k0, lv)
    return t.done()


# ------------------------------------------------------------------ re-derivation after a crash (own process)
_D: dict = {}


def derive_init(model, machine_dict: dict, units, mark_texts=None) -> None:
    # a daemon killed during a derive must not leave this process behind (found orphaned after test runs);
    # the poll alone: the pool may be spawned from a to_thread worker, which the kernel's death signal follows
    from .parentwatch import _watch_parent
    _watch_parent(deathsig=False)
    from ..datapath import FiringPlanner
    from ..geometry.machine import Machine
    from ..geometry.slicer import HelixSlicer
    m = Machine.from_dict(machine_dict, source=machine_dict.get("name", "<machine>"))
    _D.clear()
    _D["machine"] = m
    pm = None
    if isinstance(model, str):
        from ..geometry.model import prepare
        pm = prepare(model, m, **({"units": units} if units else {}))
        model = pm.mesh
        _D["part_meshes"] = list(pm.part_meshes or [model])
    elif m.compensation.scales:
        from ..geometry.shrink import apply_scale
        model = apply_scale(model.copy(), m)
    _D["mesh"] = model
    from ..geometry.marks import marking      # issue 22: the marks cut, as the pipeline's workers cut them
    _D["slicer"] = marking(HelixSlicer(model, m), pm, m, mark_texts)
    _D["planner"] = FiringPlanner(m)


def _derive_slicer(exclusions):
    s = _D["slicer"]
    if exclusions:
        from .exclusion import ExcludingSlicer, RunFilter
        f = _D.get("run_filter")
        if f is None:
            f = _D["run_filter"] = RunFilter(_D["machine"], _D.get("part_meshes") or [_D["mesh"]])
        s = ExcludingSlicer(s, f, exclusions)
    return s


def derive_rev(n: int, exclusions=()) -> RevCounts:
    s = _derive_slicer(exclusions)
    runs = _D["planner"].check_runs(s.runs(n), n)
    return tally_runs(_D, s, n, runs)


def derive_nozzles(n: int, k0: int, k1: int, exclusions=()) -> "np.ndarray":
    """Exact drops per nozzle on lines k0..k1-1 of revolution ``n`` (a print ended mid-chunk)."""
    s = _derive_slicer(exclusions)
    planner = _D["planner"]
    runs = planner.check_runs(s.runs(n), n)
    return np.count_nonzero(planner.levels_from_runs(runs, n, k0, k1, checked=True), axis=0).astype(np.int64)
