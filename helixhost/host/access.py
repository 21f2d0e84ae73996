"""Who may do what: API keys with roles, one-shot WebSocket tokens, brute-force backoff, audit trail.

Roles (each key has one; a higher role may do everything a lower one may):

* ``viewer``: status, live pictures, files/jobs/history/logs (reading), the WebSocket, ``GET /metrics``;
* ``operator``: also upload, queue, start, pause, resume, abort, delete, printer reset;
* ``admin``: also the audit trail, the key list (and, as they are added, settings, machine profile
  changes and calibration apply).

The emergency stop is allowed for EVERY authenticated role: stopping a machine is never locked behind
a permission.  :data:`ROUTE_ROLES` is the table of every route's role; a route missing from it is
refused (fail closed, HTTP 500 naming the route) and ``tests/test_access.py`` walks the app's router
so a new route without a role fails the test.

Keys (``helixhost keys add|list|revoke``) look like ``hx_<id>_<secret>``; the store keeps only an
scrypt hash (:func:`hash_secret`; standard library, memory-hard so a copied database cannot be
brute-forced at GPU speed).  A verified key is remembered in memory (sha256 of the presented key per
stored hash) so a request costs one SQLite lookup, not one scrypt; the row is read on every request,
so a key revoked from the CLI (another process) stops working at once.  The single key of earlier
versions (``server.api_key``, ``server.api_key_file`` or ``data_dir/api_key``) is imported as the
admin key named ``legacy`` and keeps working until revoked.

WebSocket: ``POST /api/access/oneshot`` -> a token valid for ONE connection within 10 s from the same
client address (``/websocket?token=...``); ``?api_key=`` in the URL is refused unless
``server.allow_key_in_url`` is true.  Failed authentications are counted per client address: after
``server.auth_max_failures`` the address is refused with 429 for 1 s, then 2, 4, ... up to
``server.auth_backoff_max_s``; one warning per burst.  Every state-changing request (POST/PUT/PATCH/
DELETE) made with a credential is recorded in the store's audit table (who, role, what, when, from where).
"""
from __future__ import annotations

import asyncio
import base64
import hashlib
import hmac
import json
import logging
import math
import re
import secrets
import time
from dataclasses import dataclass

from aiohttp import web

from . import store_calls
from .http.errors import ApiError
from .http.jsonutil import cancel_and_wait, query_int

log = logging.getLogger("helixhost.host.access")

ROLES = ("viewer", "operator", "admin")
RANK = {r: i for i, r in enumerate(ROLES)}
OPEN = "open"              # no credential needed
SCRAPE = "scrape"          # the role of server.metrics_token: GET /metrics only
LEGACY_NAME = "legacy"
ONESHOT_TTL_S = 10.0
KEY_RE = re.compile(r"^hx_([0-9a-f]{12})_[A-Za-z0-9_-]{20,}$")
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.@-]{0,63}$")

