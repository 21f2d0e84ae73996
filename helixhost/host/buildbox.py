"""The build box (issue 24): an interlock between jobs, a drive that goes limp when idle, scheduled starts.

* **Interlock.** After a job has printed (completed, or aborted/failed after lines fired) the build box is
  ``full``: a new job is refused until an operator confirms the box was emptied or exchanged
  (``POST /api/printer/build_box {"action": "emptied"|"exchanged"}``, ``helixhost box emptied``, the dashboard;
  each confirmation is kept in the store and the API's audit trail). The state is derived from the store
  (the last job that printed vs. the last confirmation), so it survives crashes and restarts as it is.
  An interrupted job (continuing from its journal) is not a new job: it is not held.
* **A safe idle drive.** With no job in hand for ``drive.idle_disable_s`` the drive goes to "switch on
  disabled" (no torque: Klipper's ``idle_timeout`` does the same for its motors), and always before the box may
  be opened (``{"action": "open"}`` is refused while a job is in hand, and disables the drive first).
* **Scheduled start.** A queued job with ``start_at`` (epoch seconds or ISO 8601) is held until its time, then
  started by the scheduler; the interlock still applies then (it waits, saying so in the job's message).
"""
from __future__ import annotations

import asyncio
import datetime as _dt
import json
import logging
import time

from ..aiotasks import stop_task

log = logging.getLogger("helixhost.buildbox")

__all__ = ["BOX_SQL", "BuildBox", "box_state", "parse_start_at", "start_refusal"]

BOX_SQL = """CREATE TABLE IF NOT EXISTS build_box (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    time REAL NOT NULL,
    action TEXT NOT NULL,
    who TEXT,
    note TEXT
)"""
ACTIONS = ("open", "emptied", "exchanged")


def _ensure(store) -> None:
    with store._tx() as c:
        c.execute(BOX_SQL)


def parse_start_at(v) -> float | None:
    """``start_at`` as epoch seconds: a number, or ISO 8601 text (``2026-12-22T22:00:00+01:00``; no zone = local)."""
    if v is None or v == "":
        return None
    if isinstance(v, bool):
        raise ValueError("start_at must be a time: epoch seconds or ISO 8601 such as 2026-12-22T22:00:00Z")
    if isinstance(v, (int, float)):
        return float(v)
    try:
        t = _dt.datetime.fromisoformat(str(v).replace("Z", "+00:00"))
    except ValueError:
        raise ValueError(f"start_at {v!r} is not a time: use epoch seconds or ISO 8601 such as "
                         f"2026-12-22T22:00:00Z") from None
    return t.timestamp()


def box_state(store) -> dict:
    """``{"state": "full"|"empty"|"open", "job": the job that filled it, "last": the last confirmation}``
    (a worker thread: it reads the store)."""
    _ensure(store)
    db = store._db
    last = db.execute("SELECT * FROM build_box WHERE action IN ('emptied','exchanged') ORDER BY id DESC LIMIT 1"
                      ).fetchone()
    opened = db.execute("SELECT * FROM build_box ORDER BY id DESC LIMIT 1").fetchone()
    since = last["time"] if last is not None else 0.0
    job = db.execute("SELECT id, name, state, finished, last_line FROM jobs WHERE finished > ? AND "
                     "state IN ('completed','aborted','failed') AND last_line IS NOT NULL AND last_line >= 0 "
                     "ORDER BY finished DESC LIMIT 1", (since,)).fetchone()
    state = "full" if job is not None else "empty"
    if opened is not None and opened["action"] == "open":
        state = "open"
    return {"state": state, "job": dict(job) if job is not None else None,
            "last": dict(last) if last is not None else None}


def record(store, action: str, who: str | None, note: str | None) -> dict:
    if action not in ACTIONS:
        raise ValueError(f"action {action!r}: use one of {', '.join(ACTIONS)}")
    _ensure(store)
    with store._tx() as c:
        c.execute("INSERT INTO build_box (time, action, who, note) VALUES (?,?,?,?)",
                  (time.time(), action, who, (note or "")[:500]))
        if action != "open":
            c.execute("INSERT INTO events (job_id, time, kind, message) VALUES (NULL, ?, 'build_box', ?)",
                      (time.time(), f"build box {action} (confirmed by {who or 'unknown'})" + (f": {note}" if note else "")))
    return box_state(store)


