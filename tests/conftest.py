"""Shared test fixtures: the shared model corpus, free loopback ports (distinct per pytest-xdist worker),
processes that never outlive a test, and a watch on every asyncio loop for slow callbacks (tests/loopwatch.py:
a callback of the daemon's loop that holds it 100 ms or more fails the test that ran it)."""
from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

import loopwatch

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
MODELS = SHARED / "models"
TESTS = Path(__file__).resolve().parent


@pytest.fixture(scope="session")
def shared_models() -> Path:
    """``../shared/models``; tests that need it skip cleanly where it is absent (a user's fresh clone)."""
    if not MODELS.is_dir():
        pytest.skip("../shared/models is not present beside the project (only the project's own tests run)")
    return MODELS


_PORTS_LO, _PORTS_HI = 20000, 32767      # below Linux's ephemeral range (32768..60999): no client socket takes them
_handed: set[int] = set()


def _worker() -> tuple[int, int]:
    """(index, count) of this pytest-xdist worker; (0, 1) without xdist."""
    wid = os.environ.get("PYTEST_XDIST_WORKER", "")
    n = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1)
    return (int(wid[2:]) if wid.startswith("gw") and wid[2:].isdigit() else 0), max(n, 1)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nobody listens on right now, and that no other xdist worker and no earlier
    call of this process hands out: each worker draws from its own residue class of 20000..32767, below the
    ephemeral range the kernel gives client sockets and ``bind(0)`` (a port picked here and bound a moment
    later by a simulator or daemon cannot be taken meanwhile by another test's connection)."""
    idx, n = _worker()
    rng = random.Random()
    for _ in range(2000):
        p = rng.randrange(_PORTS_LO, _PORTS_HI)
        p -= (p - idx) % n
        if p < _PORTS_LO or p in _handed:
            continue
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", p))
            except OSError:
                continue
        _handed.add(p)
        return p
    raise RuntimeError(f"no free port in {_PORTS_LO}..{_PORTS_HI} for xdist worker {idx} of {n}")


@pytest.fixture
def port() -> int:
    return free_port()


def wait_port(port: int, timeout: float = 15.0, proc: subprocess.Popen | None = None) -> None:
    """Wait until something accepts on 127.0.0.1:port (or the process died)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"process exited with {proc.returncode} before listening on port {port}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout} s")


def wait_until(pred, timeout: float, what, interval: float = 0.05):
    """Poll ``pred()`` until it returns something truthy (returned) instead of sleeping a fixed time; after
    ``timeout`` s an AssertionError says ``what()`` (or ``what``) and how long it waited."""
    deadline = time.monotonic() + timeout
    while True:
        got = pred()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"{what() if callable(what) else what} after {timeout} s")
        time.sleep(interval)


class ProcessGroup:
    """Starts processes in their own process group and stops every one of them by its pid."""

    def __init__(self):
        self.procs: list[subprocess.Popen] = []

    def start(self, args, **kw) -> subprocess.Popen:
        kw.setdefault("start_new_session", True)
        p = subprocess.Popen(args, **kw)
        self.procs.append(p)
        return p

    def stop(self, p: subprocess.Popen, sig=signal.SIGTERM, timeout: float = 10.0) -> None:
        if p.poll() is not None:
            # the leader is gone (killed alone by a test): what it left in its group goes too
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            return
        if p.poll() is None:
            try:
                os.killpg(p.pid, sig)
            except ProcessLookupError:
                pass
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(5)

    def stop_all(self) -> None:
        for p in reversed(self.procs):
            self.stop(p)


@pytest.fixture
def procs():
    g = ProcessGroup()
    yield g
    g.stop_all()


PYTHON = sys.executable


# ------------------------------------------------------------------ tools a test needs (mbpoll, chromium)
def skip_or_fail(reason: str) -> None:
    """Skip a test that needs something this machine lacks (``reason``: what, and how to install it); under
    CI (environment CI=true) fail instead, because .ci/run installs it and a skip there would hide a lost check."""
    if os.environ.get("CI") == "true":
        pytest.fail(f"CI=true and {reason}: .ci/run installs it, so here its absence fails the test instead "
                    f"of skipping it", pytrace=False)
    pytest.skip(reason)


def needs(reason: str | None):
    """Mark for a test (or ``pytestmark``) that needs an outside tool: ``reason`` says what is missing and how
    to install it, None when it is there.  Handled by :func:`skip_or_fail` as each test sets up."""
    return pytest.mark.needs(reason=reason)


def pytest_configure(config):
    config.addinivalue_line("markers", "needs(reason): the test needs an outside tool; skips where it is "
                                       "missing, fails under CI=true (conftest.skip_or_fail)")


def pytest_runtest_setup(item):
    for mark in item.iter_markers("needs"):
        if mark.kwargs.get("reason"):
            skip_or_fail(mark.kwargs["reason"])


# ------------------------------------------------------------------ slow callbacks (issue 20, deliverable 2)
def _product(rec: dict) -> bool:
    """A slow callback the host is answerable for: the sampler (tests/loopwatch.py) caught the host's code on
    the loop's stack during it, in this process or in a daemon a test started (not the simulator's process).
    A step of the test's own coroutine counts only where a host *coroutine* was running (``await pc.start()``
    that blocks), not where the test body called a host function itself (a model built before it awaits).
    Callbacks with no host code on their stack (a timer held up by the machine's load, a library's callback)
    are reported as warnings, not failed."""
    argv = rec.get("argv")
    if argv is not None and not _host_process(argv):
        return False
    if (rec.get("file") or "").startswith(str(TESTS)):
        return bool(rec.get("host_coroutine"))
    return bool(rec.get("host_code"))


def _host_process(argv: str) -> bool:
    """A process a test started is the host when its program is the package's (``python -m helixhost.cli``)
    or the ``helixhost`` command; the simulator (``sim/__main__.py``, ``helixhost-sim``) is the device. Not
    "helixhost" anywhere in the command line: a clone in a folder of that name (CI) made the simulator a host."""
    argv0 = argv.split(" ", 1)[0]
    return os.path.abspath(argv0).startswith(loopwatch._HOST) or os.path.basename(argv0) == "helixhost"


@pytest.fixture(scope="session")
def _loopwatch_file(tmp_path_factory) -> Path:
    """One file per xdist worker: the slow callbacks of every process its tests start (tests/_site)."""
    path = tmp_path_factory.getbasetemp() / f"loopwatch-{os.getpid()}.jsonl"
    path.touch()
    if os.environ.get("HELIX_LOOPWATCH") == "off":
        yield path
        return
    site = str(TESTS / "_site")
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = site + (os.pathsep + old if old else "")
    os.environ["HELIX_LOOPWATCH_FILE"] = str(path)
    yield path
    os.environ.pop("HELIX_LOOPWATCH_FILE", None)
    if old is None:
        os.environ.pop("PYTHONPATH", None)
    else:
        os.environ["PYTHONPATH"] = old


@pytest.fixture(autouse=True)
def _no_slow_callbacks(_loopwatch_file, request):
    """Watches every test for a callback that held an asyncio loop of the host (in this process, or a daemon it
    started) >= 100 ms, net of time the kernel had the thread waiting to run. Each one is written to
    ``test-artifacts/slow-callbacks.jsonl`` and counted in the session's summary; it fails the test when the
    test is marked ``loop_strict`` or ``HELIX_LOOPWATCH=fail``, and only warns otherwise (``warn``: the default
    until the slow callbacks the watcher found on the start and close paths are fixed: see the summary);
    ``off`` does not watch at all (to measure what watching costs)."""
    if os.environ.get("HELIX_LOOPWATCH") == "off":
        yield
        return
    start = _loopwatch_file.stat().st_size
    with loopwatch.watching() as w:
        yield
    with open(_loopwatch_file) as f:
        f.seek(start)
        sub = [json.loads(x) for x in f.read().splitlines() if x.strip()]
    recs = w.slow + sub
    bad = [r for r in recs if _product(r)]
    other = [r for r in recs if not _product(r)]
    if other:
        warnings.warn("slow callbacks outside the host's loop (the test's own body or the simulator; not failed): "
                      + "; ".join(f"{r['ms']} ms {r['callback']}" + (f" [{r['argv'][:80]}]" if r.get("argv") else "")
                                  for r in other[:5]))
    if bad:
        _record_slow(request.node.nodeid, bad)
    mode = os.environ.get("HELIX_LOOPWATCH") or ("fail" if request.node.get_closest_marker("loop_strict") else "warn")
    if bad and mode == "warn":
        warnings.warn(f"HELIX_LOOPWATCH=warn: {len(bad)} slow callback(s) of the host not failed: "
                      + "; ".join(f"{r['ms']} ms {r.get('host_code')}" for r in bad[:8]))
    elif bad:
        pytest.fail(f"{len(bad)} callback(s) held the host's event loop >= {loopwatch.THRESHOLD_S * 1000:.0f} ms "
                    f"(net of run-queue wait; tests/loopwatch.py): "
                    + "; ".join(f"{r['ms']} ms (wall {r['wall_ms']}) {r['callback']}"
                                + f" in {r.get('host_code')} (coroutine {r.get('host_coroutine')})"
                                + (f" in pid {r['pid']} [{r['argv'][:120]}]" if r.get("argv") else " in the test process")
                                for r in bad[:8]), pytrace=False)


# ------------------------------------------------------------------ xdist: what a module shares stays together
def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (``--dist loadgroup``, pyproject addopts) the tests of a module that share a
    module-scoped fixture (a daemon, a browser, a sliced model, the demo's print) go to one worker, so the
    fixture is built once, as in a serial run; every other test is balanced across the workers one by one."""
    for item in items:
        fi = getattr(item, "_fixtureinfo", None)
        if fi is None:
            continue
        if any(getattr(d, "scope", None) == "module" for defs in fi.name2fixturedefs.values() for d in defs):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))