#: (METHOD, route path as in the OpenAPI document) -> role needed.  EVERY route must be listed.
ROUTE_ROLES: dict[tuple[str, str], str] = {
    ("GET", "/"): OPEN,
    ("GET", "/{filename}"): OPEN,
    ("GET", "/static/{path}"): OPEN,
    ("GET", "/api/version"): OPEN,
    ("GET", "/api/openapi.json"): "viewer",
    ("GET", "/api/logs"): "viewer",
    ("GET", "/api/printer"): "viewer",
    ("POST", "/api/printer/emergency_stop"): "viewer",      # every authenticated role, on purpose
    ("POST", "/api/printer/reset"): "operator",
    ("POST", "/api/jobs/pack"): "operator",                  # stores the packed job file
    ("GET", "/api/jobs/{id}/estimate"): "viewer",
    ("POST", "/api/calibration/{kind}"): "operator",        # queues a calibration job like any job
    ("GET", "/api/calibration/{kind}/sheet.png"): "viewer",
    ("POST", "/api/calibration/apply/{kind}"): "admin",     # writes the machine profile
    ("GET", "/api/printer/live/{kind}.png"): "viewer",
    ("GET", "/api/files"): "viewer",
    ("POST", "/api/files"): "operator",
    ("GET", "/api/files/{name}"): "viewer",
    ("DELETE", "/api/files/{name}"): "operator",
    ("GET", "/api/jobs"): "viewer",
    ("POST", "/api/jobs"): "operator",
    ("GET", "/api/jobs/{id}"): "viewer",
    ("DELETE", "/api/jobs/{id}"): "operator",
    ("GET", "/api/jobs/{id}/preview.png"): "viewer",
    ("POST", "/api/jobs/{id}/start"): "operator",
    ("POST", "/api/jobs/{id}/pause"): "operator",
    ("POST", "/api/jobs/{id}/resume"): "operator",
    ("POST", "/api/jobs/{id}/abort"): "operator",
    ("POST", "/api/jobs/{id}/exclude"): "operator",
    ("GET", "/api/jobs/{id}/partmap.png"): "viewer",         # which part is at each pixel of the live disk
    ("GET", "/api/jobs/{id}/record"): "viewer",              # the build record (issue 22; routes/record.py)
    ("GET", "/api/jobs/{id}/record.pdf"): "viewer",
    ("GET", "/api/jobs/{id}/parts"): "viewer",               # serials and UUIDs of the job's parts
    ("GET", "/api/jobs/pack/{task}"): "viewer",               # a background packing's progress / result
    ("DELETE", "/api/jobs/pack/{task}"): "operator",          # cancel it
    ("GET", "/api/history"): "viewer",
    ("GET", "/api/notify"): "viewer",
    ("GET", "/api/printer/build_box"): "viewer",
    ("POST", "/api/printer/build_box"): "operator",          # open (the drive goes limp first), emptied, exchanged                        # delivery targets, backlog; the OPC UA server
    ("GET", "/websocket"): "viewer",
    ("POST", "/api/access/oneshot"): "viewer",
    ("GET", "/api/access/whoami"): "viewer",
    ("GET", "/api/access/keys"): "admin",
    ("GET", "/api/audit"): "admin",
    ("GET", "/metrics"): "viewer",                          # or the scrape token
    ("GET", "/api/consumables"): "viewer",                  # issue 23: materials, counters, heads, plan
    ("GET", "/api/materials"): "viewer",
    ("POST", "/api/materials/{kind}/load"): "operator",     # a new lot into the machine
    ("POST", "/api/materials/{kind}/set"): "admin",         # a correction of what is on hand
    ("GET", "/api/maintenance"): "viewer",
    ("POST", "/api/maintenance/{name}/done"): "operator",
    ("GET", "/api/heads"): "viewer",
}
#: the routes every authenticated role may use whatever the table's rank says (documented as such)
ANY_ROLE = frozenset({("POST", "/api/printer/emergency_stop")})
#: state-changing methods that are recorded in the audit trail, and routes left out of it
AUDITED_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
NOT_AUDITED = frozenset({("POST", "/api/access/oneshot")})     # issues a token, changes nothing


#: where the authenticated Principal is kept on the request
PRINCIPAL = web.RequestKey("principal", object) if hasattr(web, "RequestKey") else "principal"


class AccessError(Exception):
    """A key operation was refused (bad name or role); the message says what to do."""


def route_path(route) -> str | None:
    """The OpenAPI-style path of an aiohttp route (``{path:.+}`` -> ``{path}``); None if unmatched."""
    res = getattr(route, "resource", None)
    if res is None:
        return None
    info = res.get_info()
    return info.get("formatter") or info.get("path")


def role_label(role: str, method: str = "", path: str = "") -> str:
    if (method, path) in ANY_ROLE:
        return "any authenticated role (viewer, operator or admin): stopping is never locked behind a permission"
    if role == OPEN:
        return "none (open to everyone)"
    higher = ROLES[RANK[role] + 1:]
    return role + (f" (or {' or '.join(higher)})" if higher else "") + \
        (" or the server.metrics_token scrape token" if path == "/metrics" else "")


# ------------------------------------------------------------------------------------------------
# key hashing
# ------------------------------------------------------------------------------------------------
SCRYPT_N, SCRYPT_R, SCRYPT_P = 2 ** 14, 8, 1       # ~16 MiB, ~60 ms on the target machine


def hash_secret(secret: str, *, n: int = SCRYPT_N, r: int = SCRYPT_R, p: int = SCRYPT_P) -> str:
    salt = secrets.token_bytes(16)
    dk = hashlib.scrypt(secret.encode("utf-8"), salt=salt, n=n, r=r, p=p, maxmem=64 * 2 ** 20, dklen=32)
    b64 = lambda b: base64.b64encode(b).decode("ascii")        # noqa: E731
    return f"scrypt${n}${r}${p}${b64(salt)}${b64(dk)}"


