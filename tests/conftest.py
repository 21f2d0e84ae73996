"""Shared test fixtures: the shared model corpus, free loopback ports, and processes that never outlive a test."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
MODELS = SHARED / "models"


@pytest.fixture(scope="session")
def shared_models() -> Path:
    """``../shared/models``; tests that need it skip cleanly where it is absent (a user's fresh clone)."""
    if not MODELS.is_dir():
        pytest.skip("../shared/models is not present beside the project (only the project's own tests run)")
    return MODELS


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nobody listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
