"""Compiled inner loops of the slicer's sweep (numba), used when numba imports.

:mod:`helixhost.geometry.sweep` builds the (edge a, edge b, line range) pieces of a revolution with
numpy; what is left is a loop over ~10^6 (piece, line) pairs per dense helix-ref revolution, each a
dozen floating-point operations, and over the crossings it finds.  In numpy every operation is a
pass over memory; here the loop is compiled once (numba's on-disk cache) and each pair is done in
registers.  The arithmetic is the slicer's, operation for operation and without fast-math (no
reassociation, no fused multiply-add), so the crossings are bit-identical to the numpy paths':
``tests/test_slicer_sweep.py`` compares the three run for run.

:func:`available` says whether the compiled path can be used (``HELIXHOST_NO_JIT=1`` turns it off).
Compiling takes seconds (~5 s of one core on a 2-core machine, once: numba's on-disk cache keeps the result);
a slicing worker does it in a thread once it is idle (:func:`compile_in_background`), one process at a time,
and slices with the numpy sweep (the same runs) until it is done, so no job waits for it (issue 20). Where the package
folder cannot hold numba's cache and neither can the user's home (a read-only install, a service user
without a home), the cache goes to a folder of the system's temp dir instead of failing the import.
"""
from __future__ import annotations

import logging
import os
import threading

import numpy as np

log = logging.getLogger("helixhost.slicer")

_JIT = None
_BG: threading.Thread | None = None      # compiling in the background (compile_in_background)
_DEFER = False                           # defer(): the kernels are left to compile_in_background
# faces whose own angular sector spans at most this many lines use it as their filter (a few more
# pairs, no arc tangents); wider ones get the hull of the band's slice of them (fewer pairs)
FACE_LINES = 48.0


def _off() -> bool:
    return os.environ.get("HELIXHOST_NO_JIT", "") not in ("", "0")


def available() -> bool:
    """True when numba imports (and HELIXHOST_NO_JIT is not set); compiles on first use. False while
    :func:`compile_in_background` has not finished, or after :func:`defer` (the caller takes the numpy sweep
    meanwhile)."""
    global _JIT
    if _JIT is None:
        if _off():
            _JIT = False
        elif _BG is not None or _DEFER:
            return False
        else:
            try:
                _build()
                _JIT = True
            except ImportError:
                _JIT = False
    return _JIT


def defer() -> bool:
    """From now on this process does not compile the kernels on first use: :func:`available` is False until
    :func:`compile_in_background` has done it. False when that is decided already (compiled, or no numba)."""
    global _DEFER
    if _JIT is not None or _off():
        return False
    _DEFER = True
    return True


def undefer() -> None:
    """Back to compiling on first use (after :func:`defer` with nothing to hand :func:`compile_in_background`)."""
    global _DEFER
    _DEFER = False


def compile_in_background(slicer, n: int, when=None, max_wait_s: float = 60.0) -> threading.Thread | None:
    """Compile the kernels (or load them from numba's cache) in a thread, by sweeping revolution ``n`` of
    ``slicer`` (a slicer the caller no longer uses: the signatures a slicer calls them with), one process of
    this user at a time (a lock file: a second worker then loads what the first compiled). ``when``: a
    callable; the thread starts once it answers True (e.g. the worker is idle: a compile holds the GIL and a
    core for seconds) or ``max_wait_s`` have passed. Until it is done, :func:`available` is False and slicers
    take the numpy sweep: the same runs (no face labels, which only the estimate uses; it compiles at once
    through :func:`available`). None when there is nothing to do."""
    global _BG
    if _JIT is not None or _BG is not None or _off():
        return None

    def run():
        global _JIT
        import time
        t_end = time.monotonic() + max_wait_s
        while when is not None and time.monotonic() < t_end and not when():
            time.sleep(0.25)
        ok = False
        try:
            with _compile_lock():
                _build()
                for g in slicer._groups:
                    group_runs(slicer, g, n)
            ok = True
        except ImportError:
            pass
        except Exception as e:          # the numpy sweep stays (the same runs); say why
            log.warning("the slicer's compiled sweep did not compile (%s: %s): slicing with numpy",
                        type(e).__name__, e)
        _JIT = ok
    _BG = threading.Thread(target=run, name="sweep-jit", daemon=True)
    _BG.start()
    return _BG


def _uid() -> int:
    return os.getuid() if hasattr(os, "getuid") else 0


class _compile_lock:
    """An exclusive lock file per kernel source (in the temp dir): one compile at a time across processes."""

    def __enter__(self):
        import fcntl
        import hashlib
        import tempfile
        tag = hashlib.sha1(os.path.abspath(__file__).encode()).hexdigest()[:12]
        path = os.path.join(tempfile.gettempdir(), f"helixhost-jit-{_uid()}-{tag}.lock")
        try:
            self.f = open(path, "a")
            fcntl.flock(self.f, fcntl.LOCK_EX)
        except OSError:                 # no lock to be had: compile anyway (only slower with company)
            self.f = None
        return self

    def __exit__(self, *exc):
        if self.f is not None:
            self.f.close()              # releases the lock


