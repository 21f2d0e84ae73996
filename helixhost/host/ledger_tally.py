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
        cnt = lv.shape[0]
        if cnt == 0:
            return
        for v in range(1, self.levels):
            self.line_levels[k0:k0 + cnt, v] = np.count_nonzero(lv == v, axis=1)
        nz = lv != 0
        c0 = int(np.searchsorted(self.edges, k0, side="right")) - 1
        while c0 < CHUNKS and self.edges[c0] < k0 + cnt:
            a, b = max(k0, int(self.edges[c0])), min(k0 + cnt, int(self.edges[c0 + 1]))
            self.nozzles[c0] += nz[a - k0:b - k0].sum(axis=0, dtype=np.uint32)
            c0 += 1
        if self.runs is not None:
            self._add_parts(k0, lv)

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


def derive_rev(n: int, exclusions=()) -> RevCounts:
    s = _D["slicer"]
    if exclusions:
        from .exclusion import ExcludingSlicer, RunFilter
        f = _D.get("run_filter")
        if f is None:
            f = _D["run_filter"] = RunFilter(_D["machine"], _D.get("part_meshes") or [_D["mesh"]])
        s = ExcludingSlicer(s, f, exclusions)
    runs = _D["planner"].check_runs(s.runs(n), n)
    return tally_runs(_D, s, n, runs)