def check_secret(secret: str, stored: str) -> bool:
    try:
        algo, n, r, p, salt, dk = stored.split("$")
        if algo != "scrypt":
            return False
        want = base64.b64decode(dk)
        got = hashlib.scrypt(secret.encode("utf-8", "replace"), salt=base64.b64decode(salt), n=int(n), r=int(r),
                             p=int(p), maxmem=64 * 2 ** 20, dklen=len(want))
    except (ValueError, TypeError):
        return False
    return hmac.compare_digest(got, want)


def public_key(row: dict) -> dict:
    """A key record without its hash (for lists and the API)."""
    return {k: row[k] for k in ("id", "name", "role", "created", "last_used", "revoked")} | \
        {"legacy": bool(row.get("legacy"))}


def add_key(store, name: str, role: str) -> tuple[str, dict]:
    """Create a key; returns ``(secret, record)``. The secret is not stored: show it once."""
    if role not in ROLES:
        raise AccessError(f"role {role!r} is not one of: {', '.join(ROLES)}")
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise AccessError(f"key name {name!r}: use 1-64 letters, digits and . _ @ - (e.g. the person or "
                          f"station: 'floor-screen', 'anna')")
    if name == LEGACY_NAME:
        raise AccessError(f"the name {LEGACY_NAME!r} is reserved for the key of earlier versions; choose another")
    key_id = secrets.token_hex(6)
    secret = f"hx_{key_id}_{secrets.token_urlsafe(32)}"
    row = store.key_insert(key_id, name, role, hash_secret(secret))
    return secret, row


def import_legacy_key(store, secret: str | None) -> str:
    """Migration: the single key of earlier versions becomes the admin key ``legacy``.

    Returns what happened: ``none``, ``imported``, ``kept``, ``updated`` (the configured key changed) or
    ``revoked`` (it was revoked: it stays refused, and a warning says to remove it from the settings)."""
    if not secret:
        return "none"
    row = store.key_by_name(LEGACY_NAME)
    if row is None:
        store.key_insert("legacy", LEGACY_NAME, "admin", hash_secret(secret), legacy=True)
        log.info("the API key of earlier versions was imported as the admin key %r (stored hashed; "
                 "'helixhost keys revoke %s' disables it)", LEGACY_NAME, LEGACY_NAME)
        return "imported"
    if row["revoked"] is not None:
        if not check_secret(secret, row["hash"]):
            return "revoked"
        log.warning("the configured API key (server.api_key / api_key_file / data_dir/api_key) was revoked "
                    "as %r and is refused; remove it from the settings or data_dir", LEGACY_NAME)
        return "revoked"
    if check_secret(secret, row["hash"]):
        return "kept"
    store.key_update_hash(row["id"], hash_secret(secret))
    log.warning("the configured API key changed since the last start; the admin key %r now takes the new one",
                LEGACY_NAME)
    return "updated"


@dataclass(frozen=True)
class Principal:
    name: str                  # key name (who)
    role: str                  # viewer, operator, admin or scrape
    key_id: str | None = None
    via: str = "key"           # key, oneshot, scrape


class KeyRing:
    """Verifies presented keys against the store (hashes), with an in-memory cache of verified ones."""

    TOUCH_EVERY_S = 60.0

    def __init__(self, store):
        self.store = store
        self._ok: dict[str, tuple[str, bytes]] = {}      # key id -> (stored hash, sha256 of the secret)
        self._touched: dict[str, float] = {}
        self._sem = asyncio.Semaphore(1)                 # at most one scrypt at a time (one core)

    def _row_for(self, secret: str) -> dict | None:
        m = KEY_RE.match(secret)
        if m:
            return self.store.key_get(m.group(1))
        if len(secret) < 8 or len(secret) > 512:
            return None
        return self.store.key_by_name(LEGACY_NAME)

    async def verify(self, secret: str) -> Principal | None:
        row = await store_calls.api_call(self.store, self._row_for, secret)     # off the loop (a store read)
        if row is None or row["revoked"] is not None or row["role"] not in ROLES:
            return None
        digest = hashlib.sha256(secret.encode("utf-8", "replace")).digest()
        hit = self._ok.get(row["id"])
        if hit is None or hit[0] != row["hash"] or not hmac.compare_digest(hit[1], digest):
            async with self._sem:
                ok = await asyncio.to_thread(check_secret, secret, row["hash"])
            if not ok:
                return None
            self._ok[row["id"]] = (row["hash"], digest)
        now = time.monotonic()
        if now - self._touched.get(row["id"], -1e9) > self.TOUCH_EVERY_S:
            self._touched[row["id"]] = now
            try:      # off the loop, a lock waited for briefly (store_calls): a locked database never stalls it
                await store_calls.call(self.store, self.store.key_touch, row["id"], busy_ms=200)
            except Exception:              # a busy database must not refuse a valid key
                log.debug("cannot record the use of key %s", row["name"], exc_info=True)
        return Principal(row["name"], row["role"], row["id"])

    def still_valid(self, p: Principal) -> bool:
        if p.key_id is None:
            return True
        row = self.store.key_get(p.key_id)
        return row is not None and row["revoked"] is None


