"""Roles, hashed keys, one-shot WebSocket tokens, brute-force backoff and the audit trail (issue 15).

The route walk enumerates the app's own router, so a route added without a role fails here. Stored
keys are checked in the raw database file, the audit trail with sqlite3 directly (not the store)."""
from __future__ import annotations

import asyncio
import json
import logging
import sqlite3
import subprocess
import threading
import time

import aiohttp
import pytest

from conftest import PYTHON
from helixhost.host.access import (ANY_ROLE, OPEN, RANK, ROLES, ROUTE_ROLES, FailureLimiter, OneShotTokens, Principal,
                              add_key, check_secret, hash_secret, import_legacy_key, plaintext_warning)
from helixhost.api import route_table
from helixhost.store import JobStore
from test_api import KEY, SlowStartController, _harness

PARAMS = {"{id}": "1", "{name}": "nothing.stl", "{kind}": "disk", "{filename}": "index.html", "{path}": "style.css",
          "{task}": "0123456789ab"}


def concrete(path: str) -> str:
    for k, v in PARAMS.items():
        path = path.replace(k, v)
    return path


@pytest.fixture
async def ha(tmp_path):
    """API with the stand-in engine, plus one key per role."""
    hh, ring = await _harness(tmp_path, factory=SlowStartController)
    hh.keys = {role: (await asyncio.to_thread(add_key, hh.store, f"k-{role}", role))[0]    # scrypt: not on the loop
               for role in ROLES}
    yield hh
    await hh.api.engine.close()
    await hh.server.close()
    hh.store.close()
    logging.getLogger("helixhost").removeHandler(ring)


# -- units ---------------------------------------------------------------------------------------
def test_scrypt_hash_roundtrip():
    h = hash_secret("hx_0123456789ab_secret-secret-secret")
    assert h.startswith("scrypt$16384$8$1$") and "secret" not in h
    assert check_secret("hx_0123456789ab_secret-secret-secret", h)
    assert not check_secret("hx_0123456789ab_secret-secret-secreT", h)
    assert hash_secret("same") != hash_secret("same")          # salted
    assert not check_secret("x", "pbkdf2$garbage")


def test_keys_are_stored_hashed_and_legacy_is_imported(tmp_path):
    store = JobStore(tmp_path / "db.sqlite")
    secret, row = add_key(store, "anna", "operator")
    assert secret.startswith(f"hx_{row['id']}_") and row["role"] == "operator"
    assert import_legacy_key(store, "old-single-key-123") == "imported"
    assert import_legacy_key(store, "old-single-key-123") == "kept"
    assert import_legacy_key(store, "a-changed-key-456") == "updated"
    store.key_revoke("legacy")
    assert import_legacy_key(store, "a-changed-key-456") == "revoked"       # a revocation survives restarts
    assert store.key_by_name("legacy")["revoked"] is not None
    with pytest.raises(Exception, match="exists already"):
        add_key(store, "anna", "viewer")
    with pytest.raises(Exception, match="role"):
        add_key(store, "bob", "root")
    with pytest.raises(Exception, match="reserved"):
        add_key(store, "legacy", "viewer")
    store.close()
    raw = b"".join(p.read_bytes() for p in tmp_path.glob("db.sqlite*"))
    assert secret.encode() not in raw and secret.split("_", 2)[2].encode() not in raw
    assert b"old-single-key-123" not in raw and b"a-changed-key-456" not in raw and b"anna" in raw


