"""Elevated scheduling for the daemon's timing-critical path, where the OS allows it (issue 20).

The daemon is one process with one event loop: the sender, the acks and credits, the drive's poll and the
sync check all run on the loop thread. That thread, and only it, asks for ``SCHED_RR`` (with
``SCHED_RESET_ON_FORK``: every thread and process it starts afterwards, the store's and pictures' worker
threads and the slicing workers, begins with normal scheduling and nice 0), or else a negative nice. The
worker threads of the loop's default executor also set their own nice back to 0 (:func:`worker_priority`):
under systemd's ``Nice=`` every thread starts elevated.

:func:`elevate` returns what the thread got, for the start-up log line and ``GET /api/version``.
"""
from __future__ import annotations

import concurrent.futures
import logging
import os
import threading

__all__ = ["elevate", "worker_priority", "describe", "worker_executor"]

log = logging.getLogger("helixhost.daemon")


def _policy_name(p: int) -> str:
    names = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_RR", "SCHED_FIFO", "SCHED_BATCH", "SCHED_IDLE")
             if hasattr(os, n)}
    return names.get(p & ~getattr(os, "SCHED_RESET_ON_FORK", 0), f"policy {p}")


def describe() -> dict:
    """The calling thread's scheduling: {"policy", "priority", "nice"}."""
    out: dict = {"policy": "unknown", "priority": 0, "nice": None}
    try:
        out["policy"] = _policy_name(os.sched_getscheduler(0))
        out["priority"] = os.sched_getparam(0).sched_priority
    except (AttributeError, OSError):
        pass
    try:
        out["nice"] = os.getpriority(os.PRIO_PROCESS, 0)
    except (AttributeError, OSError):
        pass
    return out


def elevate(mode: str = "auto", rt_priority: int = 10, nice: int = -5) -> dict:
    """Ask for elevated scheduling of the calling (loop) thread. ``mode``: auto (rr, else nice), rr, nice, off.
    Never raises: the answer says what was asked, what was got, and why not."""
    got = describe()
    asked = mode
    notes = []
    if mode == "off":
        return {**got, "asked": asked, "note": "server.scheduling is off"}
    if got["policy"] in ("SCHED_RR", "SCHED_FIFO"):
        return {**got, "asked": asked, "note": "already real-time (e.g. systemd CPUSchedulingPolicy=)"}
    if mode in ("auto", "rr"):
        try:
            flags = os.SCHED_RR | getattr(os, "SCHED_RESET_ON_FORK", 0)
            os.sched_setscheduler(0, flags, os.sched_param(int(rt_priority)))
            return {**describe(), "asked": asked, "note": "loop thread only; its threads and processes start "
                                                          "with normal scheduling (SCHED_RESET_ON_FORK)"}
        except (AttributeError, OSError) as e:
            notes.append(f"SCHED_RR refused ({getattr(e, 'strerror', None) or e}: needs root, CAP_SYS_NICE or "
                         f"systemd's CPUSchedulingPolicy=rr)")
    if mode in ("auto", "nice", "rr"):
        cur = got["nice"] if got["nice"] is not None else 0
        if cur <= nice:
            notes.append(f"nice {cur} already")
        else:
            try:
                os.setpriority(os.PRIO_PROCESS, 0, int(nice))
                notes.append(f"nice {nice} for the loop thread")
            except (AttributeError, OSError) as e:
                notes.append(f"nice {nice} refused ({getattr(e, 'strerror', None) or e}: needs root, "
                             f"CAP_SYS_NICE or systemd's Nice=)")
    return {**describe(), "asked": asked, "note": "; ".join(notes)}


def worker_priority(nice: int = 0) -> None:
    """In a worker thread or process: drop the elevated scheduling it may have inherited (SCHED_OTHER,
    niceness at least ``nice``). Harmless where nothing was elevated; never raises."""
    try:
        if os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0) in (os.SCHED_RR, os.SCHED_FIFO):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    try:
        tid = threading.get_native_id()
        if os.getpriority(os.PRIO_PROCESS, tid) < nice:
            os.setpriority(os.PRIO_PROCESS, tid, nice)   # raising the nice needs no privilege
    except (AttributeError, OSError):
        pass


def worker_executor(max_workers: int | None = None) -> concurrent.futures.ThreadPoolExecutor:
    """The loop's default executor (``asyncio.to_thread``, store calls, pictures): threads at normal priority."""
    return concurrent.futures.ThreadPoolExecutor(max_workers=max_workers, thread_name_prefix="helixhost-worker",
                                                 initializer=worker_priority)