# ------------------------------------------------------------------------------------------------
# one-shot tokens
# ------------------------------------------------------------------------------------------------
class OneShotTokens:
    """Tokens for one WebSocket connection each, within ``ttl_s``, from the address that asked."""

    MAX = 10_000

    def __init__(self, ttl_s: float = ONESHOT_TTL_S, clock=time.monotonic):
        self.ttl_s, self.clock = ttl_s, clock
        self._t: dict[str, tuple[Principal, str | None, float]] = {}

    def issue(self, p: Principal, remote: str | None) -> str:
        now = self.clock()
        if len(self._t) > self.MAX // 2:
            for k in [k for k, v in self._t.items() if v[2] < now]:
                del self._t[k]
        if len(self._t) >= self.MAX:
            raise OverflowError("too many unused one-shot tokens")
        tok = secrets.token_urlsafe(24)
        self._t[tok] = (p, remote, now + self.ttl_s)
        return tok

    def redeem(self, token: str, remote: str | None) -> tuple[Principal | None, str]:
        """``(principal, "")`` or ``(None, why)``; a token is gone after its first use, good or not."""
        got = self._t.pop(token, None)
        if got is None:
            return None, "the token is unknown or was used already (each token opens one connection)"
        p, addr, until = got
        if self.clock() > until:
            return None, f"the token expired (valid {self.ttl_s:g} s)"
        if addr != remote:
            return None, "the token was issued to another client address"
        return p, ""


# ------------------------------------------------------------------------------------------------
# brute force
# ------------------------------------------------------------------------------------------------
class FailureLimiter:
    """Failed authentications per client address: after ``max_failures`` in a burst the address is
    refused for 1 s, then 2, 4, ... up to ``backoff_max_s``.  A burst ends after ``quiet_s`` without a
    failure (counters forgotten).  One warning per burst, and an info line with the totals at its end."""

    MAX_ADDRS = 10_000

    def __init__(self, max_failures: int = 5, backoff_max_s: float = 300.0, quiet_s: float | None = None,
                 clock=time.monotonic):
        self.max_failures, self.backoff_max_s = int(max_failures), float(backoff_max_s)
        self.quiet_s = float(quiet_s) if quiet_s is not None else max(60.0, 2 * self.backoff_max_s)
        self.clock = clock
        self._a: dict[str, dict] = {}

    def _entry(self, addr: str, now: float) -> dict:
        e = self._a.get(addr)
        if e is not None and now - e["last"] > self.quiet_s and now >= e["until"]:
            self._end(addr, e)
            e = None
        if e is None:
            if len(self._a) >= self.MAX_ADDRS:
                old = min(self._a, key=lambda k: self._a[k]["last"])
                self._end(old, self._a[old])
            e = self._a[addr] = {"fails": 0, "total": 0, "refused": 0, "level": 0, "until": 0.0,
                                 "last": now, "logged": False}
        return e

    def _end(self, addr: str, e: dict) -> None:
        self._a.pop(addr, None)
        if e["logged"]:
            log.info("the burst of failed authentications from %s ended: %d failed, %d refused while backing off",
                     addr, e["total"], e["refused"])

    def retry_after(self, addr: str) -> float | None:
        """Seconds the address must still wait, or None. Counts the refusal."""
        e = self._a.get(addr)
        if e is None:
            return None
        now = self.clock()
        if now < e["until"]:
            e["refused"] += 1
            return e["until"] - now
        return None

    def failure(self, addr: str) -> None:
        now = self.clock()
        e = self._entry(addr, now)
        e["fails"] += 1
        e["total"] += 1
        e["last"] = now
        if e["fails"] >= self.max_failures:
            e["level"] += 1
            wait = min(self.backoff_max_s, 2.0 ** (e["level"] - 1))
            e["until"] = now + wait
            e["fails"] = 0
            if not e["logged"]:
                e["logged"] = True
                log.warning("%d failed authentications from %s: refusing it for %g s (doubling up to %g s while "
                            "it goes on); the rest of this burst is not logged line by line", e["total"], addr,
                            wait, self.backoff_max_s)

    def success(self, addr: str) -> None:
        e = self._a.get(addr)
        if e is not None and self.clock() >= e["until"]:
            e["fails"] = 0


