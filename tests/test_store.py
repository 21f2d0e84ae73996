"""Job store: transitions, WAL, journal durability across reopen, atomic claims, name sanitising."""
from __future__ import annotations

import sqlite3
import threading
from concurrent.futures import ThreadPoolExecutor

import pytest

from helixhost.store import (Conflict, IllegalTransition, InvalidName, JobStore, NotFound, SCHEMA_VERSION,
                             TRANSITIONS, sanitize_filename)


@pytest.fixture
def store(tmp_path):
    s = JobStore(tmp_path / "db.sqlite")
    yield s
    s.close()


def test_wal_and_schema(store, tmp_path):
    assert store.journal_mode() == "wal"
    assert store.schema_version() == SCHEMA_VERSION
    assert (tmp_path / "files").is_dir()


def test_migration_from_v1(tmp_path):
    from helixhost import store as st
    db = tmp_path / "old.sqlite"
    c = sqlite3.connect(db)
    c.executescript(st._MIGRATIONS[1] + "CREATE TABLE schema_version (version INTEGER NOT NULL);"
                    "INSERT INTO schema_version VALUES (1);"
                    "INSERT INTO jobs (name, file, created) VALUES ('old', 'builtin:propeller', 0);")
    c.close()
    s = JobStore(db)
    try:
        assert s.schema_version() == SCHEMA_VERSION
        job = s.get_job(1)
        assert job["name"] == "old" and job["owner"] is None and job["state"] == "queued"
    finally:
        s.close()


def test_newer_schema_refused(tmp_path):
    s = JobStore(tmp_path / "db.sqlite")
    s._db.execute("UPDATE schema_version SET version=99")
    s.close()
    with pytest.raises(Exception, match="newer"):
        JobStore(tmp_path / "db.sqlite")


def test_files_sanitised_and_never_overwritten(store):
    a = store.add_file("../../etc/part.stl", b"one")
    assert a == "part.stl"
    b = store.add_file("part.stl", b"two")
    assert b == "part_1.stl"
    assert (store.files_dir / a).read_bytes() == b"one" and (store.files_dir / b).read_bytes() == b"two"
    for p in store.files_dir.iterdir():
        assert p.resolve().parent == store.files_dir.resolve()
    assert {f["name"] for f in store.list_files()} == {a, b}
    with pytest.raises(InvalidName, match="extension"):
        store.add_file("../../etc/passwd", b"x")
    with pytest.raises(InvalidName):
        store.add_file("..", b"x")


@pytest.mark.parametrize("raw, safe", [
    ("..\\..\\windows\\evil.STL", "evil.stl"), ("a b/c d.obj", "c_d.obj"), (".hidden.ply", "hidden.ply"),
    ("x" * 300 + ".stl", "x" * 116 + ".stl"), ("naïve.3mf", "naive.3mf"), ("job.yaml", "job.yaml"),
])
def test_sanitize(raw, safe):
    assert sanitize_filename(raw) == safe


def test_transitions(store):
    store.add_file("p.stl", b"x")
    j = store.create_job("p.stl", options={"units": "mm"})
    assert j["state"] == "queued" and j["options"] == {"units": "mm"} and j["name"] == "p"
    j = store.set_state(j["id"], "printing")
    assert j["started"] is not None
    with pytest.raises(IllegalTransition):
        store.set_state(j["id"], "printing")
    store.set_state(j["id"], "paused")
    store.set_state(j["id"], "printing")
    j = store.set_state(j["id"], "completed", "done")
    assert j["finished"] is not None and j["progress"] == 1.0 and j["message"] == "done"
    with pytest.raises(IllegalTransition, match="completed") as ei:
        store.set_state(j["id"], "printing")
    assert "new job" in str(ei.value)
    assert [h["id"] for h in store.history()] == [j["id"]]
    kinds = [e["message"] for e in store.events(j["id"])]
    assert "printing -> completed: done" in kinds and any("created" in e["kind"] for e in store.events(j["id"]))
    with pytest.raises(NotFound):
        store.get_job(999)
    with pytest.raises(NotFound):
        store.create_job("missing.stl")


