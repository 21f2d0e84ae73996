"""The slicer's compiled sweep compiles beside the jobs (issue 20: ``helixhost demo`` on a fresh install must not
wait seconds for numba): a warm worker defers it, slices with the numpy sweep (the same runs) and switches once a
thread has compiled the kernels or loaded them from numba's cache; and a read-only install whose user has no
writable home caches them in the temp dir instead of failing the import. Each case runs in its own process (the
compiled state is per process)."""
from __future__ import annotations

import subprocess
import sys
import time

import pytest

pytest.importorskip("numba")

_BACKGROUND = """
import numpy as np
from helixhost.geometry import sweep_jit
from helixhost.geometry.builtin import propeller
from helixhost.geometry.machine import Machine
from helixhost.geometry.slicer import HelixSlicer
m = Machine.load("helix-mini")
assert sweep_jit.defer() is True
job = HelixSlicer(propeller(m), m)
revs = list(job.revolutions)                 # slices: on numpy, nothing compiles on the way
assert sweep_jit._JIT is None and not sweep_jit.available()
plain = [job._runs_raw(n) for n in revs]
assert job.last_faces is None                # the numpy sweep has no face labels
import threading, time
go = threading.Event()       # a worker's "idle": the thread waits for it before it compiles
t = sweep_jit.compile_in_background(HelixSlicer(propeller(m), m), revs[0], when=go.is_set, max_wait_s=600)
assert t is not None
time.sleep(1.0)
assert t.is_alive() and not sweep_jit.available() and sweep_jit._runs is None     # not even started
go.set()
t.join(600)
assert sweep_jit.available() is True and job.runs_faces(revs[3]) is not None
for n, p in zip(revs, plain):
    assert all(np.array_equal(a, b) for a, b in zip(job._runs_raw(n), p)), n
assert sweep_jit.defer() is False            # decided: nothing to defer
print("OK", len(revs))
"""


def test_a_warm_worker_compiles_once_idle():
    from helixhost.host import pipeline_worker as pw
    saved = dict(pw._CALLS)
    try:
        pw._CALLS.update(busy=0, last=time.monotonic())
        assert not pw._idle()                                   # just called
        pw._CALLS["last"] -= pw.JIT_IDLE_S + 0.1
        assert pw._idle()
        pw._CALLS["busy"] = 1                                   # a call running
        assert not pw._idle()
    finally:
        pw._CALLS.update(saved)


def test_deferred_sweep_slices_on_numpy_then_switches_to_the_same_runs():
    r = subprocess.run([sys.executable, "-c", _BACKGROUND], capture_output=True, text=True, timeout=660)
    assert r.returncode == 0 and r.stdout.startswith("OK"), r.stdout[-2000:] + r.stderr[-3000:]


_NO_LOCATOR = """
import os, sys, tempfile
import numba.core.caching as nc
# neither the package folder nor the home can hold the cache (root writes anywhere: play it)
nc.CacheImpl._locator_classes = [c for c in nc.CacheImpl._locator_classes
                                 if c.__name__ not in ("InTreeCacheLocator", "UserWideCacheLocator")]
os.environ.pop("NUMBA_CACHE_DIR", None)
tempfile.tempdir = sys.argv[1]
try:
    import helixhost.geometry._sweep_kernels
except RuntimeError as e:
    assert "no locator available" in str(e), e
else:
    sys.exit("numba found a cache locator: the case is not played")
sys.modules.pop("helixhost.geometry._sweep_kernels", None)
from helixhost.geometry import sweep_jit
assert sweep_jit.available() is True
from helixhost.planning import estimate
assert estimate._kernel() is not None
print("OK", os.environ["NUMBA_CACHE_DIR"])
"""


@pytest.mark.parametrize("planted", [False, True])
def test_kernels_cache_in_the_temp_dir_where_no_locator_can(tmp_path, planted):
    import os
    mine = tmp_path / f"helixhost-numba-cache-{os.getuid()}"
    if planted:              # a folder others may write (numba loads code from it): not used, a private one is
        mine.mkdir()
        mine.chmod(0o777)
    r = subprocess.run([sys.executable, "-c", _NO_LOCATOR, str(tmp_path)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0 and r.stdout.startswith("OK"), r.stdout[-2000:] + r.stderr[-3000:]
    used = r.stdout.split()[1]
    assert used.startswith(str(tmp_path / "helixhost-numba-cache-"))
    assert (used != str(mine)) == planted, used
    assert not os.stat(used).st_mode & 0o077                  # this user's alone
