"""Persistent job store: SQLite (WAL) jobs, files, events/history and the print journal.

``JobStore(path)`` opens (creating and migrating) ``path`` (usually ``data_dir/helixhost.db``);
uploaded files live in ``files_dir`` (default ``<folder of path>/files``).

Thread safety: one sqlite3 connection per thread (``threading.local``); every write that reads
before it writes runs in ``BEGIN IMMEDIATE`` so it is atomic across threads *and* processes.
Calls are short (well under a millisecond on an idle disk); from asyncio, call them directly for
single-row work or through ``asyncio.to_thread`` for bulk work.

Durability: ``synchronous=NORMAL`` for jobs/files/events (WAL: a process crash loses nothing; a
power cut may lose the last commit), ``synchronous=FULL`` on the separate journal connection, so the
last line the driver confirmed fired survives a power cut once ``journal_write`` has returned.

Job states and the transitions allowed (anything else raises :class:`IllegalTransition`)::

    queued      -> printing, aborted, failed
    printing    -> paused, completed, aborted, failed, interrupted
    paused      -> printing, aborted, failed, interrupted
    interrupted -> printing, paused, aborted, failed
    completed, aborted, failed: final (print it again with a new job from the same file)

``claim(job_id, owner)`` is the atomic compare-and-set that decides which client may start a job:
it succeeds for exactly one caller while the job is startable and nobody holds it; everyone else
gets :class:`Conflict`.  The claim is released on reaching a final state or ``interrupted``, or with
``release(job_id, owner)``.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import sqlite3
import threading
import time
import unicodedata
import urllib.parse
from pathlib import Path
from typing import Any, Iterable

from .serials import MIGRATION_SQL as _PART_SERIALS_SQL, PartSerialRecords
from .store_access import KeyAuditRecords
from .store_errors import Conflict, IllegalTransition, InvalidName, NotFound, StoreError  # noqa: F401 (public here)

STATES = ("queued", "printing", "paused", "completed", "aborted", "failed", "interrupted")
FINAL_STATES = frozenset({"completed", "aborted", "failed"})
ACTIVE_STATES = frozenset({"printing", "paused"})
STARTABLE_STATES = frozenset({"queued", "interrupted"})
TRANSITIONS: dict[str, frozenset] = {
    "queued": frozenset({"printing", "aborted", "failed"}),
    "printing": frozenset({"paused", "completed", "aborted", "failed", "interrupted"}),
    "paused": frozenset({"printing", "aborted", "failed", "interrupted"}),
    "interrupted": frozenset({"printing", "paused", "aborted", "failed"}),
    "completed": frozenset(),
    "aborted": frozenset(),
    "failed": frozenset(),
}
# fields a caller may set through set_state(..., **fields) / update_job(...)
JOB_FIELDS = frozenset({"progress", "last_line", "started", "finished", "message", "revolutions",
                        "machine", "name", "options"})
MODEL_EXTENSIONS = (".stl", ".obj", ".ply", ".3mf", ".off", ".glb", ".gltf", ".yaml", ".yml")
MAX_NAME = 120

SCHEMA_VERSION = 4
_MIGRATIONS = {
    1: """
    CREATE TABLE files (
        name TEXT PRIMARY KEY,
        original TEXT NOT NULL,
        size INTEGER NOT NULL,
        sha256 TEXT NOT NULL,
        uploaded REAL NOT NULL
    );
    CREATE TABLE jobs (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        name TEXT NOT NULL,
        file TEXT NOT NULL,
        machine TEXT,
        options TEXT NOT NULL DEFAULT '{}',
        state TEXT NOT NULL DEFAULT 'queued',
        message TEXT,
        created REAL NOT NULL,
        started REAL,
        finished REAL,
        progress REAL NOT NULL DEFAULT 0,
        last_line INTEGER
    );
    CREATE INDEX jobs_state ON jobs(state);
    CREATE TABLE events (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        job_id INTEGER,
        time REAL NOT NULL,
        kind TEXT NOT NULL,
        message TEXT NOT NULL
    );
    CREATE INDEX events_job ON events(job_id);
    CREATE TABLE journal (
        job_id INTEGER PRIMARY KEY,
        abs_line INTEGER NOT NULL,
        updated REAL NOT NULL
    );
    """,
    2: """
    ALTER TABLE jobs ADD COLUMN owner TEXT;
    ALTER TABLE jobs ADD COLUMN revolutions INTEGER;
    """,
    # issue 15: API keys with roles (hashed; helixhost.host.access) and the audit trail of state-changing requests
    3: """
    CREATE TABLE api_keys (
        id TEXT PRIMARY KEY,
        name TEXT NOT NULL UNIQUE,
        role TEXT NOT NULL,
        hash TEXT NOT NULL,
        created REAL NOT NULL,
        last_used REAL,
        revoked REAL,
        legacy INTEGER NOT NULL DEFAULT 0
    );
    CREATE TABLE audit (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        time REAL NOT NULL,
        who TEXT,
        role TEXT,
        remote TEXT,
        method TEXT NOT NULL,
        path TEXT NOT NULL,
        status INTEGER NOT NULL,
        detail TEXT
    );
    CREATE INDEX audit_time ON audit(time);
    """,
    4: _PART_SERIALS_SQL,       # issue 22: build and part UUIDs and serials (helixhost.host.serials)
}


def sanitize_filename(name: str, extensions: Iterable[str] | None = MODEL_EXTENSIONS) -> str:
    """A safe file name from an uploaded one: the last path component only, letters, digits,
    ``._-`` (others become ``_``), no leading dot, at most 120 characters, extension kept.

    ``../../etc/passwd`` -> ``passwd`` (then refused without a model extension).
    Raises InvalidName if nothing usable is left or the extension is not allowed.
    """
    if not isinstance(name, str):
        raise InvalidName(f"file name must be text, got {type(name).__name__}")
    raw = name
    for _ in range(3):                      # clients percent-encode names: '..%2F..%2Fetc%2Fpasswd'
        name = urllib.parse.unquote(name)
    base = name.replace("\\", "/").split("/")[-1]
    base = unicodedata.normalize("NFKD", base).encode("ascii", "ignore").decode("ascii")
    base = re.sub(r"[^A-Za-z0-9._-]+", "_", base).strip("._ -")
    base = re.sub(r"\.{2,}", ".", base)
    if not base or base in (".", ".."):
        raise InvalidName(f"file name {raw!r} has no usable characters; name the file like 'part.stl'")
    stem, ext = os.path.splitext(base)
    ext = ext.lower()
    if extensions is not None and ext not in extensions:
        raise InvalidName(f"file name {raw!r}: extension {ext or '(none)'!r} is not accepted; "
                          f"upload a model or job file ({', '.join(extensions)})")
    stem = (stem or "file")[: MAX_NAME - len(ext)]
    return stem + ext


def _now() -> float:
    return time.time()


class JobStore(KeyAuditRecords, PartSerialRecords):
    """SQLite job store. ``path``: database file; ``files_dir``: folder for uploaded files."""

    def __init__(self, path: str | os.PathLike, files_dir: str | os.PathLike | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.files_dir = Path(files_dir) if files_dir is not None else self.path.parent / "files"
        self.files_dir.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        self._closed = False
        self._migrate()

    # -- connections -----------------------------------------------------------------------------
    def _open(self, synchronous: str) -> sqlite3.Connection:
        if self._closed:
            raise StoreError(f"{self.path}: the job store is closed")
        try:
            c = sqlite3.connect(self.path, timeout=30.0, isolation_level=None, check_same_thread=False)
        except sqlite3.Error as e:
            raise StoreError(f"{self.path}: cannot open the job database: {e}") from None
        c.row_factory = sqlite3.Row
        c.execute("PRAGMA busy_timeout=30000")
        mode = c.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if mode.lower() != "wal":
            raise StoreError(f"{self.path}: SQLite refused WAL mode (got {mode}); put data_dir on a local disk")
        c.execute(f"PRAGMA synchronous={synchronous}")
        c.execute("PRAGMA foreign_keys=ON")
        return c

    @property
    def _db(self) -> sqlite3.Connection:
        c = getattr(self._local, "db", None)
        if c is None:
            c = self._local.db = self._open("NORMAL")
        return c

    @property
    def _jdb(self) -> sqlite3.Connection:
        c = getattr(self._local, "jdb", None)
        if c is None:
            c = self._local.jdb = self._open("FULL")
        return c

    class _Tx:
        def __init__(self, c: sqlite3.Connection):
            self.c = c

        def __enter__(self):
            self.c.execute("BEGIN IMMEDIATE")
            return self.c

        def __exit__(self, et, ev, tb):
            if et is None:
                self.c.execute("COMMIT")
            else:
                self.c.execute("ROLLBACK")
            return False

    def _tx(self, journal: bool = False) -> "_Tx":
        return JobStore._Tx(self._jdb if journal else self._db)

    def _migrate(self) -> None:
        c = self._db
        with self._tx():
            c.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL)")
            row = c.execute("SELECT version FROM schema_version").fetchone()
            v = row[0] if row else 0
            if v > SCHEMA_VERSION:
                raise StoreError(f"{self.path}: database schema version {v} is newer than this helixhost "
                                 f"understands ({SCHEMA_VERSION}); upgrade helixhost or use another data_dir")
            for n in range(v + 1, SCHEMA_VERSION + 1):
                for stmt in _MIGRATIONS[n].split(";"):
                    if stmt.strip():
                        c.execute(stmt)
            if row is None:
                c.execute("INSERT INTO schema_version (version) VALUES (?)", (SCHEMA_VERSION,))
            else:
                c.execute("UPDATE schema_version SET version=?", (SCHEMA_VERSION,))

    def schema_version(self) -> int:
        return int(self._db.execute("SELECT version FROM schema_version").fetchone()[0])

    def journal_mode(self) -> str:
        return str(self._db.execute("PRAGMA journal_mode").fetchone()[0])

    def close(self) -> None:
        """Close every connection (of every thread). The store cannot be used afterwards.

        This thread's connections are closed here; another thread's are released: one that thread is using
        right now closes when its call ends (the last reference goes), an idle one at once. Closed from here
        while its thread ran a statement on it, sqlite3 freed what the statement used: a segfault (CI, a
        test's teardown closing the store beside a to_thread store call in busy_limit)."""
        self._closed = True
        mine = [getattr(self._local, n, None) for n in ("db", "jdb")]
        self._local = threading.local()      # the other threads' connections lose their last owner reference
        for c in mine:
            if c is not None:
                try:
                    c.close()
                except sqlite3.Error:
                    pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- files -----------------------------------------------------------------------------------
    def add_file(self, name: str, data: bytes) -> str:
        """Store an uploaded file under a sanitised name; returns the name it got.

        An existing name is never overwritten: ``part.stl`` becomes ``part_1.stl``, ``part_2.stl``...
        """
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise StoreError(f"file data must be bytes, got {type(data).__name__}")
        data = bytes(data)
        safe = sanitize_filename(name)
        stem, ext = os.path.splitext(safe)
        digest = hashlib.sha256(data).hexdigest()
        for i in range(0, 10_000):
            cand = safe if i == 0 else f"{stem[: MAX_NAME - len(ext) - 6]}_{i}{ext}"
            target = self.files_dir / cand
            try:
                fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o640)
            except FileExistsError:
                continue
            try:
                with os.fdopen(fd, "wb") as fh:
                    fh.write(data)
                    fh.flush()
                    os.fsync(fh.fileno())
                with self._tx() as c:
                    c.execute("INSERT INTO files (name, original, size, sha256, uploaded) VALUES (?,?,?,?,?)",
                              (cand, str(name)[:500], len(data), digest, _now()))
            except BaseException:
                try:
                    target.unlink()
                except OSError:
                    pass
                raise
            return cand
        raise Conflict(f"too many files named like {safe!r}; delete some or rename the upload")

    def file_path(self, name: str) -> Path:
        """The path of a stored file; NotFound if there is none by that name."""
        row = self._db.execute("SELECT name FROM files WHERE name=?", (str(name),)).fetchone()
        if row is None:
            raise NotFound(f"no file named {name!r}; upload it first (GET /api/files lists the files)")
        p = self.files_dir / row["name"]
        if not p.is_file():
            raise NotFound(f"file {name!r} is in the database but missing from {self.files_dir}; upload it again")
        return p

    def get_file(self, name: str) -> dict:
        row = self._db.execute("SELECT * FROM files WHERE name=?", (str(name),)).fetchone()
        if row is None:
            raise NotFound(f"no file named {name!r}; upload it first (GET /api/files lists the files)")
        return dict(row)

    def list_files(self) -> list[dict]:
        return [dict(r) for r in self._db.execute("SELECT * FROM files ORDER BY uploaded DESC, name")]

    def delete_file(self, name: str) -> None:
        with self._tx() as c:
            if c.execute("SELECT 1 FROM files WHERE name=?", (name,)).fetchone() is None:
                raise NotFound(f"no file named {name!r}")
            busy = c.execute("SELECT id FROM jobs WHERE file=? AND state IN ('printing','paused','interrupted')",
                             (name,)).fetchone()
            if busy is not None:
                raise Conflict(f"file {name!r} is used by job {busy['id']}, which is not finished; "
                               f"abort that job first")
            c.execute("DELETE FROM files WHERE name=?", (name,))
        try:
            (self.files_dir / name).unlink()
        except FileNotFoundError:
            pass

    # -- jobs ------------------------------------------------------------------------------------
    @staticmethod
    def _job(row: sqlite3.Row) -> dict:
        d = dict(row)
        try:
            d["options"] = json.loads(d.get("options") or "{}")
        except ValueError:
            d["options"] = {}
        return d

    @staticmethod
    def _id(job_id) -> int:
        try:
            if isinstance(job_id, bool):
                raise ValueError
            return int(job_id)
        except (TypeError, ValueError):
            raise NotFound(f"job id {job_id!r} is not a job number; GET /api/jobs lists the jobs") from None

    def create_job(self, file: str, name: str | None = None, options: dict | None = None,
                   machine: str | None = None) -> dict:
        """Queue a job printing stored file ``file`` (or ``builtin:...``); returns the job."""
        if not isinstance(file, str) or not file:
            raise StoreError("a job needs a file: the name of an uploaded file (GET /api/files)")
        if not file.startswith("builtin:"):
            self.file_path(file)                       # NotFound with a clear message
        opts = json.dumps(options or {}, sort_keys=True)
        nm = (name or os.path.splitext(file.split(":")[-1])[0])[:200]
        with self._tx() as c:
            cur = c.execute("INSERT INTO jobs (name, file, machine, options, state, created) "
                            "VALUES (?,?,?,?, 'queued', ?)", (nm, file, machine, opts, _now()))
            jid = cur.lastrowid
            c.execute("INSERT INTO events (job_id, time, kind, message) VALUES (?,?,?,?)",
                      (jid, _now(), "created", f"job {jid} queued: {nm} ({file})"))
        return self.get_job(jid)

    def get_job(self, job_id) -> dict:
        row = self._db.execute("SELECT * FROM jobs WHERE id=?", (self._id(job_id),)).fetchone()
        if row is None:
            raise NotFound(f"no job {job_id}; GET /api/jobs lists the jobs")
        return self.abort_records([self._job(row)])[0]

    def list_jobs(self, states: Iterable[str] | str | None = None) -> list[dict]:
        """Jobs, newest first; ``states`` filters (one state or several)."""
        if states is None:
            rows = self._db.execute("SELECT * FROM jobs ORDER BY id DESC")
        else:
            st = [states] if isinstance(states, str) else list(states)
            bad = [s for s in st if s not in STATES]
            if bad:
                raise StoreError(f"unknown job state(s) {bad}; states are: {', '.join(STATES)}")
            q = ",".join("?" * len(st))
            rows = self._db.execute(f"SELECT * FROM jobs WHERE state IN ({q}) ORDER BY id DESC", st)
        return self.abort_records([self._job(r) for r in rows])

    def active_job(self) -> dict | None:
        """The job printing or paused (or claimed for starting), if any."""
        row = self._db.execute("SELECT * FROM jobs WHERE state IN ('printing','paused') OR owner IS NOT NULL "
                               "ORDER BY id DESC LIMIT 1").fetchone()
        return self._job(row) if row else None

    def _fields_sql(self, fields: dict) -> tuple[list[str], list]:
        bad = set(fields) - JOB_FIELDS
        if bad:
            raise StoreError(f"unknown job field(s) {sorted(bad)}; allowed: {', '.join(sorted(JOB_FIELDS))}")
        cols, vals = [], []
        for k, v in fields.items():
            if k == "options":
                v = json.dumps(v or {}, sort_keys=True)
            if k == "progress" and v is not None:
                v = min(1.0, max(0.0, float(v)))
            cols.append(f"{k}=?")
            vals.append(v)
        return cols, vals

    def set_state(self, job_id, state: str, message: str | None = None, *, events=(), **fields) -> dict:
        """Move a job to ``state`` (atomic check of the transition); returns the updated job.

        ``events``: (kind, message) pairs added in the same transaction (a job's end and its report: whoever
        sees the job completed sees its report too).

        Raises IllegalTransition (e.g. starting a completed job) or NotFound. Sets ``started`` on the
        first move to printing, ``finished`` on a final state, and releases any claim on a final state
        or ``interrupted``. ``fields``: progress, last_line, revolutions, ... (see JOB_FIELDS).
        """
        if state not in STATES:
            raise StoreError(f"unknown job state {state!r}; states are: {', '.join(STATES)}")
        jid = self._id(job_id)
        cols, vals = self._fields_sql(fields)
        now = _now()
        with self._tx() as c:
            row = c.execute("SELECT state, started FROM jobs WHERE id=?", (jid,)).fetchone()
            if row is None:
                raise NotFound(f"no job {job_id}; GET /api/jobs lists the jobs")
            cur = row["state"]
            if state not in TRANSITIONS[cur]:
                raise IllegalTransition(_transition_message(jid, cur, state))
            cols2 = ["state=?", "message=?"] + cols
            vals2 = [state, message] + vals
            if state == "printing" and row["started"] is None and "started" not in fields:
                cols2.append("started=?")
                vals2.append(now)
            if state in FINAL_STATES and "finished" not in fields:
                cols2.append("finished=?")
                vals2.append(now)
            if state == "completed" and "progress" not in fields:
                cols2.append("progress=1.0")
            if state in FINAL_STATES or state == "interrupted":
                cols2.append("owner=NULL")
            c.execute(f"UPDATE jobs SET {', '.join(cols2)} WHERE id=?", vals2 + [jid])
            c.execute("INSERT INTO events (job_id, time, kind, message) VALUES (?,?,?,?)",
                      (jid, now, "state", f"{cur} -> {state}" + (f": {message}" if message else "")))
            for kind, msg in events:
                c.execute("INSERT INTO events (job_id, time, kind, message) VALUES (?,?,?,?)",
                          (jid, now, str(kind), str(msg)))
        return self.get_job(jid)

    def update_job(self, job_id, **fields) -> dict:
        """Change fields (progress, last_line, message, ...) without a state change."""
        jid = self._id(job_id)
        cols, vals = self._fields_sql(fields)
        if cols:
            with self._tx() as c:
                if c.execute(f"UPDATE jobs SET {', '.join(cols)} WHERE id=?", vals + [jid]).rowcount == 0:
                    raise NotFound(f"no job {job_id}; GET /api/jobs lists the jobs")
        return self.get_job(jid)

    def claim(self, job_id, owner: str) -> dict:
        """Atomically reserve a startable job for ``owner``; exactly one concurrent caller wins.

        Raises Conflict if the job is already claimed, another job is printing/paused/claimed, or
        IllegalTransition if the job is not startable (printing, completed, ...). Returns the job.
        """
        jid = self._id(job_id)
        with self._tx() as c:
            row = c.execute("SELECT state, owner FROM jobs WHERE id=?", (jid,)).fetchone()
            if row is None:
                raise NotFound(f"no job {job_id}; GET /api/jobs lists the jobs")
            if row["owner"] is not None:
                raise Conflict(f"job {jid} is already being started by another client; "
                               f"wait for it (GET /api/jobs/{jid}) instead of starting it again")
            if row["state"] not in STARTABLE_STATES:
                raise IllegalTransition(_transition_message(jid, row["state"], "printing"))
            other = c.execute("SELECT id, state, owner FROM jobs WHERE id<>? AND "
                              "(state IN ('printing','paused') OR owner IS NOT NULL) LIMIT 1", (jid,)).fetchone()
            if other is not None:
                what = other["state"] if other["state"] in ACTIVE_STATES else "being started"
                raise Conflict(f"job {other['id']} is {what}; one job prints at a time: pause/abort "
                               f"job {other['id']} or wait for it to finish, then start job {jid}")
            c.execute("UPDATE jobs SET owner=? WHERE id=?", (str(owner), jid))
        return self.get_job(jid)

    def release(self, job_id, owner: str | None = None) -> bool:
        """Drop a claim (only ``owner``'s, if given). Returns whether a claim was released."""
        jid = self._id(job_id)
        with self._tx() as c:
            if owner is None:
                n = c.execute("UPDATE jobs SET owner=NULL WHERE id=? AND owner IS NOT NULL", (jid,)).rowcount
            else:
                n = c.execute("UPDATE jobs SET owner=NULL WHERE id=? AND owner=?", (jid, str(owner))).rowcount
        return n > 0

    def release_stale_claims(self) -> int:
        """At daemon start: claims of a previous process on jobs that never started are void."""
        with self._tx() as c:
            return c.execute("UPDATE jobs SET owner=NULL WHERE owner IS NOT NULL AND state NOT IN "
                             "('printing','paused')").rowcount

    def delete_job(self, job_id) -> None:
        """Delete a job that is not printing/paused (and its events and journal)."""
        jid = self._id(job_id)
        with self._tx() as c:
            row = c.execute("SELECT state, owner FROM jobs WHERE id=?", (jid,)).fetchone()
            if row is None:
                raise NotFound(f"no job {job_id}; GET /api/jobs lists the jobs")
            if row["state"] in ACTIVE_STATES or row["owner"] is not None:
                raise Conflict(f"job {jid} is {row['state'] if row['owner'] is None else 'being started'}; "
                               f"abort it (POST /api/jobs/{jid}/abort) before deleting it")
            c.execute("DELETE FROM events WHERE job_id=?", (jid,))
            c.execute("DELETE FROM jobs WHERE id=?", (jid,))
        with self._tx(journal=True) as c:
            c.execute("DELETE FROM journal WHERE job_id=?", (jid,))

    # -- events / history -----------------------------------------------------------------------
    def add_event(self, job_id, kind: str, message: str) -> int:
        jid = None if job_id is None else self._id(job_id)
        with self._tx() as c:
            return c.execute("INSERT INTO events (job_id, time, kind, message) VALUES (?,?,?,?)",
                             (jid, _now(), str(kind), str(message))).lastrowid

    def events(self, job_id=None, limit: int = 100) -> list[dict]:
        """Events, newest first (of one job, or all)."""
        limit = max(1, min(int(limit), 10_000))
        if job_id is None:
            rows = self._db.execute("SELECT * FROM events ORDER BY id DESC LIMIT ?", (limit,))
        else:
            rows = self._db.execute("SELECT * FROM events WHERE job_id=? ORDER BY id DESC LIMIT ?",
                                    (self._id(job_id), limit))
        return [dict(r) for r in rows]

    def history(self, limit: int = 50) -> list[dict]:
        """Finished jobs (completed, aborted, failed), most recently finished first."""
        limit = max(1, min(int(limit), 10_000))
        rows = self._db.execute("SELECT * FROM jobs WHERE state IN ('completed','aborted','failed') "
                                "ORDER BY finished DESC, id DESC LIMIT ?", (limit,))
        return self.abort_records([self._job(r) for r in rows])     # who aborted, when: the audit trail

    # -- journal ---------------------------------------------------------------------------------
    def journal_write(self, job_id, abs_line: int) -> None:
        """Record the last absolute line the driver confirmed fired (durable: synchronous=FULL)."""
        jid = self._id(job_id)
        c = self._jdb
        c.execute("INSERT INTO journal (job_id, abs_line, updated) VALUES (?,?,?) "
                  "ON CONFLICT(job_id) DO UPDATE SET abs_line=excluded.abs_line, updated=excluded.updated",
                  (jid, int(abs_line), _now()))

    @contextlib.contextmanager
    def busy_limit(self, ms: int):
        """Within the block, this thread's calls wait at most ``ms`` for a lock held elsewhere (then raise
        ``sqlite3.OperationalError: database is locked``) instead of the 30 s default: the print path."""
        cs = (self._db, self._jdb)
        for c in cs:
            c.execute(f"PRAGMA busy_timeout={int(ms)}")
        try:
            yield
        finally:
            for c in cs:
                c.execute("PRAGMA busy_timeout=30000")

    def journal_read(self, job_id) -> int | None:
        row = self._jdb.execute("SELECT abs_line FROM journal WHERE job_id=?", (self._id(job_id),)).fetchone()
        return None if row is None else int(row[0])

    def journal_clear(self, job_id) -> None:
        self._jdb.execute("DELETE FROM journal WHERE job_id=?", (self._id(job_id),))


def _transition_message(jid: int, cur: str, new: str) -> str:
    verbs = {"printing": "start", "paused": "pause", "aborted": "abort", "completed": "complete",
             "failed": "fail", "interrupted": "interrupt"}
    verb = verbs.get(new, f"move to {new}")
    if cur in FINAL_STATES:
        hint = f"it is {cur} (final); to print it again create a new job from its file (POST /api/jobs)"
    elif cur == new:
        hint = f"it is already {cur}"
    elif cur == "queued":
        hint = "it is queued; start it first"
    elif cur == "paused" and new == "paused":
        hint = "it is already paused"
    else:
        allowed = ", ".join(sorted(TRANSITIONS[cur])) or "none"
        hint = f"it is {cur} (from {cur} it can go to: {allowed})"
    return f"cannot {verb} job {jid}: {hint}"
