"""The store's API-key and audit-trail records (issue 15): rows only; hashing, roles and the policy of what
is audited live in :mod:`helixhost.host.access`. A mixin of :class:`helixhost.host.store.JobStore`, which owns
the connection (``self._db``), transactions (``self._tx``) and the schema (tables ``api_keys`` and ``audit``).
"""
from __future__ import annotations

import sqlite3
import time

from .store_errors import Conflict, NotFound


class KeyAuditRecords:
    def key_insert(self, key_id: str, name: str, role: str, hash_: str, legacy: bool = False) -> dict:
        try:
            with self._tx() as c:
                c.execute("INSERT INTO api_keys (id, name, role, hash, created, legacy) VALUES (?,?,?,?,?,?)",
                          (key_id, name, role, hash_, time.time(), int(bool(legacy))))
        except sqlite3.IntegrityError:
            raise Conflict(f"a key named {name!r} exists already (revoked keys keep their name); "
                           f"choose another name (helixhost keys list shows them)") from None
        return self.key_get(key_id)

    def key_get(self, key_id: str) -> dict | None:
        r = self._db.execute("SELECT * FROM api_keys WHERE id=?", (str(key_id),)).fetchone()
        return dict(r) if r else None

    def key_by_name(self, name: str) -> dict | None:
        r = self._db.execute("SELECT * FROM api_keys WHERE name=?", (str(name),)).fetchone()
        return dict(r) if r else None

    def key_list(self) -> list[dict]:
        return [dict(r) for r in self._db.execute("SELECT * FROM api_keys ORDER BY created, name")]

    def key_update_hash(self, key_id: str, hash_: str) -> None:
        with self._tx() as c:
            c.execute("UPDATE api_keys SET hash=? WHERE id=?", (hash_, str(key_id)))

    def key_revoke(self, name: str) -> dict:
        with self._tx() as c:
            n = c.execute("UPDATE api_keys SET revoked=? WHERE name=? AND revoked IS NULL",
                          (time.time(), str(name))).rowcount
        row = self.key_by_name(name)
        if row is None:
            raise NotFound(f"no key named {name!r}; helixhost keys list shows the keys")
        if not n:
            raise Conflict(f"the key {name!r} was revoked already")
        return row

    def key_touch(self, key_id: str) -> None:
        with self._tx() as c:
            c.execute("UPDATE api_keys SET last_used=? WHERE id=?", (time.time(), str(key_id)))

    def audit_add(self, who, role, remote, method: str, path: str, status: int, detail=None) -> int:
        with self._tx() as c:
            return c.execute("INSERT INTO audit (time, who, role, remote, method, path, status, detail) "
                             "VALUES (?,?,?,?,?,?,?,?)", (time.time(), who, role, remote, str(method), str(path),
                                                          int(status), detail)).lastrowid

    def audit_list(self, limit: int = 100, since: float | None = None) -> list[dict]:
        """Audit records, newest first."""
        limit = max(1, min(int(limit), 100_000))
        if since is None:
            rows = self._db.execute("SELECT * FROM audit ORDER BY id DESC LIMIT ?", (limit,))
        else:
            rows = self._db.execute("SELECT * FROM audit WHERE time>=? ORDER BY id DESC LIMIT ?",
                                    (float(since), limit))
        return [dict(r) for r in rows]


    def abort_records(self, jobs: list[dict]) -> list[dict]:
        """Aborted jobs of ``jobs`` get ``aborted_by`` (the API key's name) and ``aborted_at`` (epoch s) from the
        audit trail: the job's last successful ``POST /api/jobs/{id}/abort``, else, for a job the emergency stop
        ended, the last successful emergency stop before it finished. Jobs are changed in place and returned."""
        ab = [j for j in jobs if j.get("state") == "aborted" and j.get("id") is not None]
        if not ab:
            return jobs
        paths = {f"/api/jobs/{j['id']}/abort": j for j in ab}
        if len(paths) <= 200:
            rows = self._db.execute(f"SELECT path, who, time FROM audit WHERE method='POST' AND status < 300 AND "
                                    f"path IN ({','.join('?' * len(paths))}) ORDER BY id", list(paths))
        else:                 # one pass over the trail, not a parameter per job
            rows = self._db.execute("SELECT path, who, time FROM audit WHERE method='POST' AND status < 300 AND "
                                    "path LIKE '/api/jobs/%/abort' ORDER BY id")
        for r in rows:
            if r["path"] in paths:
                paths[r["path"]].update(aborted_by=r["who"], aborted_at=r["time"])
        for j in ab:
            if "aborted_by" not in j and "emergency stop" in str(j.get("message") or "") and j.get("finished"):
                r = self._db.execute("SELECT who, time FROM audit WHERE method='POST' AND status < 300 AND "
                                     "path='/api/printer/emergency_stop' AND time >= ? AND time <= ? "
                                     "ORDER BY id DESC LIMIT 1",
                                     (float(j.get("started") or 0), float(j["finished"]) + 1.0)).fetchone()
                if r is not None:
                    j.update(aborted_by=r["who"], aborted_at=r["time"], aborted_how="emergency stop")
        return jobs