# ------------------------------------------------------------------------------------------------
# the access layer of the API
# ------------------------------------------------------------------------------------------------
def _err(status: int, code: str, message: str, **extra):
    return ApiError(status, code, message, extra or None)


#: the challenge of a 401 (RFC 9110 11.6.1): the scheme is the X-Api-Key header (not Basic: no browser dialog)
CHALLENGE = {"WWW-Authenticate": 'ApiKey realm="helixhost", header="X-Api-Key"'}
BEARER_CHALLENGE = {"WWW-Authenticate": 'Bearer realm="helixhost metrics"'}
REFUSED = "credential_refused"             # request key: a credential was given and refused (audited)


def _unauthorized(request, code: str, message: str, challenge=CHALLENGE, refused: bool = True) -> ApiError:
    """401 with WWW-Authenticate: no credential, or a wrong, expired or revoked one."""
    if refused:
        request[REFUSED] = True
    return ApiError(401, code, message, headers=challenge)


class Access:
    """Authentication, authorisation and audit for :class:`helixhost.api.Api` (``api.access``)."""

    def __init__(self, api, legacy_key: str | None):
        self.api, self.settings, self.store = api, api.settings, api.store
        srv = self.settings.server
        self.keys = KeyRing(self.store)
        self.tokens = OneShotTokens()
        self.limiter = FailureLimiter(getattr(srv, "auth_max_failures", 5), getattr(srv, "auth_backoff_max_s", 300.0))
        self.allow_key_in_url = bool(getattr(srv, "allow_key_in_url", False))
        tok = getattr(srv, "metrics_token", None)
        self.metrics_token = tok.strip().encode() if tok else None
        self._legacy_key = legacy_key
        self.legacy: str | None = None           # what import_legacy_key did, once started (start())
        self._watched: dict = {}                 # open WebSocket -> Principal (closed when its key is revoked)
        self._watch_task: asyncio.Task | None = None

    async def start(self) -> str:
        """The key of earlier versions imported (:func:`import_legacy_key`), before the server takes a request
        (the app's start-up): on a thread, since it hashes or checks the key (scrypt: deliberately slow)."""
        self.legacy = await asyncio.to_thread(import_legacy_key, self.store, self._legacy_key)
        return self.legacy

    # -- who is asking, may they ----------------------------------------------------------------
    @staticmethod
    def required_role(request) -> tuple[str, str | None]:
        route = request.match_info.route
        path = route_path(route)
        if path is None:                        # no such route / method: 404 or 405 after the key check
            p = request.path
            return ("viewer" if p.startswith("/api/") or p in ("/websocket", "/metrics") else OPEN), None
        role = ROUTE_ROLES.get((request.method if request.method != "HEAD" else "GET", path))
        if role is None:
            raise _err(500, "no_role", f"the route {request.method} {path} has no role in "
                                       f"helixhost.host.access.ROUTE_ROLES; it is refused until one is given")
        return role, path

    async def authenticate(self, request) -> Principal | None:
        """Sets ``request["principal"]``; raises ApiError 401/403/429."""
        if request.method == "OPTIONS":
            return None
        role, path = self.required_role(request)
        if role == OPEN:
            return None
        addr = request.remote or "?"
        wait = self.limiter.retry_after(addr)
        # the emergency stop is never held back by the backoff: a right key stops the machine even from an
        # address that is being refused (a wrong one still counts as a failure, and keys are far too long to
        # guess through it)
        if wait is not None and (request.method, path) not in ANY_ROLE:
            raise _err(429, "too_many_failures", f"too many failed authentications from {addr}; wait "
                                                 f"{wait:.0f} s and check the key (the wait doubles while "
                                                 f"failures go on)", retry_after_s=round(wait, 1))
        p = await self._credential(request, path, addr)
        request[PRINCIPAL] = p
        need_ok = (request.method, path) in ANY_ROLE and p.role in ROLES
        if p.role == SCRAPE:
            need_ok = path == "/metrics"
        elif not need_ok:
            need_ok = RANK[p.role] >= RANK[role]
        if not need_ok:
            what = f"{request.method} {path or request.path}"
            raise _err(403, "role_required", f"{what} needs the {role_label(role, request.method, path)} role; the key "
                                         f"{p.name!r} has the {p.role} role; ask an admin for a key with that "
                                         f"role (helixhost keys add NAME --role {role})",
                       required_role=role, role=p.role)
        return p

    async def _credential(self, request, path, addr) -> Principal:
        if path == "/websocket" and "token" in request.query:
            p, why = self.tokens.redeem(request.query.get("token", ""), request.remote)
            if p is not None and not await store_calls.api_call(self.store, self.keys.still_valid, p):
                p, why = None, "the key that asked for the token was revoked"
            if p is None:
                self.limiter.failure(addr)
                raise _unauthorized(request, "token_refused", f"WebSocket token refused: {why}; ask for a new one "
                                                              f"with POST /api/access/oneshot right before connecting")
            return Principal(p.name, p.role, p.key_id, via="oneshot")
        given = request.headers.get("X-Api-Key")
        if given is None and path == "/websocket" and "api_key" in request.query:
            if not self.allow_key_in_url:
                raise _err(403, "key_in_url", "an API key in the URL (?api_key=) is refused: URLs end up in access "
                                              "logs and browser history; connect with ?token= from POST "
                                              "/api/access/oneshot, or send the X-Api-Key header "
                                              "(server.allow_key_in_url: true allows the old way)")
            given = request.query.get("api_key")
        if given is None and path == "/metrics" and self.metrics_token is not None:
            auth = request.headers.get("Authorization", "")
            if auth.startswith("Bearer "):
                if hmac.compare_digest(auth[7:].strip().encode("utf-8", "replace"), self.metrics_token):
                    return Principal("metrics-scraper", SCRAPE, via="scrape")
                self.limiter.failure(addr)
                raise _unauthorized(request, "unauthorized", "the scrape token is wrong; use server.metrics_token",
                                    BEARER_CHALLENGE)
        if given is None or given == "":
            raise _unauthorized(request, "unauthorized", "this request needs an API key: send it in the X-Api-Key "
                                                         "header (an admin creates keys with 'helixhost keys add'; "
                                                         "the key of earlier versions is in data_dir/api_key)",
                                refused=False)
        p = await self.keys.verify(given)
        if p is None:
            self.limiter.failure(addr)
            log.debug("wrong or revoked API key from %s for %s %s", addr, request.method, request.path)
            raise _unauthorized(request, "unauthorized", "the API key is wrong or was revoked; use a key from "
                                                         "'helixhost keys add' (or the key of earlier versions in "
                                                         "data_dir/api_key)")
        self.limiter.success(addr)
        return p

    # -- middlewares ----------------------------------------------------------------------------
    @web.middleware
    async def mw_audit(self, request, handler):
        """Outermost: records state-changing requests made with a credential, with the final status;
        puts Retry-After on the 429 of the brute-force backoff."""
        if request.method not in AUDITED_METHODS:
            return self._retry_after(await handler(request))
        status, resp = 499, None                 # 499: the client went away before the answer
        try:
            resp = self._retry_after(await handler(request))
            status = resp.status
            return resp
        except web.HTTPException as e:
            status = e.status
            raise
        finally:
            await self._record(request, status, resp)

    @staticmethod
    def _retry_after(resp):
        if resp.status == 429 and "Retry-After" not in resp.headers and getattr(resp, "body", None):
            try:
                resp.headers["Retry-After"] = str(max(1, math.ceil(json.loads(resp.body)["retry_after_s"])))
            except (ValueError, KeyError, TypeError):
                pass
        return resp

    async def _record(self, request, status: int, resp) -> None:
        p: Principal | None = request.get(PRINCIPAL)
        path = route_path(request.match_info.route)
        if (request.method, path) in NOT_AUDITED or status == 429:
            return
        if p is None and not request.get(REFUSED):
            return                                # no credential at all (401) or an open route
        detail = {}
        if request.match_info:
            detail.update({k: v for k, v in request.match_info.items()})
        if status >= 400 and resp is not None and getattr(resp, "body", None):
            try:
                detail["error"] = json.loads(resp.body)["error"]["code"]
            except (ValueError, KeyError, TypeError):
                pass
        try:      # off the loop (store_calls): a locked database delays this record, never the loop; a request
            # the store refused (503, nothing changed) waits briefly: the refusal is logged if it cannot be recorded
            await store_calls.call(self.store, self.store.audit_add, p.name if p else None, p.role if p else None,
                                   request.remote, request.method, request.path, status,
                                   json.dumps(detail) if detail else None, busy_ms=200 if status == 503 else
                                   store_calls.API_BUSY_MS)
        except Exception:
            log.exception("cannot write the audit record of %s %s", request.method, request.path)

    # -- open WebSockets of revoked keys ---------------------------------------------------------
    WATCH_EVERY_S = 2.0

    def watch(self, request, ws) -> None:
        """Close ``ws`` (code 4403) as soon as the key it was opened with is revoked."""
        p = request.get(PRINCIPAL)
        if p is None or p.key_id is None:
            return
        self._watched[ws] = p
        if self._watch_task is None or self._watch_task.done():
            self._watch_task = asyncio.ensure_future(self._watch_loop())

    async def _watch_loop(self) -> None:
        while self._watched:
            await asyncio.sleep(self.WATCH_EVERY_S)
            valid: dict = {}
            for ws, p in list(self._watched.items()):
                if ws.closed:
                    self._watched.pop(ws, None)
                    continue
                if p.key_id not in valid:
                    try:
                        valid[p.key_id] = await store_calls.call(self.store, self.keys.still_valid, p)
                    except Exception:
                        valid[p.key_id] = True          # a busy database closes nobody
                if not valid[p.key_id]:
                    self._watched.pop(ws, None)
                    log.warning("closing a WebSocket of the revoked key %r", p.name)
                    try:
                        await ws.close(code=4403, message=b"the key was revoked")
                    except Exception:
                        pass

    async def _stop_watch(self, app) -> None:
        await cancel_and_wait(self._watch_task)

    # -- routes ---------------------------------------------------------------------------------
    def add_routes(self, app) -> None:
        app.on_cleanup.append(self._stop_watch)
        r = app.router
        r.add_post("/api/access/oneshot", self.oneshot)
        r.add_get("/api/access/whoami", self.whoami)
        r.add_get("/api/access/keys", self.list_keys)
        r.add_get("/api/audit", self.audit)

    async def oneshot(self, request):
        p: Principal = request[PRINCIPAL]
        try:
            tok = self.tokens.issue(p, request.remote)
        except OverflowError:
            raise _err(503, "busy", "too many unused WebSocket tokens; try again in a few seconds") from None
        return web.json_response({"token": tok, "expires_in_s": ONESHOT_TTL_S,
                                  "websocket": f"/websocket?token={tok}", "role": p.role})

    async def whoami(self, request):
        p: Principal = request[PRINCIPAL]
        return web.json_response({"name": p.name, "role": p.role, "via": p.via,
                                  "roles": list(ROLES[:RANK.get(p.role, 0) + 1]) if p.role in ROLES else []})

    async def list_keys(self, request):
        return web.json_response({"keys": [public_key(k) for k in
                                           await store_calls.api_call(self.store, self.store.key_list)]})

    async def audit(self, request):
        limit = query_int(request, "limit", 100)
        return web.json_response({"audit": await store_calls.api_call(self.store, self.store.audit_list,
                                                                      min(limit, 10_000))})