def start_refusal(store, job: dict, enabled: bool = True) -> str | None:
    """Why a job may not start now (None: it may). A worker thread."""
    if job.get("state") != "queued":
        return None                          # an interrupted job continues: not a new build
    opts = job.get("options") or {}
    if isinstance(opts, str):
        opts = json.loads(opts or "{}")
    sa = opts.get("start_at")
    if sa is not None and float(sa) > time.time() + 0.5:
        when = _dt.datetime.fromtimestamp(float(sa)).isoformat(timespec="seconds")
        return f"job {job['id']} is scheduled to start at {when}; it starts by itself then"
    if not enabled:
        return None
    b = box_state(store)
    if b["state"] == "full":
        j = b["job"]
        return (f"the build box is full: job {j['id']} ({j['name']}) printed into it; empty or exchange it, then "
                f"confirm on the dashboard, with 'helixhost box emptied' or POST /api/printer/build_box "
                f"{{\"action\": \"emptied\"}}")
    if b["state"] == "open":
        return ("the build box is open: close it and confirm it is empty (POST /api/printer/build_box "
                "{\"action\": \"emptied\"})")
    return None


class BuildBox:
    """The daemon's component: the idle-disable watch and the scheduler (``await start()``, ``close()``)."""

    PERIOD_S = 1.0

    def __init__(self, settings, store, engine):
        self.settings, self.store, self.engine = settings, store, engine
        self.idle_disable_s = float(getattr(settings.drive, "idle_disable_s", 60.0))
        self.enabled = bool(getattr(settings.print, "build_box_interlock", True))
        self._task: asyncio.Task | None = None
        self._idle_since: float | None = None
        self.disables = 0
        self.last_error: str | None = None

    def _controller(self):
        ctl = getattr(self.engine, "controller", None)
        return ctl if ctl is not None and getattr(self.engine, "available", False) else None

    @staticmethod
    def busy(ctl) -> bool:
        return ctl is None or (ctl._task is not None and not ctl._task.done()) or ctl.state not in ("idle", "error")

    async def disable_drive(self, ctl, why: str) -> bool:
        """The drive to 'switch on disabled' (no torque); True if it was enabled."""
        from ..motion.cia402 import CW_DISABLE_VOLTAGE, OPERATION_ENABLED, SWITCH_ON_DISABLED
        drive = ctl.drive if ctl is not None else None
        if drive is None or not drive.connected or drive.state is None:
            return False
        was = drive.state.state
        if was == SWITCH_ON_DISABLED:
            return False
        await drive.disable()                             # controlled stop, shutdown
        await drive._step(CW_DISABLE_VOLTAGE, "disable voltage", SWITCH_ON_DISABLED)
        self.disables += 1
        log.info("drive switched to 'switch on disabled' (%s); it was %s", why, was)
        return was == OPERATION_ENABLED

    async def _tick(self) -> None:
        ctl = self._controller()
        now = time.monotonic()
        if ctl is None or self.busy(ctl):
            self._idle_since = None
        else:
            if self._idle_since is None:
                self._idle_since = now
            elif self.idle_disable_s > 0 and now - self._idle_since >= self.idle_disable_s:
                st = ctl.drive.state if ctl.drive is not None else None
                if st is not None and st.state != "switch on disabled" and abs(st.velocity_rps) < 1e-3:
                    await self.disable_drive(ctl, f"no job for {self.idle_disable_s:g} s")
            await self._scheduled(ctl)

    async def _scheduled(self, ctl) -> None:
        due = await asyncio.to_thread(self._due)
        for job in due:
            why = await asyncio.to_thread(start_refusal, self.store, job, self.enabled)
            if why is not None:
                if (job.get("message") or "") != f"waiting: {why}":
                    await asyncio.to_thread(self.store.update_job, job["id"], message=f"waiting: {why}")
                continue
            log.info("job %s: its start_at has come; starting it", job["id"])
            try:
                await ctl.start_job(job["id"])
            except Exception as e:
                self.last_error = f"job {job['id']}: {e}"
                log.warning("scheduled start of job %s failed: %s", job["id"], e)
            return

    def _due(self) -> list[dict]:
        out = []
        for j in self.store.list_jobs("queued"):
            sa = (j.get("options") or {}).get("start_at")
            if sa is not None and float(sa) <= time.time():
                out.append(j)
        return sorted(out, key=lambda j: ((j.get("options") or {}).get("start_at"), j["id"]))

    async def _run(self) -> None:
        while True:
            try:
                await self._tick()
            except asyncio.CancelledError:
                raise
            except Exception as e:
                self.last_error = f"{type(e).__name__}: {e}"
                log.debug("build box tick failed", exc_info=True)
            await asyncio.sleep(self.PERIOD_S)

    async def start(self) -> None:
        await asyncio.to_thread(_ensure, self.store)
        self._task = asyncio.get_running_loop().create_task(self._run(), name="build-box")

    async def close(self) -> None:
        await stop_task(self._task)