def test_limiter_backoff_doubles_and_logs_once_per_burst(caplog):
    t = [1000.0]
    lim = FailureLimiter(max_failures=3, backoff_max_s=4.0, quiet_s=30.0, clock=lambda: t[0])
    caplog.set_level(logging.INFO, "helixhost.host.access")
    waits = []
    for _ in range(5):                 # five rounds of 3 failures, each waiting out its backoff
        for _ in range(3):
            assert lim.retry_after("10.0.0.9") is None
            lim.failure("10.0.0.9")
        w = lim.retry_after("10.0.0.9")
        waits.append(round(w, 3))
        assert lim.retry_after("10.0.0.8") is None         # other addresses are not affected
        t[0] += w + 0.01
    assert waits == [1.0, 2.0, 4.0, 4.0, 4.0]
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "10.0.0.9" in warnings[0].getMessage()
    t[0] += 31                          # quiet: the burst ends with one summary line, counters forgotten
    lim.failure("10.0.0.9")
    assert lim.retry_after("10.0.0.9") is None
    ends = [r.getMessage() for r in caplog.records if "ended" in r.getMessage()]
    assert len(ends) == 1 and "15 failed" in ends[0]
    for _ in range(2):
        lim.failure("10.0.0.9")
    assert lim.retry_after("10.0.0.9") == pytest.approx(1.0)     # a new burst starts at 1 s again
    assert len([r for r in caplog.records if r.levelno == logging.WARNING]) == 2


def test_oneshot_tokens_single_use_expiry_and_address():
    t = [0.0]
    tok = OneShotTokens(ttl_s=10.0, clock=lambda: t[0])
    p = Principal("anna", "viewer", "abc")
    a = tok.issue(p, "127.0.0.1")
    assert tok.redeem(a, "127.0.0.1") == (p, "")
    assert tok.redeem(a, "127.0.0.1")[0] is None                 # used
    b = tok.issue(p, "127.0.0.1")
    t[0] = 10.5
    got, why = tok.redeem(b, "127.0.0.1")
    assert got is None and "expired" in why
    c = tok.issue(p, "127.0.0.1")
    got, why = tok.redeem(c, "10.1.1.1")
    assert got is None and "address" in why
    assert tok.redeem(c, "127.0.0.1")[0] is None                 # a failed redeem also uses it up


def test_plaintext_warning():
    assert plaintext_warning("127.0.0.1", False) is None and plaintext_warning("0.0.0.0", True) is None
    w = plaintext_warning("0.0.0.0", False)
    assert "NO TLS" in w and "server.tls_cert" in w and "server.tls_key" in w


# -- every route, every role ---------------------------------------------------------------------
def test_every_registered_route_has_a_role(tmp_path):
    async def go():
        hh, ring = await _harness(tmp_path)
        try:
            routes = route_table(hh.server.app)
        finally:
            await hh.api.engine.close()
            await hh.server.close()
            hh.store.close()
            logging.getLogger("helixhost").removeHandler(ring)
        return routes
    routes = asyncio.run(go())
    missing = {(m, p) for p, m in routes} - set(ROUTE_ROLES)
    assert not missing, f"routes without a role in helixhost.host.access.ROUTE_ROLES: {missing}"
    assert set(ROUTE_ROLES) - {(m, p) for p, m in routes} == set()        # no stale entries either
    assert ("POST", "/api/printer/emergency_stop") in ANY_ROLE


async def test_walk_every_route_with_every_role(ha):
    routes = sorted(route_table(ha.server.app))
    assert len(routes) >= 25
    seen = {}
    async with aiohttp.ClientSession(ha.url) as s:
        for role in ROLES + (None,):
            hdr = {"X-Api-Key": ha.keys[role]} if role else {}
            for path, method in routes:
                need = ROUTE_ROLES[(method, path)]
                async with s.request(method, concrete(path), headers=hdr) as r:
                    body = await r.read()
                    status = r.status
                allowed = need == OPEN or (role is not None and (RANK[role] >= RANK[need] or
                                                                 (method, path) in ANY_ROLE))
                seen[(role, method, path)] = status
                if allowed:
                    assert status not in (401, 403, 429, 500), (role, method, path, status, body[:300])
                elif role is None:
                    assert status == 401, (method, path, status)
                else:
                    assert status == 403, (role, method, path, status, body[:300])
                    err = json.loads(body)
                    assert err["required_role"] == need and err["role"] == role
                    assert f"needs the {need}" in err["error"]["message"], err
    # the spot checks the issue names
    assert seen[("viewer", "POST", "/api/printer/emergency_stop")] == 200
    assert seen[("viewer", "POST", "/api/jobs/{id}/start")] == 403
    assert seen[("operator", "GET", "/api/audit")] == 403
    assert seen[("admin", "GET", "/api/audit")] == 200


