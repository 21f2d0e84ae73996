"""Slow-callback detection for the tests (issue 20, deliverable 2): every callback an asyncio loop runs in this
process is timed, and one that held its loop for 100 ms or more is recorded with what it was.

asyncio's own detection (``loop.set_debug(True)``, ``loop.slow_callback_duration = 0.1``) times a callback by
the wall clock, so on a busy machine it also reports a 5 ms callback that the kernel preempted for 200 ms: with
two busy processes beside the suite that is a flake, not a finding.  This watcher times the same thing
(``Handle._run``, the call asyncio's debug mode times) and subtracts the time the thread spent waiting on the
run queue (``/proc/thread-self/schedstat``, field 2: time runnable but not running).  What is left is the time
the callback itself took: its CPU, and whatever it waited on while holding the loop (SQLite, a file, a lock,
``time.sleep``) - exactly what blocks a loop on an idle machine too.

In-process: :func:`install` once (conftest does, for the whole session); :func:`watching` collects the slow
callbacks of one test.  In a subprocess (the daemon started by a test): ``tests/_site/sitecustomize.py`` installs
it when ``HELIX_LOOPWATCH_FILE`` is set, and each slow callback is appended to that file as one JSON line
(pid, argv, callback, ms), which the test's teardown reads (conftest).  ``HELIX_LOOP_DEBUG=1`` also turns on
asyncio's debug mode with ``slow_callback_duration = 0.1`` in the loops of this process, for its log lines.
"""
from __future__ import annotations

import asyncio
import json
import os
import sys
import threading
import time

THRESHOLD_S = float(os.environ.get("HELIX_LOOPWATCH_S", "0.1"))

_local = threading.local()
_orig_run = asyncio.events.Handle._run
_sinks: list = []           # callables(record) that want every slow callback of this process
_installed = False
_running: dict[int, list] = {}  # thread id -> [t0, seen_product_coroutine] of the callback it runs now
# the host's own code: this tree's package folder. Not any path holding "/helixhost/": a clone in a folder of
# that name (CI's /tmp/.../helixhost/) made the tests' own files and the simulator count as the host, and the
# watch charged the tests' Rig set-up and the simulator's start to the host's loop
_HOST = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "helixhost") + os.sep
_sampler_thread = None
_sampler_lock = threading.Lock()


def _run_delay_ns() -> int:
    """This thread's time on a run queue so far (runnable, not running), ns; 0 where /proc has no schedstat."""
    fd = getattr(_local, "fd", None)
    if fd is None:
        try:
            fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
        except OSError:
            fd = -1
        _local.fd = fd
    if fd < 0:
        return 0
    try:
        return int(os.pread(fd, 64, 0).split()[1])
    except (OSError, IndexError, ValueError):
        return 0


def describe(handle) -> str:
    """What the callback is: a task's coroutine with where it stood, else the callback's repr."""
    cb = getattr(handle, "_callback", None)
    task = getattr(cb, "__self__", None)
    if isinstance(task, asyncio.Task):
        coro = task.get_coro()
        code = getattr(coro, "cr_code", None) or getattr(coro, "gi_code", None)
        where = f" ({code.co_filename}:{code.co_firstlineno})" if code is not None else ""
        return f"Task {task.get_name()} step of {getattr(coro, '__qualname__', coro)!s}{where}"
    try:
        return repr(handle)[:300]
    except Exception:           # a repr that fails must not break the loop under test
        return f"<{type(handle).__name__}>"


def task_file(handle) -> str | None:
    """The source file of the coroutine a Task step runs (None for a plain callback)."""
    task = getattr(getattr(handle, "_callback", None), "__self__", None)
    if isinstance(task, asyncio.Task):
        code = getattr(task.get_coro(), "cr_code", None)
        return code.co_filename if code is not None else None
    return None


