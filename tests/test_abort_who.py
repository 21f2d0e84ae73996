"""A job ended by an operator's abort says who aborted it and when (issue 25): the store takes the API key's name
and the time from the audit trail (the access layer's record of the abort request), and the history, the job and
the CLI's ``job list`` show them. Judged over HTTP with named keys, and against the audit rows read with sqlite3."""
from __future__ import annotations

import logging
import sqlite3
import time

import aiohttp
import pytest

from helixhost.host.access import add_key
from test_api import SlowStartController, _harness


@pytest.fixture
async def hk(tmp_path):
    hh, ring = await _harness(tmp_path, factory=SlowStartController)
    hh.keys = {n: add_key(hh.store, n, "operator")[0] for n in ("anna", "bert")}
    hh.db = tmp_path / "helixhost.db"
    yield hh
    await hh.api.engine.close()
    await hh.server.close()
    hh.store.close()
    logging.getLogger("helixhost").removeHandler(ring)


async def test_abort_names_the_key_and_the_time(hk):
    t0 = time.time()
    async with aiohttp.ClientSession(hk.url, headers={"X-Api-Key": hk.keys["anna"]}) as a, \
            aiohttp.ClientSession(hk.url, headers={"X-Api-Key": hk.keys["bert"]}) as b:
        async with a.post("/api/jobs", json={"file": "builtin:propeller"}) as r:
            printing = (await r.json())["job"]["id"]
        async with a.post("/api/jobs", json={"file": "builtin:propeller"}) as r:
            queued = (await r.json())["job"]["id"]
        async with a.post(f"/api/jobs/{printing}/start") as r:
            assert r.status in (200, 202)
        async with b.post(f"/api/jobs/{printing}/abort") as r:         # bert aborts anna's print
            assert r.status == 200
        async with a.post(f"/api/jobs/{queued}/abort") as r:           # anna cancels her queued job
            assert r.status == 200
        async with a.get("/api/history") as r:
            hist = {j["id"]: j for j in (await r.json())["jobs"]}
        async with a.get(f"/api/jobs/{printing}") as r:
            one = (await r.json())["job"]
        async with a.get("/api/jobs") as r:
            listed = {j["id"]: j for j in (await r.json())["jobs"]}
    # the witness: the audit trail as the access layer wrote it
    con = sqlite3.connect(hk.db)
    audit = {p: (w, t) for p, w, t in con.execute("SELECT path, who, time FROM audit WHERE path LIKE '%/abort'")}
    con.close()
    assert audit[f"/api/jobs/{printing}/abort"][0] == "bert" and audit[f"/api/jobs/{queued}/abort"][0] == "anna"
    for jid, who in ((printing, "bert"), (queued, "anna")):
        for rec in (hist[jid], listed[jid]):
            assert rec["state"] == "aborted" and rec["aborted_by"] == who
            assert rec["aborted_at"] == audit[f"/api/jobs/{jid}/abort"][1] and t0 <= rec["aborted_at"] <= time.time()
    assert one["aborted_by"] == "bert"


def test_cli_line_says_who_and_when():
    from helixhost.commands.job import _fmt_job
    t = time.mktime((2026, 12, 22, 3, 40, 12, 0, 0, -1))
    line = _fmt_job({"id": 7, "state": "aborted", "progress": 0.5, "name": "prop", "file": "builtin:propeller",
                     "message": "aborted by the operator", "aborted_by": "anna", "aborted_at": t})
    assert line.endswith("aborted by anna at 2026-12-22 03:40:12") and "operator" not in line
    plain = _fmt_job({"id": 8, "state": "completed", "progress": 1, "name": "p", "file": "f", "message": "done"})
    assert plain.endswith("  done")
