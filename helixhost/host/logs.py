"""Daemon logging: plain lines to stdout and a rotating file, and an in-memory ring for the API.

``setup_logging(settings, verbose=0) -> RingBufferHandler`` configures the root logger:

* stdout: ``2026-12-14 10:00:00,123 INFO helixhost.daemon: message``
* ``settings.server.log_file`` (if set): the same lines, ``RotatingFileHandler`` with
  ``log_max_bytes`` / ``log_backups``
* a :class:`RingBufferHandler` keeping the last ``log_ring_lines`` lines for ``GET /api/logs`` and
  streaming new ones to WebSocket subscribers (thread-safe: records from any thread).

The stdout and file handlers write on a thread of their own (stdlib ``QueueHandler`` and ``QueueListener``,
as Klipper's ``queuelogger.py`` does): a log line from the event loop is a queue put, never a write. A
write blocks when its pipe is full (a service manager's reader that lags, a test's unread pipe) or the
disk throttles dirty pages (another process writing gigabytes): the daemon's loop, which feeds the inkjet
driver, must not wait for either. The ring stays in the logging call (memory only). The listener drains its
queue at exit (``atexit``); a process killed with SIGKILL loses the lines still queued (milliseconds' worth).
The queue is bounded (``QUEUE_LINES``): a stdout nobody reads must not grow the daemon's memory without end.
Past the bound, lines are dropped from stdout and the file only (the ring keeps them) and counted; the next
line that fits is preceded by a WARNING saying how many were dropped and why.
"""
from __future__ import annotations

import asyncio
import atexit
import collections
import logging
import logging.handlers
import queue
import sys
import threading
import time

FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class RingBufferHandler(logging.Handler):
    """Keeps the last ``capacity`` formatted records; ``lines(n)``; ``subscribe()`` for live lines.

    Each entry is a dict ``{"time": float epoch, "level": "INFO", "logger": name, "line": text}``.
    """

    def __init__(self, capacity: int = 2000, level=logging.NOTSET):
        super().__init__(level)
        self.setFormatter(logging.Formatter(FORMAT))
        self._buf: collections.deque = collections.deque(maxlen=int(capacity))
        self._lock2 = threading.Lock()
        self._subs: list[tuple[asyncio.AbstractEventLoop, asyncio.Queue]] = []

    def emit(self, record: logging.LogRecord) -> None:
        try:
            entry = {"time": record.created, "level": record.levelname, "logger": record.name,
                     "line": self.format(record)}
        except Exception:
            self.handleError(record)
            return
        with self._lock2:
            self._buf.append(entry)
            subs = list(self._subs)
        for loop, q in subs:
            try:
                loop.call_soon_threadsafe(_put_nowait_drop, q, entry)
            except RuntimeError:       # loop closed
                self.unsubscribe(q)

    def lines(self, n: int | None = None) -> list[dict]:
        """The last ``n`` entries (all if None), oldest first."""
        with self._lock2:
            items = list(self._buf)
        if n is not None:
            items = items[-max(0, int(n)):] if n > 0 else []
        return items

    def subscribe(self, maxsize: int = 1000) -> asyncio.Queue:
        """A queue receiving every new entry (call from the event loop; slow readers lose lines)."""
        q: asyncio.Queue = asyncio.Queue(maxsize)
        with self._lock2:
            self._subs.append((asyncio.get_running_loop(), q))
        return q

    def unsubscribe(self, q: asyncio.Queue) -> None:
        with self._lock2:
            self._subs = [(lp, qq) for lp, qq in self._subs if qq is not q]


def _put_nowait_drop(q: asyncio.Queue, item) -> None:
    try:
        q.put_nowait(item)
    except asyncio.QueueFull:
        pass


#: log lines waiting for the writer thread at most (about 1 KB each as records): past it they are dropped
QUEUE_LINES = 10000