def _host_frames(frame) -> tuple[str | None, str | None]:
    """(the host's innermost coroutine frame, the host's innermost frame of any kind) on this stack, as
    "file:line name", or None: "host" is helixhost/ (the simulator in sim/ is the device, not the host)."""
    coro = anyf = None
    while frame is not None and coro is None:
        code = frame.f_code
        if code.co_filename.startswith(_HOST):
            where = f"{code.co_filename}:{frame.f_lineno} {code.co_name}"
            anyf = anyf or where
            if code.co_flags & 0x380:       # CO_COROUTINE | CO_ITERABLE_COROUTINE | CO_ASYNC_GENERATOR
                coro = where
        frame = frame.f_back
    return coro, anyf


def _sampler() -> None:
    """Every 20 ms: a callback running for more than half the threshold is looked at, and what host code is on
    its stack then is counted with it (the host caught in the act, not a callback held up by the machine)."""
    while True:
        time.sleep(0.02)
        now = time.monotonic()
        frames = None
        for tid, slot in list(_running.items()):
            if now - slot[0] > THRESHOLD_S / 2:
                frames = frames if frames is not None else sys._current_frames()
                coro, anyf = _host_frames(frames.get(tid))
                if anyf:
                    slot[1] = slot[1] or coro
                    slot[2][anyf] = slot[2].get(anyf, 0) + 1


def _where(counts: dict) -> str | None:
    """The host code a slow callback was caught in, most samples first: "file:line name (N samples)"."""
    if not counts:
        return None
    top = sorted(counts.items(), key=lambda kv: -kv[1])[:3]
    return "; ".join(f"{w} ({n}x)" for w, n in top)


def _start_sampler() -> None:
    global _sampler_thread
    with _sampler_lock:
        if _sampler_thread is None:
            _sampler_thread = threading.Thread(target=_sampler, name="loopwatch-sampler", daemon=True)
            _sampler_thread.start()


def _timed_run(self):
    if not _sinks:
        return _orig_run(self)
    if _sampler_thread is None:          # started with the first callback: processes without a loop get no thread
        _start_sampler()
    tid = threading.get_ident()
    slot = [time.monotonic(), None, {}]
    outer = _running.get(tid)
    _running[tid] = slot
    t0 = slot[0]
    w0 = _run_delay_ns()
    try:
        return _orig_run(self)
    finally:
        if outer is None:
            _running.pop(tid, None)
        else:
            _running[tid] = outer
        dt = time.monotonic() - t0
        if dt >= THRESHOLD_S:
            held = dt - (_run_delay_ns() - w0) / 1e9
            if held >= THRESHOLD_S:
                rec = {"pid": os.getpid(), "thread": threading.current_thread().name, "callback": describe(self),
                       "file": task_file(self), "host_coroutine": slot[1], "host_code": _where(slot[2]),
                       "ms": round(held * 1000, 1), "wall_ms": round(dt * 1000, 1)}
                for sink in list(_sinks):
                    try:
                        sink(rec)
                    except Exception:
                        pass


def install() -> None:
    """Time every callback of every asyncio loop in this process (idempotent)."""
    global _installed
    if _installed:
        return
    asyncio.events.Handle._run = _timed_run
    _installed = True
    if os.environ.get("HELIX_LOOP_DEBUG") == "1":
        orig_init = asyncio.BaseEventLoop.__init__

        def init(loop, *a, **kw):
            orig_init(loop, *a, **kw)
            loop.set_debug(True)
            loop.slow_callback_duration = THRESHOLD_S
        asyncio.BaseEventLoop.__init__ = init


class watching:
    """``with watching() as w: ...``: ``w.slow`` lists the slow callbacks (dicts) run in this process meanwhile."""

    def __init__(self):
        self.slow: list[dict] = []
        self._lock = threading.Lock()

    def _add(self, rec):
        with self._lock:
            self.slow.append(rec)

    def __enter__(self):
        install()
        _sinks.append(self._add)
        return self

    def __exit__(self, *exc):
        _sinks.remove(self._add)
        return False


def install_to_file(path: str) -> None:
    """In a subprocess: every slow callback appended to ``path`` as one JSON line (with this process's argv)."""
    install()

    def write(rec):
        rec = {**rec, "argv": " ".join(sys.argv)[:300]}     # read late: sitecustomize runs before argv is set
        with open(path, "a") as f:      # one short write per line: lines of several processes do not mix
            f.write(json.dumps(rec) + "\n")
    _sinks.append(write)
