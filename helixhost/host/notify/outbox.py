"""Events that are never lost (issue 24): the job store's ``events`` table is the outbox.

Every state change of a job writes its event row in the same SQLite transaction as the change itself
(:meth:`JobStore.set_state`, ``create_job``, ``add_event``), so an event exists exactly when its change does.
Each delivery target (a webhook, the MQTT broker) keeps a cursor in the same database, the id of the last
event it acknowledged; a dispatcher per target reads the events after its cursor, delivers them in order and
moves the cursor only after the target acknowledged (HTTP 2xx, MQTT PUBACK). That is at-least-once: a daemon
killed between the acknowledgement and the cursor write sends that one event again, with the same ``id``, and
consumers dedupe by it. A target that is down is retried with backoff (1 s doubling to 60 s) for as long as
it takes; the backlog is bounded by ``notify.max_backlog``: past it, the oldest undelivered events are skipped
for that target, with a warning in the log, a ``notify_dropped`` event naming the ids skipped, and the count
on the dashboard. Store reads and writes run on worker threads, never on the event loop.

The event a consumer gets (JSON)::

    {"id": 812, "source": "helix-mini", "event": "job.completed", "kind": "state", "time": 1766373012.5,
     "job_id": 7, "from": "printing", "to": "completed", "message": "printing -> completed: ..."}
"""
from __future__ import annotations

import asyncio
import logging
import re
import time

from ...aiotasks import stop_task

log = logging.getLogger("helixhost.notify")

__all__ = ["Outbox", "event_payload", "CURSOR_SQL"]

CURSOR_SQL = """CREATE TABLE IF NOT EXISTS outbox_cursor (
    target TEXT PRIMARY KEY,
    last_id INTEGER NOT NULL,
    updated REAL NOT NULL,
    delivered INTEGER NOT NULL DEFAULT 0,
    dropped INTEGER NOT NULL DEFAULT 0,
    last_ok REAL,
    last_error TEXT
)"""

_STATE = re.compile(r"^(\w+) -> (\w+)")
BATCH = 100
POLL_S = 0.25
BACKOFF_MAX_S = 60.0


def event_payload(row: dict, source: str) -> dict:
    """The JSON a consumer gets for one event row."""
    kind = str(row["kind"])
    out = {"id": int(row["id"]), "source": source, "kind": kind, "time": float(row["time"]),
           "job_id": row.get("job_id"), "message": row.get("message") or ""}
    m = _STATE.match(out["message"]) if kind == "state" else None
    if m:
        out["from"], out["to"] = m.group(1), m.group(2)
        out["event"] = f"job.{m.group(2)}"
    elif kind == "created":
        out["event"] = "job.queued"
    else:
        out["event"] = kind if "." in kind else (f"job.{kind}" if out["job_id"] is not None else f"printer.{kind}")
    return out


class _Cursors:
    """The cursors table, used from worker threads only."""

    def __init__(self, store):
        self.store = store
        with store._tx() as c:
            c.execute(CURSOR_SQL)

    def max_id(self) -> int:
        row = self.store._db.execute("SELECT MAX(id) FROM events").fetchone()
        return int(row[0] or 0)

    def get(self, target: str) -> dict:
        db = self.store._db
        row = db.execute("SELECT * FROM outbox_cursor WHERE target=?", (target,)).fetchone()
        if row is None:
            # a new target starts at the present: it is not sent the whole history
            with self.store._tx() as c:
                c.execute("INSERT OR IGNORE INTO outbox_cursor (target, last_id, updated) VALUES (?,?,?)",
                          (target, self.max_id(), time.time()))
            row = db.execute("SELECT * FROM outbox_cursor WHERE target=?", (target,)).fetchone()
        return dict(row)

    def after(self, last_id: int, limit: int = BATCH) -> list[dict]:
        rows = self.store._db.execute("SELECT * FROM events WHERE id > ? ORDER BY id LIMIT ?", (int(last_id), limit))
        return [dict(r) for r in rows]

    def since(self, first_id: int, last_id: int) -> list[dict]:
        rows = self.store._db.execute("SELECT * FROM events WHERE id >= ? AND id <= ? ORDER BY id",
                                      (int(first_id), int(last_id)))
        return [dict(r) for r in rows]

    def backlog(self, last_id: int) -> int:
        return int(self.store._db.execute("SELECT COUNT(*) FROM events WHERE id > ?", (int(last_id),)).fetchone()[0])

    def advance(self, target: str, last_id: int, delivered: int) -> None:
        with self.store._tx() as c:
            c.execute("UPDATE outbox_cursor SET last_id=MAX(last_id, ?), updated=?, delivered=delivered+?, "
                      "last_ok=?, last_error=NULL WHERE target=?", (int(last_id), time.time(), int(delivered),
                                                                    time.time(), target))

    def failed(self, target: str, error: str) -> None:
        with self.store._tx() as c:
            c.execute("UPDATE outbox_cursor SET last_error=?, updated=? WHERE target=?", (error[:500], time.time(), target))

    def skip(self, target: str, to_id: int, n: int) -> None:
        with self.store._tx() as c:
            c.execute("UPDATE outbox_cursor SET last_id=MAX(last_id, ?), dropped=dropped+?, updated=? WHERE target=?",
                      (int(to_id), int(n), time.time(), target))


