"""The daemon's log lines are written by a thread of their own (helixhost.host.logs): a log call on the event
loop never waits for its stdout or its file.

Judged with a real pipe that nobody reads: a synchronous handler's write blocks once the pipe's buffer is
full (64 KiB on Linux), which is what a service manager that lags, or a parent that never reads, does to a
daemon. The log calls must all return; once the pipe is read, every line arrives, in order, formatted."""
from __future__ import annotations

import logging
import os
import threading

import pytest

from helixhost.host import logs


@pytest.fixture
def pipe():
    """(read fd, stdout stream) of a pipe nobody reads yet; the root logger's handlers are restored after."""
    root = logging.getLogger()
    saved = (list(root.handlers), root.level)
    r, w = os.pipe()
    os.set_blocking(w, True)
    stream = os.fdopen(w, "w", buffering=1)
    try:
        yield r, stream
    finally:
        logs.stop_logging()
        for h in list(root.handlers):
            root.removeHandler(h)
        for h in saved[0]:
            root.addHandler(h)
        root.setLevel(saved[1])
        if not stream.closed:
            stream.close()
        os.close(r)


def test_log_calls_return_while_stdout_is_a_full_pipe_and_every_line_arrives(pipe):
    r, stream = pipe
    got: list[bytes] = []
    logs.setup_logging(None, stream=stream)
    log = logging.getLogger("helixhost.test.logs")
    n = 2000                                          # ~170 KB of lines: well past a pipe's buffer
    done = threading.Event()

    def emit():
        for i in range(n):
            log.info("line %05d of a daemon that is busy printing", i)
        done.set()
    t = threading.Thread(target=emit, daemon=True)
    t.start()
    # a synchronous handler blocks here for good (the pipe is full, nobody reads): a hang, not a slow call
    assert done.wait(20), "a log call waited for the pipe: the event loop would have stopped with it"
    reader = threading.Thread(target=lambda: got.extend(iter(lambda: os.read(r, 65536), b"")), daemon=True)
    reader.start()
    logs.stop_logging()                               # writes what is queued
    stream.close()
    reader.join(20)
    lines = b"".join(got).decode().splitlines()
    mine = [x for x in lines if "helixhost.test.logs" in x]
    assert len(mine) == n, (len(mine), lines[-3:])
    assert [int(x.split("line ")[1][:5]) for x in mine] == list(range(n))        # in order
    assert " INFO helixhost.test.logs: line 00000 of a daemon" in mine[0]


def test_a_stdout_nobody_reads_bounds_the_queue_and_the_drop_is_said(pipe):
    """Past the queue's bound the log calls still return; stdout and the file lose lines, counted, and the next
    line that fits is preceded by a WARNING with the count; the ring (GET /api/logs) keeps every line."""
    r, stream = pipe
    root = logging.getLogger()
    got: list[bytes] = []
    ring = logs.setup_logging(None, stream=stream, queue_lines=50)
    qh = next(h for h in root.handlers if isinstance(h, logs.DroppingQueueHandler))
    log = logging.getLogger("helixhost.test.logs")
    n = 3000                                          # the pipe holds ~800 such lines, the queue 50
    done = threading.Event()
    threading.Thread(target=lambda: ([log.info("line %05d of a daemon whose stdout nobody reads", i)
                                      for i in range(n)], done.set()), daemon=True).start()
    assert done.wait(20), "a log call waited for a full queue"
    assert qh.dropped > 0, "3000 lines fit a 50-line queue and a pipe"
    dropped = qh.dropped
    reader = threading.Thread(target=lambda: got.extend(iter(lambda: os.read(r, 65536), b"")), daemon=True)
    reader.start()
    import time
    t0 = time.monotonic()
    while qh.queue.full() and time.monotonic() - t0 < 20:    # the writer drains once the pipe is read
        time.sleep(0.01)
    assert qh.dropped == dropped
    log.info("after the reader came back")            # fits now: preceded by the notice
    logs.stop_logging()
    stream.close()
    reader.join(20)
    lines = b"".join(got).decode().splitlines()
    mine = [x for x in lines if "helixhost.test.logs" in x]
    notes = [x for x in lines if "log lines were dropped" in x]
    # one notice each time room came back after drops, each with the count since the one before
    counts = [int(x.split(" WARNING helixhost.logs: ")[1].split()[0]) for x in notes]
    assert notes and sum(counts) == dropped, (counts, dropped)
    assert len(mine) - 1 + dropped == n, (len(mine), dropped)     # every line written or counted
    assert lines.index(notes[-1]) == len(lines) - 2 and mine[-1].endswith("after the reader came back")
    assert sum("helixhost.test.logs" in x["line"] for x in ring.lines()) >= min(n, 2000)