async def test_openapi_names_every_routes_role(ha):
    async with aiohttp.ClientSession(ha.url, headers={"X-Api-Key": ha.keys["viewer"]}) as s:
        async with s.get("/api/openapi.json") as r:
            doc = await r.json()
    for (method, path), role in ROUTE_ROLES.items():
        op = doc["paths"][path][method.lower()]
        assert op["x-required-role"] == ("any" if (method, path) in ANY_ROLE else role), (method, path)
        assert op["description"].startswith("Role: "), (method, path)
        if role != OPEN and (method, path) not in ANY_ROLE:
            assert role in op["description"]


async def test_legacy_key_is_admin_and_revocation_is_immediate(ha):
    async with aiohttp.ClientSession(ha.url) as s:
        async with s.get("/api/access/whoami", headers={"X-Api-Key": KEY}) as r:
            assert (await r.json()) == {"name": "legacy", "role": "admin", "via": "key",
                                        "roles": ["viewer", "operator", "admin"]}
        hdr = {"X-Api-Key": ha.keys["operator"]}
        async with s.get("/api/access/whoami", headers=hdr) as r:
            assert (await r.json())["role"] == "operator"
        # revoked through the CLI, i.e. another process on the same database
        r = subprocess.run([PYTHON, "-m", "helixhost.cli", "keys", "--data-dir", str(ha.store.path.parent),
                            "revoke", "k-operator"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        async with s.get("/api/access/whoami", headers=hdr) as r:
            assert r.status == 401 and "revoked" in (await r.json())["error"]["message"]
            assert r.headers["WWW-Authenticate"].startswith("ApiKey ")
        async with s.get("/api/access/keys", headers={"X-Api-Key": KEY}) as r:
            keys = {k["name"]: k for k in (await r.json())["keys"]}
        assert keys["k-operator"]["revoked"] and keys["legacy"]["legacy"] and "hash" not in keys["legacy"]


async def test_the_legacy_key_is_imported_at_start_up_on_a_thread_before_the_first_request(tmp_path, monkeypatch):
    """Issue 20: importing the key of earlier versions hashes it (scrypt, slow on purpose): on a thread of the app's
    start-up, never the event loop's, and done before the server answers (the key works at the first request)."""
    from helixhost.host import access
    threads = []

    def spy(store, secret):
        threads.append(threading.get_ident())
        return real(store, secret)
    real = access.import_legacy_key
    monkeypatch.setattr(access, "import_legacy_key", spy)
    hh, ring = await _harness(tmp_path, factory=SlowStartController)
    try:
        assert threads and threading.get_ident() not in threads, "the legacy key was hashed on the event loop"
        assert hh.api.access.legacy == "imported"
        async with aiohttp.ClientSession(hh.url) as s:
            async with s.get("/api/access/whoami", headers={"X-Api-Key": KEY}) as r:
                assert (await r.json())["name"] == "legacy"
    finally:
        await hh.api.engine.close()
        await hh.server.close()
        hh.store.close()
        logging.getLogger("helixhost").removeHandler(ring)


# -- one-shot tokens -----------------------------------------------------------------------------
async def test_websocket_oneshot_token(ha):
    async with aiohttp.ClientSession(ha.url) as s:
        async with s.post("/api/access/oneshot", headers={"X-Api-Key": ha.keys["viewer"]}) as r:
            body = await r.json()
            assert r.status == 200 and body["expires_in_s"] == 10 and body["role"] == "viewer"
        tok = body["token"]
        async with s.ws_connect(f"/websocket?token={tok}") as ws:
            assert (await ws.receive_json(timeout=5))["type"] == "hello"
        with pytest.raises(aiohttp.WSServerHandshakeError) as ei:          # one connection per token
            await s.ws_connect(f"/websocket?token={tok}")
        assert ei.value.status == 401
        async with s.post("/api/access/oneshot", headers={"X-Api-Key": ha.keys["viewer"]}) as r:
            tok = (await r.json())["token"]
        ha.api.access.tokens.clock = lambda: time.monotonic() + 10.5      # 10.5 s later
        with pytest.raises(aiohttp.WSServerHandshakeError) as ei:
            await s.ws_connect(f"/websocket?token={tok}")
        assert ei.value.status == 401
        ha.api.access.tokens.clock = time.monotonic
        # the key in the URL is refused (it would end up in access logs), with a pointer to the token
        async with s.get(f"/websocket?api_key={ha.keys['viewer']}") as r:
            err = (await r.json())["error"]
            assert r.status == 403 and err["code"] == "key_in_url" and "oneshot" in err["message"]
        async with s.ws_connect("/websocket", headers={"X-Api-Key": ha.keys["viewer"]}) as ws:
            assert (await ws.receive_json(timeout=5))["type"] == "hello"


async def test_key_in_url_when_allowed(tmp_path):
    hh, ring = await _harness(tmp_path, allow_key_in_url=True)
    try:
        async with aiohttp.ClientSession(hh.url) as s:
            async with s.ws_connect(f"/websocket?api_key={KEY}") as ws:
                assert (await ws.receive_json(timeout=5))["type"] == "hello"
    finally:
        await hh.api.engine.close()
        await hh.server.close()
        hh.store.close()
        logging.getLogger("helixhost").removeHandler(ring)


# -- brute force through the API -----------------------------------------------------------------
async def test_failed_auth_backoff_over_http(tmp_path, caplog):
    hh, ring = await _harness(tmp_path, auth_max_failures=3, auth_backoff_max_s=8)
    caplog.set_level(logging.INFO, "helixhost.host.access")
    try:
        async with aiohttp.ClientSession(hh.url) as s:
            for _ in range(3):
                async with s.get("/api/jobs", headers={"X-Api-Key": "wrong-wrong-wrong"}) as r:
                    assert r.status == 401
            for key in ("wrong-wrong-wrong", KEY):                       # even the right key waits
                async with s.get("/api/jobs", headers={"X-Api-Key": key}) as r:
                    assert r.status == 429 and r.headers["Retry-After"] == "1"
                    assert (await r.json())["error"]["code"] == "too_many_failures"
            async with s.get("/api/version") as r:                       # open routes stay open
                assert r.status == 200
            # the emergency stop is never held back by the backoff: the right key reaches the handler (whatever
            # the machine answers), a wrong one is refused as wrong, not told to wait
            async with s.post("/api/printer/emergency_stop", headers={"X-Api-Key": KEY}) as r:
                assert r.status not in (401, 403, 429), (r.status, await r.text())
            async with s.post("/api/printer/emergency_stop", headers={"X-Api-Key": "wrong-wrong-wrong"}) as r:
                assert r.status == 401
            await asyncio.sleep(1.1)
            async with s.get("/api/jobs", headers={"X-Api-Key": KEY}) as r:
                assert r.status == 200
            for _ in range(3):
                async with s.get("/api/jobs", headers={"X-Api-Key": "wrong-again-wrong"}) as r:
                    assert r.status == 401
            async with s.get("/api/jobs", headers={"X-Api-Key": KEY}) as r:
                assert r.status == 429 and r.headers["Retry-After"] == "2"     # doubled
    finally:
        await hh.api.engine.close()
        await hh.server.close()
        hh.store.close()
        logging.getLogger("helixhost").removeHandler(ring)
    warnings = [r for r in caplog.records if r.name == "helixhost.host.access" and r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "127.0.0.1" in warnings[0].getMessage()


# -- audit trail ---------------------------------------------------------------------------------
async def test_audit_trail(ha):
    db = ha.store.path
    async with aiohttp.ClientSession(ha.url) as s:
        op = {"X-Api-Key": ha.keys["operator"]}
        async with s.post("/api/jobs", json={"file": "builtin:propeller"}, headers=op) as r:
            assert r.status == 201
            jid = (await r.json())["job"]["id"]
        async with s.get("/api/jobs", headers=op) as r:                  # a read: not recorded
            assert r.status == 200
        async with s.post(f"/api/jobs/{jid}/start", headers={"X-Api-Key": ha.keys["viewer"]}) as r:
            assert r.status == 403                                       # refused, and recorded
        async with s.delete(f"/api/jobs/{jid}", headers={"X-Api-Key": "wrong-key-wrong"}) as r:
            assert r.status == 401                                       # a wrong key: recorded too
        async with s.post("/api/printer/emergency_stop", headers={"X-Api-Key": ha.keys["viewer"]}) as r:
            assert r.status == 200
        async with s.post("/api/access/oneshot", headers=op) as r:       # issues a token, changes nothing
            assert r.status == 200
        async with s.get("/api/audit", headers={"X-Api-Key": ha.keys["admin"]}) as r:
            api_rows = (await r.json())["audit"]
    con = sqlite3.connect(db)
    rows = [dict(zip(("who", "role", "remote", "method", "path", "status", "detail"), row)) for row in
            con.execute("SELECT who, role, remote, method, path, status, detail FROM audit ORDER BY id")]
    con.close()
    assert [(r["who"], r["role"], r["method"], r["path"], r["status"]) for r in rows] == [
        ("k-operator", "operator", "POST", "/api/jobs", 201),
        ("k-viewer", "viewer", "POST", f"/api/jobs/{jid}/start", 403),
        (None, None, "DELETE", f"/api/jobs/{jid}", 401),
        ("k-viewer", "viewer", "POST", "/api/printer/emergency_stop", 200)]
    assert all(r["remote"] == "127.0.0.1" for r in rows)
    assert json.loads(rows[1]["detail"]) == {"id": str(jid), "error": "role_required"}
    assert [r["path"] for r in api_rows] == [r["path"] for r in reversed(rows)]      # newest first
    r = subprocess.run([PYTHON, "-m", "helixhost.cli", "audit", "--data-dir", str(db.parent), "--json"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert [x["who"] for x in json.loads(r.stdout)] == ["k-viewer", None, "k-viewer", "k-operator"]
    r = subprocess.run([PYTHON, "-m", "helixhost.cli", "audit", "--data-dir", str(db.parent)],
                       capture_output=True, text=True, timeout=60)
    assert "k-operator (operator)" in r.stdout and "/api/jobs" in r.stdout and "(wrong key)" in r.stdout


def test_keys_cli_shows_once_and_lists(tmp_path):
    base = [PYTHON, "-m", "helixhost.cli", "keys", "--data-dir", str(tmp_path)]
    r = subprocess.run(base + ["add", "floor-screen", "--role", "viewer", "--json"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    new = json.loads(r.stdout)
    assert new["key"].startswith("hx_") and new["role"] == "viewer"
    r = subprocess.run(base + ["list"], capture_output=True, text=True, timeout=60)
    assert "floor-screen" in r.stdout and "viewer" in r.stdout and new["key"] not in r.stdout
    r = subprocess.run(base + ["add", "bad name", "--role", "viewer"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "key name" in r.stderr
    r = subprocess.run(base + ["revoke", "nobody"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "no key named 'nobody'" in r.stderr


async def test_revoking_a_key_closes_its_open_websockets(ha):
    async with aiohttp.ClientSession(ha.url) as s:
        async with s.post("/api/access/oneshot", headers={"X-Api-Key": ha.keys["viewer"]}) as r:
            tok = (await r.json())["token"]
        async with s.ws_connect(f"/websocket?token={tok}") as ws, \
                s.ws_connect("/websocket", headers={"X-Api-Key": ha.keys["operator"]}) as other:
            assert (await ws.receive_json(timeout=5))["type"] == "hello"
            ha.store.key_revoke("k-viewer")
            t0 = time.monotonic()
            while True:
                msg = await ws.receive(timeout=10)
                if msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.CLOSING):
                    break
            assert ws.close_code == 4403 and time.monotonic() - t0 < 5
            assert not other.closed                      # the other key's socket stays open
            await other.send_json({"op": "ping"})
            for _ in range(50):
                if (await other.receive_json(timeout=5))["type"] == "pong":
                    break
            else:
                pytest.fail("no pong on the socket of a valid key")