class _Dispatcher:
    """Delivers one target's events in order, at least once."""

    def __init__(self, outbox: "Outbox", sink):
        self.outbox, self.sink = outbox, sink
        self.target = sink.target
        self.cursor = None
        self.backlog = 0
        self.error: str | None = None
        self.last_ok: float | None = None
        self.delivered = 0
        self.dropped = 0
        self.retry_in: float | None = None
        self._task: asyncio.Task | None = None

    def status(self) -> dict:
        return {"target": self.target, "cursor": self.cursor, "backlog": self.backlog, "delivered": self.delivered,
                "dropped": self.dropped, "last_ok": self.last_ok, "error": self.error, "retry_in_s": self.retry_in,
                **(self.sink.status() if hasattr(self.sink, "status") else {})}

    async def _bounded(self, cur: _Cursors) -> None:
        """Skip what is past the backlog bound (oldest first), saying so."""
        bound = self.outbox.max_backlog
        self.backlog = await asyncio.to_thread(cur.backlog, self.cursor)
        if self.backlog <= bound:
            return
        top = await asyncio.to_thread(cur.max_id)
        to_id = top - bound
        n = self.backlog - bound
        log.warning("notify: %s fell %d events behind (more than notify.max_backlog %d): events %d..%d are not "
                    "delivered to it; check the target, or raise notify.max_backlog", self.target, self.backlog,
                    bound, self.cursor + 1, to_id)
        await asyncio.to_thread(cur.skip, self.target, to_id, n)
        await asyncio.to_thread(self.outbox.store.add_event, None, "notify_dropped",
                                f"{self.target}: {n} events ({self.cursor + 1}..{to_id}) skipped, the target was more "
                                f"than {bound} events behind")
        self.dropped += n
        self.cursor = to_id

    async def run(self) -> None:
        cur = self.outbox.cursors
        row = await asyncio.to_thread(cur.get, self.target)
        self.cursor, self.delivered, self.dropped = int(row["last_id"]), int(row["delivered"]), int(row["dropped"])
        self.last_ok = row["last_ok"]
        delay = 1.0
        while True:
            replay = self.sink.take_replay() if hasattr(self.sink, "take_replay") else 0
            if replay:
                rows = await asyncio.to_thread(cur.since, max(1, self.cursor - replay + 1), self.cursor)
            else:
                await self._bounded(cur)
                rows = await asyncio.to_thread(cur.after, self.cursor)
            if not rows:
                await self.outbox.wait_new(POLL_S)
                continue
            for r in rows:
                ev = event_payload(r, self.outbox.source)
                while True:
                    try:
                        await self.sink.deliver(ev)
                        break
                    except asyncio.CancelledError:
                        raise
                    except Exception as e:
                        self.error = f"{type(e).__name__}: {e}"
                        self.retry_in = delay
                        log.warning("notify: %s: event %d not delivered (%s); trying again in %g s", self.target,
                                    ev["id"], self.error, delay)
                        await asyncio.to_thread(cur.failed, self.target, self.error)
                        await asyncio.sleep(delay)
                        delay = min(BACKOFF_MAX_S, delay * 2)
                delay, self.error, self.retry_in = 1.0, None, None
                if ev["id"] > self.cursor:
                    await asyncio.to_thread(cur.advance, self.target, ev["id"], 1)
                    self.cursor = ev["id"]
                    self.delivered += 1
                self.last_ok = time.time()
            self.backlog = max(0, self.backlog - len(rows))

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self.run(), name=f"notify-{self.target}")

    async def close(self) -> None:
        await stop_task(self._task)


class Outbox:
    """The dispatchers of every configured target. ``await start()``, ``status()``, ``await close()``."""

    def __init__(self, store, sinks, *, source: str, max_backlog: int = 100_000):
        self.store, self.source, self.max_backlog = store, source, int(max_backlog)
        self.sinks = list(sinks)
        self.cursors: _Cursors | None = None
        self.dispatchers: list[_Dispatcher] = []
        self._new = asyncio.Event()

    def poke(self) -> None:
        """A new event was written (optional: the dispatchers also look every POLL_S)."""
        self._new.set()

    async def wait_new(self, timeout: float) -> None:
        try:
            await asyncio.wait_for(self._new.wait(), timeout)
        except asyncio.TimeoutError:
            pass
        self._new.clear()

    async def start(self) -> None:
        self.cursors = await asyncio.to_thread(_Cursors, self.store)
        for s in self.sinks:
            await s.start()
            d = _Dispatcher(self, s)
            self.dispatchers.append(d)
            d.start()

    def status(self) -> list[dict]:
        return [d.status() for d in self.dispatchers]

    async def close(self) -> None:
        for d in self.dispatchers:
            await d.close()
        for s in self.sinks:
            try:
                await s.close()
            except Exception:
                log.exception("notify: closing %s failed", getattr(s, "target", s))