def add_routes(router, ctx) -> None:
    """The access route component: ``/api/access/*`` and ``/api/audit`` of ``ctx.access``."""
    ctx.access.add_routes(ctx.app)


# ------------------------------------------------------------------------------------------------
# OpenAPI
# ------------------------------------------------------------------------------------------------
def openapi_paths() -> dict:
    from .http.spec import err as e, json_body as j, op as _op
    return {
        "/api/access/oneshot": {"post": _op("A one-shot WebSocket token (one connection within 10 s)", {
            "200": j("token", schema={"type": "object", "properties": {
                "token": {"type": "string"}, "expires_in_s": {"type": "number"}, "websocket": {"type": "string"},
                "role": {"type": "string"}}})}, tag="server")},
        "/api/access/whoami": {"get": _op("The name and role of the key used", {"200": j("who", schema={
            "type": "object", "properties": {"name": {"type": "string"}, "role": {"enum": list(ROLES)},
                                             "via": {"type": "string"}}})}, tag="server")},
        "/api/access/keys": {"get": _op("The API keys (names, roles, dates; never the keys)", {
            "200": j("keys")}, tag="server")},
        "/api/audit": {"get": _op("Audit trail of state-changing requests, newest first", {
            "200": j("audit records (time, who, role, remote, method, path, status, detail)"),
            "400": e("bad limit")}, tag="server",
            params=[{"name": "limit", "in": "query", "schema": {"type": "integer", "minimum": 1, "default": 100}}])},
        "/metrics": {"get": _op("Prometheus metrics (text exposition format 0.0.4)", {
            "200": {"description": "metrics", "content": {"text/plain": {}}}}, tag="server",
            description="Send X-Api-Key (viewer or higher) or 'Authorization: Bearer <server.metrics_token>'.")},
    }


