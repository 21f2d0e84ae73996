"""Coverage -> drop levels: density compensation, greyscale, head seams, nozzle-outs.

Contract (docs/CONTRACTS.md)::

    firing(slicer, n) -> np.ndarray uint8 (L, N)        # drop level per line and nozzle, 0 = no drop
    FiringPlanner(machine).revolution(slicer, n, chunk_lines=4096)
        -> iterator of (k0, levels uint8 (count, N))      # lines k0..k0+count-1, in order

``machine.drop_volumes_pl[level]`` is the volume of a drop of that level.

How the drops are chosen
------------------------
*Density compensation.*  Nozzle ``j`` at radius ``r_j`` sweeps ``2*pi*r_j/L`` of arc per line, a
cell of area ``a_j = 2*pi*r_j/L * pitch_j``.  The binder target is a uniform areal density
``D = binder_fill * v_max / pitch_min**2`` (pl/mm^2, ``binder_fill`` from the machine profile), so
nozzle ``j``'s target volume per covered line is ``c_j = D * a_j * w_j`` (``w_j`` = its share of a
head seam, below).  At helix-ref's inner edge that is 1/8 of the outer nozzles' target.

*Error diffusion along the arc, per nozzle.*  Each nozzle accumulates ``c_j`` per line and fires
the level whose volume is nearest to its accumulator (greyscale: 1, 2 or 4 bits per pixel, any
strictly increasing volume table), carrying the error to its next line.  Every nozzle starts
from its own hashed phase (splitmix64 of the nozzle index) so neighbours never fire in lockstep:
no moire between neighbouring nozzles, no radial stripes.

*Speed: a periodic schedule.*  The sequential diffusion is computed once per machine for a
period of ``P`` lines (``period_lines``, default 4096) into a tile (P, N) uint8 (25 MB for
helix-ref).  Line ``k`` of revolution ``n`` uses tile row ``(n*L + k) mod P``: the schedule is a
function of the absolute line, so the accumulator state carries over from revolution ``n`` to
``n+1`` by construction and successive layers get different patterns.  A revolution is then the
tile masked by coverage: the runs become a byte mask with one ``np.repeat`` (no per-run Python
loop) and one ``bitwise_and``.  Each column's mean over the period equals its target to within
``v_max / P`` per line (the period wrap is the only place the diffusion restarts).

*Edge pixels* get the same schedule as interior pixels (no partial coverage at run ends).

*Head seams.*  Where two heads overlap, nozzles at the same radius share the work with weights
that sum to one: ``seam_policy: feather`` cross-fades linearly across the overlap (hides a small
head misalignment), ``hard`` gives each overlap radius wholly to one head (split at the middle).

*Nozzle-outs.*  A disabled nozzle (``machine.nozzles_out``) never fires.  Its target moves to the
nearest enabled nozzles by radius (the other head's nozzle at the same radius when there is one,
else the radially adjacent nozzles on both sides, shared equally), each capped at ``v_max`` per
line; what does not fit moves one pitch further out, up to ``max_shift_pitches``.  Anything that
still does not fit is reported in ``FiringPlanner.warnings`` (never silently lost).

Determinism: the tile depends only on the machine profile and ``period_lines``; the output is a
pure function of (machine, runs, n), bit for bit.
"""
from __future__ import annotations

import math
from typing import Iterator

import numpy as np

__all__ = ["FiringPlanner", "firing", "DatapathError", "nozzle_volumes_pl", "band_binder",
           "hashed_uniform"]


class DatapathError(ValueError):
    """Coverage or machine data the data path cannot turn into drops; the message says what and where."""


# -- helpers ---------------------------------------------------------------------------------

def hashed_uniform(index: np.ndarray, salt: int = 0) -> np.ndarray:
    """Deterministic uniform numbers in [0, 1) from integer indices (splitmix64).

    index: int array of any shape -> float64 array of the same shape.
    """
    with np.errstate(over="ignore"):
        z = np.asarray(index, dtype=np.uint64) + np.uint64((0x9E3779B97F4A7C15 * (salt + 1)) & 0xFFFFFFFFFFFFFFFF)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def nozzle_volumes_pl(levels: np.ndarray, drop_volumes_pl) -> np.ndarray:
    """Total binder each nozzle deposited: levels uint8 (K, N) -> float64 (N,) picolitres."""
    levels = np.asarray(levels)
    vols = np.asarray(drop_volumes_pl, dtype=np.float64)
    out = np.zeros(levels.shape[1], dtype=np.float64)
    for lev in range(1, len(vols)):
        out += vols[lev] * np.count_nonzero(levels == lev, axis=0)
    return out