def import_kernels(name: str):
    """Import the numba kernel module ``name`` (``helixhost.geometry._sweep_kernels``, ...). Its functions
    are cached (``cache=True``): where neither the package folder nor the user's home can hold numba's
    cache, numba refuses at import ("no locator available"); then the cache goes to the temp dir."""
    import importlib
    import sys
    try:
        return importlib.import_module(name)
    except RuntimeError as e:
        if "no locator available" not in str(e):
            raise
        import numba.core.config as nc
        d = _private_cache_dir()
        log.info("numba cannot cache beside %s (%s): its cache goes to %s", name, e, d)
        os.environ["NUMBA_CACHE_DIR"] = d
        nc.reload_config()
        sys.modules.pop(name, None)
        return importlib.import_module(name)


def _private_cache_dir() -> str:
    """``<tmp>/helixhost-numba-cache-<uid>``, this user's alone (numba loads compiled code from it: a folder
    someone else made or can write is not used; a fresh private one is made instead)."""
    import stat
    import tempfile
    d = os.path.join(tempfile.gettempdir(), f"helixhost-numba-cache-{_uid()}")
    try:
        os.makedirs(d, mode=0o700, exist_ok=True)
        st = os.lstat(d)
        if stat.S_ISDIR(st.st_mode) and st.st_uid == _uid() and not st.st_mode & 0o022:
            return d
    except OSError:
        pass
    return tempfile.mkdtemp(prefix="helixhost-numba-cache-")


_runs = None
_rev_keys = None
_sort_keys = None


def _build():
    global _runs, _rev_keys, _sort_keys
    kn = import_kernels(__package__ + "._sweep_kernels")
    _runs, _rev_keys, _sort_keys = kn.runs, kn.rev_keys, kn.sort_keys


def _grid_tables(grid):
    if not hasattr(grid, "tabs"):
        U = grid.U
        grid.tabs = np.ascontiguousarray(np.stack([t for t, _ in grid.heads]))
        grid.firsts = np.array([f for _, f in grid.heads], dtype=np.int64)
        # buckets no wider than the closest two radii, each holding its first index into U (a
        # starting guess: the kernel corrects it both ways, so rounding here cannot change J)
        gap = float(np.diff(U).min()) if len(U) > 1 else 1.0
        span = float(U[-1] - U[0]) if len(U) > 1 else 1.0
        nb = int(min(max(span / max(gap, 1e-12), 1.0) * 1.5 + 2, 1 << 22))
        grid.b0 = float(U[0])
        grid.binv = nb / (span * 1.0000001 + 1e-300)
        edges = grid.b0 + np.arange(nb) / grid.binv
        grid.bucket = np.searchsorted(U, edges, "left").astype(np.int64)
    return grid


def face_bits(sl) -> int:
    """Bits of a face id in the sort key, or 0 (no face labels) when the key would not fit 63 bits."""
    fb = max(1, int(sl.num_faces - 1).bit_length())
    G1 = max(len(g.grid.U) for g in sl._groups) + 1
    return fb if (sl.machine.lines_per_rev * G1).bit_length() + fb + 1 <= 62 else 0


def group_runs(sl, g, n: int):
    """The compiled sweep of group ``g`` in revolution ``n`` -> its runs as lists of (line, start,
    stop, face) arrays (unsorted across heads), like :func:`helixhost.geometry.sweep.group_runs`
    plus the face that closes each run (-1 everywhere when face ids do not fit the key)."""
    from .sweep import band
    m = sl.machine
    zl, faces = band(sl, g, n)
    if len(faces) == 0:
        return [], [], [], []
    grid = _grid_tables(g.grid)
    G1 = len(grid.U) + 1
    FB = getattr(sl, "_face_bits", None)
    if FB is None:
        FB = sl._face_bits = face_bits(sl)
    key, pairs = _rev_keys(faces, sl._f_zmin, sl._f_zmid, sl._f_zmax, sl._f_edges, sl._f_all, sl._f_a0, sl._f_aw,
                           FACE_LINES, *sl._edge_cols,
                           zl, g.cos, g.sin, float(g.rmin), float(m.phi0_rad + g.phase), grid.U,
                           grid.bucket, grid.b0, grid.binv, G1, FB if FB else 0)
    sl.last_stats["pairs"] += int(pairs)
    sl.last_stats["crossings"] += len(key)
    if len(key) == 0:
        return [], [], [], []
    key = _sort_keys(key, G1, FB if FB else 0, len(zl))
    line, a, b, f = _runs(key, G1, FB, grid.tabs, grid.firsts)
    if not FB:
        f[:] = -1
    return [line], [a], [b], [f]
