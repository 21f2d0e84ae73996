"""A worker spawned from a short-lived thread (the ledger's derive pool, spawned from a to_thread worker) exits
when its host dies by kill -9: judged by the worker's pid vanishing, read from /proc (found orphaned for an hour
after test runs before the derive workers watched their parent)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

HOST = r"""
import concurrent.futures, multiprocessing, os, sys, threading, time
from helixhost.host.parentwatch import _watch_parent

def spawn():
    ex = concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                                initializer=_watch_parent, initargs=(False,))
    print(ex.submit(os.getpid).result(), flush=True)
    globals()["ex"] = ex

t = threading.Thread(target=spawn)     # the pool spawned from a thread that then ends
t.start(); t.join()
time.sleep(60)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_derive_worker_dies_with_its_host_killed():
    host = subprocess.Popen([sys.executable, "-c", HOST], stdout=subprocess.PIPE, text=True)
    try:
        worker = int(host.stdout.readline())
        assert os.path.exists(f"/proc/{worker}")
        time.sleep(1.0)                             # the spawning thread has ended: the worker must live on
        assert os.path.exists(f"/proc/{worker}"), "the worker died with its spawning thread"
        os.kill(host.pid, signal.SIGKILL)
        host.wait(10)
        deadline = time.monotonic() + 10
        while os.path.exists(f"/proc/{worker}") and time.monotonic() < deadline:
            time.sleep(0.1)
        gone = not os.path.exists(f"/proc/{worker}")
        if not gone:
            os.kill(worker, signal.SIGKILL)
        assert gone, f"worker {worker} outlived its killed host"
    finally:
        if host.poll() is None:
            host.kill()