def band_binder(machine, nozzle_volume_pl: np.ndarray, lines: int, band_mm: float = 5.0):
    """Binder per unit area in radial bands, from the volume each nozzle deposited over ``lines`` lines.

    nozzle_volume_pl: float (N,) (e.g. from :func:`nozzle_volumes_pl`), deposited on ``lines``
    fully covered lines.  Bands are ``band_mm`` wide from the innermost nozzle's cell edge; a
    nozzle belongs to the band that holds its radius; a band's area is the ring its members'
    cells span (``pi*(hi**2 - lo**2) * lines / L``), counted once where heads overlap, so the
    figure does not depend on how the data path split a seam.  The last band (if narrower than
    half a band) is merged into the one before it.

    Returns ``(lo_mm (B,), hi_mm (B,), pl_per_mm2 (B,))``.
    """
    r = np.asarray(machine.nozzle_radius_mm, dtype=np.float64)
    v = np.asarray(nozzle_volume_pl, dtype=np.float64)
    if v.shape != r.shape:
        raise DatapathError(f"nozzle_volume_pl has shape {v.shape}, expected ({r.shape[0]},) (one per nozzle)")
    pitch = np.array([machine.heads[h].pitch_mm for h in machine.nozzle_head])
    r0 = float((r - pitch / 2).min())
    span = float((r + pitch / 2).max()) - r0
    nb = max(1, int(round(span / band_mm)))
    band = np.minimum(((r - r0) // band_mm).astype(np.int64), nb - 1)
    lo = np.full(nb, np.inf)
    hi = np.full(nb, -np.inf)
    np.minimum.at(lo, band, r - pitch / 2)
    np.maximum.at(hi, band, r + pitch / 2)
    vol = np.bincount(band, weights=v, minlength=nb)
    area = np.pi * (hi ** 2 - lo ** 2) * (lines / machine.lines_per_rev)
    return lo, hi, vol / area


def _as_index_array(a, name: str) -> np.ndarray:
    arr = np.asarray(a)
    if arr.ndim != 1 or not (arr.size == 0 or np.issubdtype(arr.dtype, np.integer)):
        raise DatapathError(f"runs: {name} must be a 1-D integer array, got dtype {arr.dtype} shape {arr.shape}")
    return arr.astype(np.int64, copy=False)


# -- the planner -------------------------------------------------------------------------------

class FiringPlanner:
    """Per-machine firing schedule; turns a slicer's coverage of revolution n into drop levels.

    Attributes (all read-only by convention):
      target_pl      float64 (N,)  target volume per covered line of each nozzle (0 where disabled)
      seam_weight    float64 (N,)  each nozzle's share of its radius (1 outside head overlaps)
      density_pl_mm2 float          the uniform binder target per unit area
      tile           uint8 (P, N)  the periodic schedule; line k of revolution n uses row (n*L+k) % P
      warnings       list[str]     work of disabled nozzles that could not be placed, etc.
    """

    #: a run copied by a Python slice costs about as much as masking this many bytes of a chunk
    LOOP_COST_BYTES = 10000

    def __init__(self, machine, period_lines: int = 4096, max_shift_pitches: int = 4):
        if not isinstance(period_lines, (int, np.integer)) or period_lines < 16:
            raise DatapathError(f"period_lines must be a whole number >= 16, got {period_lines!r}")
        self.machine = machine
        self.L = int(machine.lines_per_rev)
        self.N = int(machine.num_nozzles)
        self.period = int(period_lines)
        self.vols = np.asarray(machine.drop_volumes_pl, dtype=np.float64)
        if self.vols.shape != (2 ** machine.bits_per_pixel,):
            raise DatapathError(f"machine {machine.name}: drop_volumes_pl has {self.vols.size} entries, "
                                f"bits_per_pixel {machine.bits_per_pixel} needs {2 ** machine.bits_per_pixel}")
        self.warnings: list[str] = []
        self.max_shift_pitches = int(max_shift_pitches)
        self.pitch = np.array([machine.heads[h].pitch_mm for h in machine.nozzle_head], dtype=np.float64)
        self.seam_weight = self._seam_weights()
        self.density_pl_mm2 = machine.binder_fill * self.vols[-1] / float(self.pitch.min()) ** 2
        r = np.asarray(machine.nozzle_radius_mm, dtype=np.float64)
        full = self.density_pl_mm2 * (2 * np.pi * r / self.L) * self.pitch * self.seam_weight
        worst = int(np.argmax(full / self.vols[-1]))
        if full[worst] > self.vols[-1] * (1 + 1e-9):
            ok = machine.binder_fill * self.vols[-1] / full[worst]
            raise DatapathError(
                f"machine {machine.name}: binder_fill {machine.binder_fill} asks nozzle {worst} "
                f"(r = {r[worst]:.3f} mm) for {full[worst]:.3f} pl per line, more than the largest drop "
                f"({self.vols[-1]:g} pl); lower binder_fill to at most {ok:.4f} or raise lines_per_rev")
        self.target_pl = self._nozzle_outs(full)
        self.enabled = np.asarray(machine.nozzle_enabled, dtype=bool)
        self.tile = self._diffuse()

    # -- set-up ------------------------------------------------------------------------------
    def _seam_weights(self) -> np.ndarray:
        """Share (N,) of each nozzle's radius that it prints; nozzles of one radius sum to 1."""
        m = self.machine
        r = np.asarray(m.nozzle_radius_mm, dtype=np.float64)
        w = np.ones(self.N)
        touched = np.zeros(self.N, dtype=bool)
        for a, b in zip(m.heads, m.heads[1:]):
            p = min(a.pitch_mm, b.pitch_mm)
            lo, hi = b.radius_mm, a.last_radius_mm          # centres of the overlapping nozzles
            if hi < lo - 0.5 * p:
                if lo - hi > 1.5 * p:
                    self.warnings.append(f"heads {a.index} and {b.index} leave a radial gap of "
                                         f"{lo - hi - p:.4f} mm ({lo - hi:.4f} mm between nozzle centres); "
                                         f"that ring gets no binder")
                continue
            ia = np.arange(a.first, a.stop)[r[a.first:a.stop] >= lo - 0.5 * p]
            ib = np.arange(b.first, b.stop)[r[b.first:b.stop] <= hi + 0.5 * p]
            if np.any(touched[ia]) or np.any(touched[ib]):
                raise DatapathError(f"machine {m.name}: head {b.index} overlaps more than one other head at "
                                    f"the same radii; each radius may be shared by at most two heads")
            touched[ia] = touched[ib] = True
            if m.seam_policy == "hard":
                mid = 0.5 * (lo + hi)
                wb = lambda x: (x >= mid).astype(np.float64)  # noqa: E731
            else:   # feather: 1/(n+1) .. n/(n+1) across n overlapping positions
                wb = lambda x: np.clip((x - lo + p) / (hi - lo + 2 * p), 0.0, 1.0)  # noqa: E731
            w[ia] = 1.0 - wb(r[ia])
            w[ib] = wb(r[ib])
        return w

    def _nozzle_outs(self, full: np.ndarray) -> np.ndarray:
        """Move each disabled nozzle's target to its nearest enabled neighbours by radius (capped)."""
        m = self.machine
        c = full.copy()
        outs = list(m.nozzles_out)
        if not outs:
            return c
        r = np.asarray(m.nozzle_radius_mm, dtype=np.float64)
        en = np.asarray(m.nozzle_enabled, dtype=bool)
        cap = self.vols[-1]
        c[~en] = 0.0
        for j in outs:
            left = full[j]
            p = self.pitch[j]
            d = np.abs(r - r[j])
            cand = np.flatnonzero(en & (d <= (self.max_shift_pitches + 0.25) * p))
            # group candidates by distance in quarter pitches: same radius, +-1 pitch, +-2 ...
            ring = np.round(d[cand] / p * 2.0).astype(np.int64)
            for g in np.unique(ring):
                grp = cand[ring == g]
                while left > 1e-12:
                    room = cap - c[grp]
                    open_ = grp[room > 1e-12]
                    if open_.size == 0:
                        break
                    share = left / open_.size
                    give = np.minimum(cap - c[open_], share)
                    c[open_] += give
                    left -= float(give.sum())
                if left <= 1e-12:
                    break
            if left > 1e-9:
                self.warnings.append(f"disabled nozzle {j} (r = {r[j]:.3f} mm): {left:.3f} of {full[j]:.3f} pl "
                                     f"per line could not be moved to enabled nozzles within "
                                     f"{self.max_shift_pitches} pitches (they fire the largest drop already); "
                                     f"lower binder_fill or repair the head")
        return c

    def _diffuse(self) -> np.ndarray:
        """Sequential nearest-level error diffusion, P lines x N nozzles -> tile uint8 (P, N)."""
        P, N = self.period, self.N
        vols = self.vols
        mids = 0.5 * (vols[1:] + vols[:-1])
        c = self.target_pl
        # start phase: uniform within the quantisation step around this nozzle's target
        lev = np.clip(np.searchsorted(vols, c, side="right") - 1, 0, len(vols) - 2)
        gap = vols[lev + 1] - vols[lev]
        acc = (hashed_uniform(np.arange(N), salt=1) - 0.5) * gap
        tile = np.empty((P, N), dtype=np.uint8)
        for p in range(P):
            acc += c
            q = np.searchsorted(mids, acc)
            tile[p] = q
            acc -= vols[q]
        if np.any(~self.enabled):
            tile[:, ~self.enabled] = 0
        tile.setflags(write=False)
        return tile

    # -- producing levels ----------------------------------------------------------------------
    def _tile_and(self, mask: np.ndarray, a0: int) -> np.ndarray:
        """mask uint8 (count, N) of 0/255 -> in place tile rows (a0 + i) % P AND mask, returned."""
        P = self.period
        count = mask.shape[0]
        i = 0
        while i < count:
            t0 = (a0 + i) % P
            m = min(count - i, P - t0)
            np.bitwise_and(mask[i:i + m], self.tile[t0:t0 + m], out=mask[i:i + m])
            i += m
        return mask

    def check_runs(self, runs, n: int = 0):
        """Validate a slicer's CSR runs -> (offsets, start, stop) int64; DatapathError naming the fault."""
        try:
            offsets, start, stop = runs
        except (TypeError, ValueError):
            raise DatapathError(f"revolution {n}: runs(n) must return (offsets, start, stop), got "
                                f"{type(runs).__name__}") from None
        offsets = _as_index_array(offsets, "offsets")
        start = _as_index_array(start, "start")
        stop = _as_index_array(stop, "stop")
        L, N = self.L, self.N
        if offsets.shape != (L + 1,):
            raise DatapathError(f"revolution {n}: runs offsets has length {offsets.shape[0]}, expected "
                                f"L+1 = {L + 1} for machine {self.machine.name}")
        if offsets[0] != 0 or np.any(np.diff(offsets) < 0) or offsets[-1] != start.shape[0]:
            bad = np.flatnonzero(np.diff(offsets) < 0)
            where = f" (decreases at line {bad[0]})" if bad.size else ""
            raise DatapathError(f"revolution {n}: runs offsets must rise from 0 to len(start) = "
                                f"{start.shape[0]}{where}; got {offsets[0]}..{offsets[-1]}")
        if stop.shape != start.shape:
            raise DatapathError(f"revolution {n}: runs start has {start.shape[0]} entries, stop has {stop.shape[0]}")
        if start.size:
            bad = np.flatnonzero((start < 0) | (stop > N) | (stop < start))
            if bad.size:
                i = int(bad[0])
                k = int(np.searchsorted(offsets, i, side="right") - 1)
                raise DatapathError(f"revolution {n}, line {k}: run {i} covers nozzles {start[i]}:{stop[i]}, "
                                    f"outside 0:{N} or reversed; the slicer's runs are wrong")
            line = np.repeat(np.arange(L, dtype=np.int64), np.diff(offsets))
            same = line[1:] == line[:-1]
            bad = np.flatnonzero(same & (start[1:] < stop[:-1]))
            if bad.size:
                i = int(bad[0]) + 1
                raise DatapathError(f"revolution {n}, line {line[i]}: runs {i - 1} ({start[i - 1]}:{stop[i - 1]}) "
                                    f"and {i} ({start[i]}:{stop[i]}) overlap or are out of order; runs of a "
                                    f"line must be sorted and disjoint")
        return offsets, start, stop

    def levels_from_runs(self, runs, n: int, k0: int = 0, k1: int | None = None,
                         checked: bool = False) -> np.ndarray:
        """Drop levels uint8 (k1-k0, N) for lines k0..k1-1 of revolution n from CSR runs."""
        offsets, start, stop = runs if checked else self.check_runs(runs, n)
        N = self.N
        k1 = self.L if k1 is None else k1
        count = k1 - k0
        i0, i1 = int(offsets[k0]), int(offsets[k1])
        if i0 == i1:
            return np.zeros((count, N), dtype=np.uint8)
        nb = i1 - i0
        if nb * self.LOOP_COST_BYTES < count * N:
            # few runs for the chunk's size: copy each run's schedule bytes (no full-chunk mask)
            out = np.zeros((count, N), dtype=np.uint8)
            P, a0 = self.period, n * self.L + k0
            tile = self.tile
            offs = offsets[k0:k1 + 1].tolist()
            st, sp = start[i0:i1].tolist(), stop[i0:i1].tolist()
            for i in range(count):
                lo_, hi_ = offs[i] - i0, offs[i + 1] - i0
                if lo_ == hi_:
                    continue
                trow = tile[(a0 + i) % P]
                orow = out[i]
                for q in range(lo_, hi_):
                    orow[st[q]:sp[q]] = trow[st[q]:sp[q]]
            return out
        rows = np.repeat(np.arange(count, dtype=np.int64), np.diff(offsets[k0:k1 + 1]))
        base = rows * N
        bounds = np.empty(2 * nb + 2, dtype=np.int64)
        bounds[0] = 0
        bounds[1:-1:2] = base + start[i0:i1]
        bounds[2:-1:2] = base + stop[i0:i1]
        bounds[-1] = count * N
        vals = np.zeros(2 * nb + 1, dtype=np.uint8)
        vals[1::2] = 255
        mask = np.repeat(vals, np.diff(bounds)).reshape(count, N)
        return self._tile_and(mask, n * self.L + k0)

    def levels_from_coverage(self, coverage: np.ndarray, n: int, k0: int = 0) -> np.ndarray:
        """Drop levels uint8 (K, N) from a dense bool coverage (K, N) of lines k0..k0+K-1 of revolution n."""
        cov = np.asarray(coverage)
        if cov.ndim != 2 or cov.shape[1] != self.N or cov.dtype != np.bool_:
            raise DatapathError(f"revolution {n}: coverage must be bool (lines, {self.N}), got "
                                f"{cov.dtype} {cov.shape}")
        if k0 < 0 or k0 + cov.shape[0] > self.L:
            raise DatapathError(f"revolution {n}: coverage of lines {k0}..{k0 + cov.shape[0] - 1} is outside "
                                f"0..{self.L - 1}")
        mask = cov.view(np.uint8) * np.uint8(255)
        return self._tile_and(mask, n * self.L + k0)

    def revolution(self, slicer, n: int, chunk_lines: int = 4096) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(k0, levels uint8 (count, N))`` for lines k0..k0+count-1 of revolution n, in order.

        Uses ``slicer.runs(n)`` (never the dense coverage); chunks are fresh arrays the caller may keep.
        """
        if not isinstance(chunk_lines, (int, np.integer)) or chunk_lines < 1:
            raise DatapathError(f"chunk_lines must be a whole number >= 1, got {chunk_lines!r}")
        runs = self.check_runs(slicer.runs(n), n)
        for k0 in range(0, self.L, int(chunk_lines)):
            k1 = min(self.L, k0 + int(chunk_lines))
            yield k0, self.levels_from_runs(runs, n, k0, k1, checked=True)

    def firing(self, slicer, n: int) -> np.ndarray:
        """Dense drop levels uint8 (L, N) of revolution n (270 MB for helix-ref: prefer revolution())."""
        out = np.empty((self.L, self.N), dtype=np.uint8)
        for k0, lev in self.revolution(slicer, n):
            out[k0:k0 + lev.shape[0]] = lev
        return out


_cache: list = []   # [(machine, planner)] of the last machine used by firing()


def planner_for(machine) -> FiringPlanner:
    """The FiringPlanner of this machine object (cached: building one costs ~0.1-0.5 s)."""
    for m, p in _cache:
        if m is machine:
            return p
    p = FiringPlanner(machine)
    _cache[:] = [(machine, p)]
    return p


def firing(slicer, n: int, machine=None) -> np.ndarray:
    """Drop levels uint8 (L, N) of revolution n; ``machine`` defaults to ``slicer.machine``."""
    if machine is None:
        machine = getattr(slicer, "machine", None)
        if machine is None:
            raise DatapathError("firing(slicer, n): the slicer has no .machine; pass machine=...")
    return planner_for(machine).firing(slicer, n)