class DroppingQueueHandler(logging.handlers.QueueHandler):
    """A QueueHandler onto a bounded queue that drops (and counts) a line the writer has no room for, instead
    of raising queue.Full into the logging call; the next line that fits is preceded by a notice."""

    def __init__(self, q: queue.Queue):
        super().__init__(q)
        self.dropped = 0                 # lines dropped in all
        self._pending = 0                # dropped since the last notice

    def enqueue(self, record: logging.LogRecord) -> None:
        try:
            if self._pending:
                n = self._pending
                note = logging.LogRecord("helixhost.logs", logging.WARNING, __file__, 0,
                                         "%d log lines were dropped from stdout and the log file: the writer "
                                         "did not keep up (a stdout nobody reads, a stalled disk); GET /api/logs "
                                         "still has them", (n,), None)
                self.queue.put_nowait(self.prepare(note))
                self._pending = 0
            self.queue.put_nowait(record)
        except queue.Full:
            self.dropped += 1
            self._pending += 1


class _Listener(logging.handlers.QueueListener):
    """The writer thread; stopping it waits at most ``STOP_S`` for the queued lines (a stdout that nobody
    reads would otherwise hold the process at exit for good)."""
    STOP_S = 5.0

    def enqueue_sentinel(self):
        self.queue.put(self._sentinel, timeout=self.STOP_S)

    def stop(self):
        t = self._thread
        try:
            self.enqueue_sentinel()
        except queue.Full:
            return                       # the writer is stuck: its daemon thread ends with the process
        if t is not None:
            t.join(self.STOP_S)
        self._thread = None


_installed: list[logging.Handler] = []
_listener: logging.handlers.QueueListener | None = None


def stop_logging() -> None:
    """Write the lines still queued and stop the writer thread (at exit, or before a new set-up)."""
    global _listener
    lst, _listener = _listener, None
    if lst is not None:
        try:
            lst.stop()
        except Exception:
            pass


atexit.register(stop_logging)


def setup_logging(settings=None, verbose: int = 0, stream=None, queue_lines: int = QUEUE_LINES) -> RingBufferHandler:
    """Install stdout, rotating-file and ring handlers on the root logger (replacing earlier ones
    installed by this function or ``logging.basicConfig``); stdout and the file are written by a listener
    thread (see the module docstring). Returns the ring handler."""
    global _listener
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    stop_logging()                       # the writers' last queued lines first, then every handler of ours closed
    for h in _installed:
        try:
            h.close()
        except Exception:
            pass
    _installed.clear()
    level_name = getattr(getattr(settings, "server", None), "log_level", "INFO")
    level = logging.DEBUG if verbose >= 2 else getattr(logging, level_name, logging.INFO)
    if verbose == 1:
        level = min(level, logging.INFO)
    root.setLevel(level)
    fmt = logging.Formatter(FORMAT)
    out = logging.StreamHandler(stream or sys.stdout)
    out.setFormatter(fmt)
    writers: list[logging.Handler] = [out]
    srv = getattr(settings, "server", None)
    if srv is not None and srv.log_file is not None:
        srv.log_file.parent.mkdir(parents=True, exist_ok=True)
        fh = logging.handlers.RotatingFileHandler(srv.log_file, maxBytes=srv.log_max_bytes,
                                                  backupCount=srv.log_backups, encoding="utf-8")
        fh.setFormatter(fmt)
        writers.append(fh)
    q: queue.Queue = queue.Queue(max(1, int(queue_lines)))
    _listener = _Listener(q, *writers, respect_handler_level=True)
    _listener.start()
    _installed.extend(writers)
    handlers: list[logging.Handler] = [DroppingQueueHandler(q)]
    ring = RingBufferHandler(srv.log_ring_lines if srv is not None else 2000)
    handlers.append(ring)
    for h in handlers:
        root.addHandler(h)
        _installed.append(h)
    logging.Formatter.converter = time.localtime
    # aiohttp's access log is noisy at INFO (one line per status poll): keep it at WARNING
    logging.getLogger("aiohttp.access").setLevel(logging.WARNING)
    return ring
