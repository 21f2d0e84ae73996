"""The daemon's log lines are written by a thread of their own (helixhost.host.logs): a log call on the event
loop never waits for its stdout or its file.

Judged with a real pipe that nobody reads: a synchronous handler's write blocks once the pipe's buffer is
full (64 KiB on Linux), which is what a service manager that lags, or a parent that never reads, does to a
daemon. The log calls must all return; once the pipe is read, every line arrives, in order, formatted."""
from __future__ import annotations

import logging
import os
import threading

from helixhost.host import logs


def test_log_calls_return_while_stdout_is_a_full_pipe_and_every_line_arrives():
    root = logging.getLogger()
    saved = (list(root.handlers), root.level)
    r, w = os.pipe()
    os.set_blocking(w, True)
    stream = os.fdopen(w, "w", buffering=1)
    got: list[bytes] = []
    try:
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
