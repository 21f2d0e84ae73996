"""numba kernel of the preflight's per-revolution figures (helixhost.planning.estimate), imported
only where numba is (helixhost.geometry.sweep_jit.available()).  The same sums in the same order
as the numpy path (np.bincount adds each run's weight to its part in run order), so the figures are
identical."""
import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def rev_figures(offsets, start, stop, who, n, P, cums, vols, cum_area, nparts):
    """(binder units, sample area, samples) per part of one revolution's runs: run i on line k fires
    tile row (n*L + k) mod P; its binder is sum_t vols[t] * (cums[t, row, stop] - cums[t, row, start])."""
    L = len(offsets) - 1
    binder = np.zeros(nparts)
    area = np.zeros(nparts)
    samples = np.zeros(nparts)
    T = len(vols)
    for k in range(L):
        row = (n * L + k) % P
        for i in range(offsets[k], offsets[k + 1]):
            a = start[i]
            b = stop[i]
            vol = 0.0
            for t in range(T):
                vol += vols[t] * (np.int64(cums[t, row, b]) - np.int64(cums[t, row, a]))
            w = who[i]
            if w < 0:
                w = 0
            binder[w] += vol
            area[w] += cum_area[b] - cum_area[a]
            samples[w] += np.float64(b - a)
    return binder, area, samples
