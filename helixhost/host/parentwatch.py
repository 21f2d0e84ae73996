"""Worker processes die with the host: a kill -9 of the daemon leaves no slicing or derive worker behind.

Used by the pipeline's workers (:mod:`.pipeline_worker`) and the ledger's derive (:mod:`.ledger_tally`)."""
from __future__ import annotations

import multiprocessing
import os
import time


def _watch_parent(deathsig: bool = True) -> None:
    """Exit when the host process dies (kill -9 leaves no orphaned workers behind): on Linux the kernel
    SIGKILLs the worker when its parent dies (prctl PR_SET_PDEATHSIG; the workers are spawned by the pool's
    submit() on the host's spawner thread, :func:`helixhost.host.pipeline._spawner`, which lives as long as the
    process); elsewhere, and as a
    second guard, a thread that polls the parent pid. ``deathsig=False``: the poll alone, for a worker spawned
    from a short-lived thread (the kernel's signal follows the spawning thread, not the process)."""
    import threading
    # the pid the pool spawned us from (not getppid(): a host killed while this worker was still starting
    # has already left it to init, and the watch would then wait for init to die)
    parent = getattr(multiprocessing.parent_process(), "pid", None) or os.getppid()
    if deathsig:
        _die_with_parent(parent)
    elif os.getppid() != parent:
        os._exit(0)

    def run():
        while True:
            time.sleep(0.5)
            if os.getppid() != parent:
                os._exit(0)
    threading.Thread(target=run, name="parent-watch", daemon=True).start()


def _die_with_parent(parent: int) -> bool:
    """PR_SET_PDEATHSIG = SIGKILL for this process (Linux; False elsewhere or when it cannot be set)."""
    import sys
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes
        import signal
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(1, int(signal.SIGKILL), 0, 0, 0) != 0:         # 1 = PR_SET_PDEATHSIG
            return False
    except (OSError, AttributeError):
        return False
    if os.getppid() != parent:              # the parent died before the call: the signal will not come
        os._exit(0)
    return True
