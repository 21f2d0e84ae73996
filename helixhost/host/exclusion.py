"""Exclude a part mid-print (issue 13, Klipper's ``exclude_object``): the part stops, the others go on.

An exclusion is ``(part, A)``: part ``part`` (1-based, the index ``prepare`` gives placed parts, as
``helixhost estimate`` lists them) prints nothing from absolute line ``A`` on.  The pipeline workers drop
that part's runs of lines ``>= A`` from ``slicer.runs(n)`` before the firing planner (codec 1) or the run
encoder (codec 2) sees them, so both codecs print exactly what an uninterrupted print prints for every
other part: the drop tile is periodic in the absolute line, a sample's level depends only on its own
coverage (parts are apart, a run never spans two), so removing one part's runs changes no other sample.

Which line: ``A`` is the first line the sender has not yet taken from the pipeline (the first line of
the revolution after the one being sent, or of the revolution the sender is waiting for).  That is the
first safe line after the first line not yet sent to the driver, at most ``L - 1`` lines later (one
revolution, 4.4 s on helix-ref): a revolution handed to the sender is partly in the link's window and in
the driver's buffer already (the protocol cannot take lines back), while every revolution still in the
pipeline is re-encoded with the exclusion (its old encoding is cancelled or discarded), so nothing
stalls the sender.  A paused print excludes from its resume line (``last fired + 1``): the driver is
configured afresh on resume and every line from there is encoded again.

Runs are attributed to parts by their middle sample as the estimate does
(:func:`helixhost.planning.estimate._attribute`).  Exclusions are kept in the job's ``options``
(``excluded``: ``[{"part", "label", "from_line"}]``) and an ``exclude`` event (history); a print started,
resumed or recovered after a crash reads them back, so recovery respects them.
"""
from __future__ import annotations

import numpy as np

__all__ = ["ExclusionError", "resolve_part", "RunFilter", "exclusions_of", "with_exclusion"]


class ExclusionError(ValueError):
    """An exclusion was refused: the message names the part asked for and what to do."""


def resolve_part(parts: list, spec) -> tuple[int, str]:
    """``spec`` (a 1-based index, its string, or a label) -> (index, label) among ``parts``
    (``[(index, label)]``)."""
    listing = ", ".join(f"{i} ({lb})" for i, lb in parts[:20]) + (" ..." if len(parts) > 20 else "")
    if isinstance(spec, bool) or spec is None or (isinstance(spec, str) and not spec.strip()):
        raise ExclusionError(f"no part given: name the part by its index or its label; the job's parts: {listing}")
    if isinstance(spec, (int, np.integer)) or (isinstance(spec, str) and spec.strip().isdigit()):
        i = int(spec)
        for idx, lb in parts:
            if idx == i:
                return idx, lb
        raise ExclusionError(f"the job has no part {i}: parts are numbered 1..{len(parts)}: {listing}")
    if isinstance(spec, str):
        hits = [(i, lb) for i, lb in parts if lb == spec.strip()]
        if len(hits) == 1:
            return hits[0]
        if len(hits) > 1:
            raise ExclusionError(f"{len(hits)} parts are labelled {spec!r}: give the index instead: {listing}")
        raise ExclusionError(f"the job has no part labelled {spec!r}: {listing}")
    raise ExclusionError(f"a part is an index (number) or a label (string), not {type(spec).__name__}")


def exclusions_of(job: dict) -> list[tuple[int, int]]:
    """[(part, from_line)] recorded in a job's options."""
    out = []
    for e in (job.get("options") or {}).get("excluded") or []:
        try:
            out.append((int(e["part"]), int(e["from_line"])))
        except (KeyError, TypeError, ValueError):
            continue
    return out


def with_exclusion(options: dict, part: int, label: str, from_line: int) -> dict:
    """The job's options with one more exclusion recorded."""
    opts = dict(options or {})
    opts["excluded"] = list(opts.get("excluded") or []) + [{"part": int(part), "label": str(label),
                                                            "from_line": int(from_line)}]
    return opts


class RunFilter:
    """Drops excluded parts' runs (worker side). ``meshes``: the placed part meshes in part order (index
    1 = meshes[0]); ``machine``: the profile."""

    def __init__(self, machine, meshes: list):
        self.machine = machine
        self.meshes = list(meshes)
        self._S = {"machine": machine, "meshes": self.meshes, "cell": 4.0,
                   "lo": np.array([m.bounds[0] for m in self.meshes]) if self.meshes else np.zeros((0, 3)),
                   "hi": np.array([m.bounds[1] for m in self.meshes]) if self.meshes else np.zeros((0, 3))}

    def who(self, n: int, k: np.ndarray, jmid: np.ndarray) -> np.ndarray:
        """1-based part of each run (line k, middle nozzle jmid) of revolution n; 0 where none."""
        if len(self.meshes) <= 1:
            return np.ones(len(k), dtype=np.int64)
        from ..planning.estimate import _attribute
        return _attribute(n, k, jmid, self._S) + 1

    def apply(self, runs, n: int, exclusions) -> tuple:
        """CSR runs ``(offsets, start, stop)`` of revolution ``n`` without the excluded parts' runs on
        lines ``>= from_line``; the same object when nothing is excluded here."""
        L = self.machine.lines_per_rev
        base = n * L
        act = [(int(p), max(0, int(a) - base)) for p, a in exclusions if int(a) < base + L]
        offsets, start, stop = runs
        if not act or len(start) == 0:
            return runs
        offsets = np.asarray(offsets)
        k = np.repeat(np.arange(L, dtype=np.int64), np.diff(offsets))
        kmin = min(c for _, c in act)
        cand = np.flatnonzero(k >= kmin)
        if len(cand) == 0:
            return runs
        st, sp = np.asarray(start), np.asarray(stop)
        part = self.who(n, k[cand], (st[cand] + sp[cand] - 1) // 2)
        drop = np.zeros(len(cand), dtype=bool)
        for p, c in act:
            drop |= (part == p) & (k[cand] >= c)
        if not drop.any():
            return runs
        keep = np.ones(len(st), dtype=bool)
        keep[cand[drop]] = False
        new_off = np.zeros(L + 1, dtype=offsets.dtype)
        np.cumsum(np.bincount(k[keep], minlength=L), out=new_off[1:])
        return new_off, st[keep], sp[keep]


class ExcludingSlicer:
    """A slicer whose ``runs(n)`` leaves the excluded parts out (everything else is the slicer's)."""

    def __init__(self, slicer, run_filter: RunFilter, exclusions):
        self._s, self._f, self._ex = slicer, run_filter, tuple(exclusions)

    def runs(self, n: int):
        return self._f.apply(self._s.runs(n), n, self._ex)

    def __getattr__(self, name):
        return getattr(self._s, name)