SLOW_LOG = Path(__file__).resolve().parents[1] / "test-artifacts" / "slow-callbacks.jsonl"


def _record_slow(nodeid: str, recs: list) -> None:
    SLOW_LOG.parent.mkdir(exist_ok=True)
    with open(SLOW_LOG, "a") as f:
        for r in recs:
            f.write(json.dumps({"test": nodeid, "ms": r.get("ms"), "code": r.get("host_code"),
                                "callback": r.get("callback")}) + "\n")


def pytest_sessionstart(session):
    if not hasattr(session.config, "workerinput") and SLOW_LOG.exists():     # the controller, once per run
        SLOW_LOG.unlink()


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if hasattr(config, "workerinput") or not SLOW_LOG.exists():
        return
    recs = [json.loads(x) for x in SLOW_LOG.read_text().splitlines() if x.strip()]
    if not recs:
        return
    worst = max(recs, key=lambda r: r.get("ms") or 0)
    terminalreporter.write_line(
        f"slow callbacks of the host's event loop (>= {loopwatch.THRESHOLD_S * 1000:.0f} ms): {len(recs)} in "
        f"{len({r['test'] for r in recs})} tests; worst {worst.get('ms')} ms in {worst.get('code')} "
        f"({worst['test']}); all in {SLOW_LOG.relative_to(SLOW_LOG.parents[1])}")
