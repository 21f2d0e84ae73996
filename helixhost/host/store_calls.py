"""Store calls from outside the print path (API handlers, the job queue, history, keys and the audit trail),
bounded: they run on a worker thread (never on the event loop) and wait at most :data:`API_BUSY_MS` for a
lock another process holds, then fail with :class:`StoreBusy` (HTTP 503) naming the database, the cause
and what to do (issue 12, s12h).

The store's own default (busy timeout 30 s, on the caller's thread) made a ``sqlite3`` shell or a backup tool
holding the database freeze the API and, through the event loop, the print (the driver heard nothing).
"""
from __future__ import annotations

import asyncio
import sqlite3

from .http.errors import ApiError
from .store import Conflict, IllegalTransition, InvalidName, NotFound, StoreError

API_BUSY_MS = 1500     # an API request waits at most this long for a lock, then answers 503


class StoreBusy(StoreError):
    """The job database cannot be used right now (locked by another process, full, read-only, I/O error)."""
    code = "store_unavailable"


def explain(store, e: BaseException) -> str:
    path = getattr(store, "path", "the job database")
    text = str(e).lower()
    if "locked" in text or "busy" in text:
        return (f"the job database {path} is locked by another process ({e}); close whatever holds it "
                f"(sqlite3 shell, backup tool) and retry")
    if "full" in text or "too big" in text or "too large" in text or "disk i/o" in text:
        return f"the job database {path} cannot be written ({e}): free space in {getattr(path, 'parent', path)} " \
               f"and retry"
    if "readonly" in text or "read-only" in text or "permission" in text:
        return f"the job database {path} is read-only ({e}): make its folder writable for the daemon and retry"
    return f"the job database {path} failed ({type(e).__name__}: {e}); check the disk and retry"


def bounded(store, fn, *a, busy_ms: int = API_BUSY_MS, **kw):
    """``fn(*a, **kw)`` on this thread with a busy timeout of ``busy_ms``; StoreBusy on a storage fault."""
    limit = getattr(store, "busy_limit", None)
    try:
        if limit is None:
            return fn(*a, **kw)
        with limit(busy_ms):
            return fn(*a, **kw)
    except (sqlite3.OperationalError, sqlite3.DatabaseError) as e:
        raise StoreBusy(explain(store, e)) from None


async def call(store, fn, *a, busy_ms: int = API_BUSY_MS, **kw):
    """Await ``fn(*a, **kw)`` run on a worker thread, bounded as :func:`bounded` is (the loop never waits)."""
    return await asyncio.to_thread(bounded, store, fn, *a, busy_ms=busy_ms, **kw)


def api_error(e: StoreError) -> ApiError:
    """The API's answer to a store error: 503 busy, 404, 409, 400."""
    if isinstance(e, StoreBusy):                  # locked / full / read-only: try again later (s12h)
        return ApiError(503, e.code, str(e))
    if isinstance(e, NotFound):
        return ApiError(404, "not_found", str(e))
    if isinstance(e, IllegalTransition):
        return ApiError(409, "illegal_transition", str(e))
    if isinstance(e, Conflict):
        return ApiError(409, "conflict", str(e))
    if isinstance(e, InvalidName):
        return ApiError(400, "invalid_name", str(e))
    return ApiError(400, getattr(e, "code", "bad_request"), str(e))


async def api_call(store, fn, *a, **kw):
    """:func:`call` with the store's errors as the API's (:func:`api_error`)."""
    try:
        return await call(store, fn, *a, **kw)
    except StoreError as e:
        raise api_error(e) from None