def annotate_spec(doc: dict) -> dict:
    """Adds the access routes and every operation's role (``x-required-role`` and its description)."""
    doc["paths"].update(openapi_paths())
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            role = ROUTE_ROLES.get((method.upper(), path))
            if role is None:
                continue                          # the route test reports it
            op["x-required-role"] = "any" if (method.upper(), path) in ANY_ROLE else role
            text = f"Role: {role_label(role, method.upper(), path)}."
            op["description"] = text + (" " + op["description"] if op.get("description") else "")
            if role != OPEN:
                op["responses"].setdefault("401", {"description": "no key, or a wrong or revoked one "
                                                                  "(WWW-Authenticate)"})
                op["responses"].setdefault("403", {"description": "the key's role is too low (the error names "
                                                                  "the role needed)"})
                op["responses"].setdefault("429", {"description": "too many failed authentications from this "
                                                                  "address; wait (backoff)"})
    doc["info"]["description"] += (" Roles: viewer < operator < admin (see each operation's x-required-role); "
                                   "the emergency stop is open to every authenticated role. WebSocket: "
                                   "POST /api/access/oneshot, then /websocket?token=...")
    if "/websocket" in doc["paths"]:
        ws = doc["paths"]["/websocket"]["get"]
        ws["parameters"] = [{"name": "token", "in": "query", "schema": {"type": "string"},
                             "description": "a one-shot token from POST /api/access/oneshot (one connection, "
                                            "10 s)"},
                            {"name": "api_key", "in": "query", "schema": {"type": "string"},
                             "description": "refused unless server.allow_key_in_url is true (use token)"}]
    return doc