def test_every_illegal_transition_refused(store):
    for cur, allowed in TRANSITIONS.items():
        for new in TRANSITIONS:
            j = store.create_job("builtin:propeller")
            path = {"queued": [], "printing": ["printing"], "paused": ["printing", "paused"],
                    "completed": ["printing", "completed"], "aborted": ["aborted"], "failed": ["failed"],
                    "interrupted": ["printing", "interrupted"]}[cur]
            for s in path:
                store.set_state(j["id"], s)
            if new in allowed:
                assert store.set_state(j["id"], new)["state"] == new
            else:
                with pytest.raises(IllegalTransition):
                    store.set_state(j["id"], new)
                assert store.get_job(j["id"])["state"] == cur


def test_update_job_and_unknown_field(store):
    j = store.create_job("builtin:propeller")
    assert store.update_job(j["id"], progress=0.5, last_line=123)["last_line"] == 123
    with pytest.raises(Exception, match="unknown job field"):
        store.update_job(j["id"], state="completed")


def test_journal_survives_reopen(tmp_path):
    s = JobStore(tmp_path / "db.sqlite")
    j = s.create_job("builtin:propeller")
    assert s.journal_read(j["id"]) is None
    s.journal_write(j["id"], 10)
    s.journal_write(j["id"], 123456)
    s.close()
    s2 = JobStore(tmp_path / "db.sqlite")
    try:
        assert s2.journal_read(j["id"]) == 123456
        assert s2._jdb.execute("PRAGMA synchronous").fetchone()[0] == 2      # FULL
    finally:
        s2.close()


def test_concurrent_claims_exactly_one_wins(tmp_path):
    s = JobStore(tmp_path / "db.sqlite")
    j = s.create_job("builtin:propeller")
    barrier = threading.Barrier(8)

    def claim(i):
        barrier.wait()
        try:
            s.claim(j["id"], f"client-{i}")
            return "ok"
        except Conflict as e:
            return str(e)

    with ThreadPoolExecutor(8) as ex:
        results = list(ex.map(claim, range(8)))
    assert results.count("ok") == 1
    assert all("already being started" in r for r in results if r != "ok")
    owner = s.get_job(j["id"])["owner"]
    assert owner.startswith("client-")
    # a second job cannot be claimed while the first is held
    j2 = s.create_job("builtin:propeller")
    with pytest.raises(Conflict, match=f"job {j['id']}"):
        s.claim(j2["id"], "x")
    # final state releases the claim
    s.set_state(j["id"], "printing")
    s.set_state(j["id"], "aborted")
    assert s.get_job(j["id"])["owner"] is None
    assert s.claim(j2["id"], "x")["owner"] == "x"
    with pytest.raises(IllegalTransition):
        s.claim(j["id"], "y")                      # aborted: not startable
    s.close()


def test_claims_across_processes_style_connections(tmp_path):
    """Two JobStore objects on one file (as two processes would have) still see one winner."""
    a, b = JobStore(tmp_path / "db.sqlite"), JobStore(tmp_path / "db.sqlite")
    j = a.create_job("builtin:propeller")
    a.claim(j["id"], "a")
    with pytest.raises(Conflict):
        b.claim(j["id"], "b")
    assert b.release_stale_claims() == 1
    assert b.claim(j["id"], "b")["owner"] == "b"
    a.close(), b.close()


def test_delete(store):
    j = store.create_job("builtin:propeller")
    store.set_state(j["id"], "printing")
    with pytest.raises(Conflict, match="abort it"):
        store.delete_job(j["id"])
    store.set_state(j["id"], "aborted")
    store.journal_write(j["id"], 5)
    store.delete_job(j["id"])
    with pytest.raises(NotFound):
        store.get_job(j["id"])
    assert store.journal_read(j["id"]) is None


def test_bad_ids_and_states(store):
    with pytest.raises(NotFound, match="not a job number"):
        store.get_job("abc")
    with pytest.raises(Exception, match="unknown job state"):
        store.list_jobs(["bogus"])