# ------------------------------------------------------------------------------------------------
# TLS
# ------------------------------------------------------------------------------------------------
def server_ssl_context(settings):
    """An ``ssl.SSLContext`` for server.tls_cert/tls_key (TLS 1.2 or newer), or None without them.
    Raises ConfigError naming the file when the certificate or key cannot be used."""
    srv = settings.server
    cert, key = getattr(srv, "tls_cert", None), getattr(srv, "tls_key", None)
    if cert is None:
        return None
    import ssl
    from ..config import ConfigError
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        ctx.load_cert_chain(str(cert), str(key))
    except (ssl.SSLError, OSError) as e:
        raise ConfigError(f"{settings.source}: server.tls_cert {cert} / server.tls_key {key}: cannot use them: "
                          f"{e}; give a PEM certificate and its matching unencrypted PEM private key") from None
    return ctx


LOOPBACK = ("127.0.0.1", "localhost", "::1")


def plaintext_warning(host: str, tls: bool) -> str | None:
    """The start-up warning for listening beyond loopback without TLS (None when there is nothing to say)."""
    if tls or host in LOOPBACK:
        return None
    return (f"NO TLS: listening on {host} without encryption: API keys, one-shot tokens and everything on the "
            f"WebSocket cross the network in clear text; set server.tls_cert and server.tls_key (PEM files) to "
            f"serve HTTPS/WSS, or bind server.host to 127.0.0.1 behind a TLS reverse proxy")
