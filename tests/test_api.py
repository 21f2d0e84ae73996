"""HTTP + WebSocket API: auth, uploads, jobs, races, OpenAPI; fast ones on aiohttp's test server,
the daemon itself as a real ``helixhost serve`` subprocess."""
from __future__ import annotations

import asyncio
import json
import logging
import os
import re
import select
import signal
import subprocess
import sys
import time

import aiohttp
import pytest
import trimesh
from aiohttp.test_utils import TestServer

from conftest import PYTHON, free_port
from helixhost.api import API_KEY_APP, Engine, make_app, route_table
from helixhost.logs import RingBufferHandler
from helixhost.machine import Machine
from helixhost.openapi import spec
from helixhost.settings import Settings
from helixhost.store import JobStore

KEY = "test-key-0123456789"
MACHINE = Machine.load("helix-mini")


def box_stl(size=10.0) -> bytes:
    return trimesh.creation.box(extents=(size, size, size)).export(file_type="stl")


TRUNCATED_STL = b"\0" * 80 + (1000).to_bytes(4, "little") + b"\1" * 100


class SlowStartController:
    """Stand-in for the print engine (the API's arbitration is under test, not the print loop): its
    start_job takes a moment and moves the job to printing like the real engine does."""

    def __init__(self, settings, store, machine):
        self.store, self.job_id, self.state, self.starts = store, None, "idle", 0

    async def start(self):
        pass

    async def close(self):
        pass

    async def start_job(self, job_id):
        self.starts += 1
        await asyncio.sleep(0.3)
        self.store.set_state(job_id, "printing")
        self.job_id, self.state = job_id, "printing"

    async def pause(self):
        await asyncio.sleep(0.2)
        self.store.set_state(self.job_id, "paused")
        self.state = "paused"

    async def resume(self):
        self.store.set_state(self.job_id, "printing")
        self.state = "printing"

    async def abort(self):
        self.store.set_state(self.job_id, "aborted", "aborted by the operator")
        self.state = "idle"

    async def emergency_stop(self):
        self.state = "estop"

    def status(self):
        return {"state": self.state, "job_id": self.job_id, "progress": 0.0, "link": {"connected": True},
                "drive": {"connected": True}}

    def subscribe(self):
        return asyncio.Queue()

    def unsubscribe(self, q):
        pass

    def live_png(self, kind, marker=True):
        return b""


def make_settings(tmp_path, **server):
    srv = {"data_dir": str(tmp_path), "api_key": KEY, "upload_limit_mb": 0.25, "status_hz": 5,
           "control_timeout_s": 10, **server}
    # nothing listens on these ports: the real print engine cannot connect
    return Settings.from_dict({"server": srv, "inkjet": {"url": f"socket://127.0.0.1:{free_port()}"},
                               "drive": {"url": f"tcp://127.0.0.1:{free_port()}"}}, source="<test>")


class Harness:
    def __init__(self, server, store, api):
        self.server, self.store, self.api = server, store, api
        self.url = str(server.make_url("/")).rstrip("/")

    def session(self, key=KEY):
        return aiohttp.ClientSession(self.url, headers={"X-Api-Key": key} if key else {})


async def _harness(tmp_path, factory=None, **server):
    settings = make_settings(tmp_path, **server)
    store = JobStore(tmp_path / "helixhost.db")
    ring = RingBufferHandler(500)
    logging.getLogger("helixhost").addHandler(ring)
    logging.getLogger("helixhost").setLevel(logging.INFO)
    engine = Engine(settings, store, MACHINE, factory=factory)
    app = make_app(settings, store, KEY, machine=MACHINE, engine=engine, ring=ring)
    srv = TestServer(app, host="127.0.0.1", port=0)
    await srv.start_server()
    await engine.start()
    return Harness(srv, store, app[API_KEY_APP]), ring


@pytest.fixture
async def h(tmp_path):
    """API with the real print engine (if it exists) that cannot reach the machine."""
    hh, ring = await _harness(tmp_path)
    yield hh
    await hh.api.engine.close()
    await hh.server.close()
    hh.store.close()
    logging.getLogger("helixhost").removeHandler(ring)


@pytest.fixture
async def hs(tmp_path):
    """API with the stand-in engine that starts jobs."""
    hh, ring = await _harness(tmp_path, factory=SlowStartController)
    yield hh
    await hh.api.engine.close()
    await hh.server.close()
    hh.store.close()
    logging.getLogger("helixhost").removeHandler(ring)


async def upload(s, name, data, **fields):
    form = aiohttp.FormData()
    for k, v in fields.items():
        form.add_field(k, v)
    form.add_field("file", data, filename=name, content_type="application/octet-stream")
    async with s.post("/api/files", data=form) as r:
        return r.status, await r.json()


# -- auth ----------------------------------------------------------------------------------------
async def test_missing_and_wrong_key(h):
    async with h.session(None) as s:
        async with s.get("/api/version") as r:
            assert r.status == 200 and (await r.json())["server"] == "helixhost"
        for method, path in [("GET", "/api/printer"), ("GET", "/api/jobs"), ("POST", "/api/jobs"),
                             ("GET", "/api/openapi.json"), ("POST", "/api/printer/emergency_stop")]:
            async with s.request(method, path) as r:
                body = await r.json()
                assert r.status == 401, path
                assert body["error"]["code"] == "unauthorized" and "X-Api-Key" in body["error"]["message"]
    async with h.session("wrong-key-wrong-key") as s:
        async with s.get("/api/jobs") as r:
            assert r.status == 401 and (await r.json())["error"]["code"] == "unauthorized"
            assert r.headers["WWW-Authenticate"] == 'ApiKey realm="helixhost", header="X-Api-Key"'
        async with s.get("/api/version") as r:
            assert r.status == 200
    async with h.session() as s:
        async with s.get("/api/jobs") as r:
            assert r.status == 200 and (await r.json()) == {"jobs": []}


async def test_dashboard_open_without_key(h):
    async with h.session(None) as s:
        async with s.get("/") as r:
            assert r.status == 200 and "text/html" in r.headers["Content-Type"]
            assert "helixhost" in await r.text()
        # (aiohttp's client removes '..' before sending: the real attacks go out as raw bytes in
        # tests/test_api_traversal.py)
        async with s.get("/static/../../../etc/passwd") as r:
            assert r.status == 404
        async with s.get("/static/%2e%2e/%2e%2e/settings.py") as r:
            assert r.status == 404


async def test_websocket_key_in_query_and_status_stream(h):
    async with aiohttp.ClientSession() as s:
        with pytest.raises(aiohttp.WSServerHandshakeError) as ei:
            await s.ws_connect(h.url + "/websocket")
        assert ei.value.status == 401
        with pytest.raises(aiohttp.WSServerHandshakeError) as ei:
            await s.ws_connect(h.url + "/websocket?api_key=nope-nope-nope")
        assert ei.value.status == 403
        async with s.post(h.url + "/api/access/oneshot", headers={"X-Api-Key": KEY}) as r:
            token = (await r.json())["token"]
        async with s.ws_connect(h.url + f"/websocket?token={token}") as ws:
            hello = await ws.receive_json(timeout=5)
            assert hello["type"] == "hello"
            first = await ws.receive_json(timeout=5)
            assert first["type"] == "status" and "engine" in first and "state" in first
            async with s.post(h.url + "/api/jobs", json={"file": "builtin:propeller"},
                              headers={"X-Api-Key": KEY}) as r:
                assert r.status == 201
            kinds, t0 = [], time.monotonic()
            while time.monotonic() - t0 < 3.0:
                msg = await ws.receive_json(timeout=5)
                kinds.append(msg)
            statuses = [m for m in kinds if m["type"] == "status"]
            assert len(statuses) >= 3                      # configured 5 Hz: well above 1 per second
            jobs = [m for m in kinds if m["type"] == "job"]
            assert jobs and jobs[0]["event"] == "created" and jobs[0]["job"]["file"] == "builtin:propeller"
            logs = [m for m in kinds if m["type"] == "log"]
            assert any("queued" in m["line"] for m in logs)
            await ws.send_json({"op": "ping"})
            for _ in range(50):
                msg = await ws.receive_json(timeout=5)
                if msg["type"] == "pong":
                    break
            else:
                pytest.fail("no pong")
        async with s.ws_connect(h.url + "/websocket", headers={"X-Api-Key": KEY}) as ws:
            assert (await ws.receive_json(timeout=5))["type"] == "hello"


# -- files -----------------------------------------------------------------------------------------
async def test_upload_good_and_bad(h, tmp_path):
    async with h.session() as s:
        st, body = await upload(s, "cube.stl", box_stl())
        assert st == 201 and body["file"]["name"] == "cube.stl" and body["validated"]
        st, body = await upload(s, "cube.stl", box_stl(12))
        assert st == 201 and body["file"]["name"] == "cube_1.stl"           # never overwritten
        st, body = await upload(s, "broken.stl", TRUNCATED_STL)
        assert st == 422 and body["error"]["code"] == "invalid_model"
        assert "truncated" in body["error"]["message"] and "broken.stl" in body["error"]["message"]
        assert ".upload-" not in body["error"]["message"]
        st, body = await upload(s, "huge.stl", box_stl(500))
        assert st == 422 and "does not fit" in body["error"]["message"]
        async with s.get("/api/files") as r:
            names = {f["name"] for f in (await r.json())["files"]}
        assert names == {"cube.stl", "cube_1.stl"}
    assert sorted(p.name for p in (tmp_path / "files").iterdir()) == ["cube.stl", "cube_1.stl"]


async def test_upload_shared_models(h, shared_models):
    async with h.session() as s:
        st, body = await upload(s, "20mm-xyz-cube.stl", (shared_models / "20mm-xyz-cube.stl").read_bytes())
        assert st == 201
        st, body = await upload(s, "soup.stl", (shared_models / "soup.stl").read_bytes())
        assert st == 422 and "soup" in body["error"]["message"]
        st, body = await upload(s, "empty.stl", (shared_models / "empty.stl").read_bytes())
        assert st == 422 and "no triangles" in body["error"]["message"]


async def test_upload_limit_413(h):
    async with h.session() as s:
        st, body = await upload(s, "big.stl", b"\0" * (400 * 1024))
        assert st == 413 and body["error"]["code"] == "payload_too_large"
        assert "0.25 MB" in body["error"]["message"] and "upload_limit_mb" in body["error"]["message"]
        async with s.get("/api/version") as r:                   # the daemon is fine afterwards
            assert r.status == 200


async def test_upload_path_escape(h, tmp_path):
    async with h.session() as s:
        st, body = await upload(s, "../../etc/passwd", b"root:x:0:0")
        assert st == 400 and body["error"]["code"] == "invalid_name"
        st, body = await upload(s, "../../../../tmp/evil.stl", box_stl())
        assert st == 201 and body["file"]["name"] == "evil.stl"
    assert (tmp_path / "files" / "evil.stl").is_file()
    assert not (tmp_path.parent / "evil.stl").exists()


async def test_upload_not_multipart(h):
    async with h.session() as s:
        async with s.post("/api/files", data=b"abc") as r:
            assert r.status == 400 and "multipart" in (await r.json())["error"]["message"]
        form = aiohttp.FormData()
        form.add_field("other", "x")
        async with s.post("/api/files", data=form) as r:
            assert r.status == 400 and "'file'" in (await r.json())["error"]["message"]


# -- jobs ------------------------------------------------------------------------------------------
async def test_jobs_crud(h):
    async with h.session() as s:
        await upload(s, "cube.stl", box_stl())
        async with s.post("/api/jobs", json={"file": "cube.stl", "name": "first"}) as r:
            assert r.status == 201
            job = (await r.json())["job"]
        assert job["state"] == "queued" and job["name"] == "first" and job["options"]["units"] == "mm"
        async with s.post("/api/jobs", json={"file": "nope.stl"}) as r:
            assert r.status == 404 and "upload it first" in (await r.json())["error"]["message"]
        async with s.post("/api/jobs", json={"file": "cube.stl", "units": "parsecs"}) as r:
            assert r.status == 422
        async with s.post("/api/jobs", data=b"{not json", headers={"Content-Type": "application/json"}) as r:
            assert r.status == 400 and "JSON" in (await r.json())["error"]["message"]
        async with s.get("/api/jobs") as r:
            assert [j["id"] for j in (await r.json())["jobs"]] == [job["id"]]
        async with s.get("/api/jobs?state=completed") as r:
            assert (await r.json())["jobs"] == []
        async with s.get("/api/jobs?state=bogus") as r:
            assert r.status == 400
        async with s.get(f"/api/jobs/{job['id']}") as r:
            assert (await r.json())["job"]["file"] == "cube.stl"
        async with s.get("/api/jobs/xyz") as r:
            assert r.status == 404
        async with s.post(f"/api/jobs/{job['id']}/pause") as r:
            assert r.status == 409 and "queued" in (await r.json())["error"]["message"]
        async with s.post(f"/api/jobs/{job['id']}/abort") as r:          # queued: cancel
            assert r.status == 200 and (await r.json())["job"]["state"] == "aborted"
        async with s.post(f"/api/jobs/{job['id']}/abort") as r:
            assert r.status == 409 and "final" in (await r.json())["error"]["message"]
        async with s.post(f"/api/jobs/{job['id']}/start") as r:
            assert r.status == 409 and "new job" in (await r.json())["error"]["message"]
        async with s.get("/api/history") as r:
            hist = await r.json()
            assert [j["id"] for j in hist["jobs"]] == [job["id"]] and hist["events"]
        async with s.delete(f"/api/jobs/{job['id']}") as r:
            assert r.status == 200
        async with s.get(f"/api/jobs/{job['id']}") as r:
            assert r.status == 404


async def test_preview_png_cached(h):
    async with h.session() as s:
        await upload(s, "cube.stl", box_stl(20))
        async with s.post("/api/jobs", json={"file": "cube.stl"}) as r:
            jid = (await r.json())["job"]["id"]
        async with s.get(f"/api/jobs/{jid}/preview.png") as r:
            assert r.status == 200 and r.headers["Content-Type"] == "image/png"
            data = await r.read()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        assert list((h.store.path.parent / "cache").glob(f"preview-{jid}-*.png"))
        async with s.get(f"/api/jobs/{jid}/preview.png") as r:
            assert await r.read() == data
        async with s.get("/api/jobs/999/preview.png") as r:
            assert r.status == 404


async def test_logs(h):
    logging.getLogger("helixhost.test").info("marker line 12345")
    async with h.session() as s:
        async with s.get("/api/logs?lines=5") as r:
            assert 1 <= len((await r.json())["lines"]) <= 5
        async with s.get("/api/logs?lines=200") as r:          # the engine may log after the marker (it retries)
            lines = (await r.json())["lines"]
        assert any("marker line 12345" in x["line"] for x in lines)
        async with s.get("/api/logs?lines=-3") as r:
            assert r.status == 400


async def test_engine_cannot_reach_machine(h):
    """The real print engine with nothing listening: start fails fast with an actionable 503/409."""
    async with h.session() as s:
        async with s.get("/api/printer") as r:
            st = await r.json()
        assert st["engine"]["error"]
        async with s.post("/api/jobs", json={"file": "builtin:propeller"}) as r:
            jid = (await r.json())["job"]["id"]
        t0 = time.monotonic()
        async with s.post(f"/api/jobs/{jid}/start") as r:
            body = await r.json()
            assert r.status in (503, 409), body
        assert time.monotonic() - t0 < 9                     # answered, not left hanging to the timeout
        msg = body["error"]["message"]
        assert re.search(r"connect|reach|unavailable", msg) and ("url" in msg or "printer" in msg)
        async with s.get(f"/api/jobs/{jid}") as r:
            job = (await r.json())["job"]
        assert job["owner"] is None                             # the claim was released: it can be retried


# -- races -----------------------------------------------------------------------------------------
async def test_two_clients_racing_to_start(hs):
    async with hs.session() as a, hs.session() as b:
        async with a.post("/api/jobs", json={"file": "builtin:propeller"}) as r:
            jid = (await r.json())["job"]["id"]

        async def start(s):
            async with s.post(f"/api/jobs/{jid}/start") as r:
                return r.status, await r.json()
        res = await asyncio.gather(start(a), start(b))
        codes = sorted(c for c, _ in res)
        assert codes[0] in (200, 202) and codes[1] == 409, res
        loser = [b for c, b in res if c == 409][0]
        assert "already being started" in loser["error"]["message"] or "printing" in loser["error"]["message"]
        assert hs.api.engine.controller.starts == 1
        async with a.get(f"/api/jobs/{jid}") as r:
            assert (await r.json())["job"]["state"] == "printing"
        # a second job cannot start while this one prints
        async with a.post("/api/jobs", json={"file": "builtin:propeller"}) as r:
            jid2 = (await r.json())["job"]["id"]
        async with b.post(f"/api/jobs/{jid2}/start") as r:
            assert r.status == 409 and f"job {jid}" in (await r.json())["error"]["message"]
        # racing pauses: one pauses, the other is told it is already paused
        res = await asyncio.gather(*(s.post(f"/api/jobs/{jid}/pause") for s in (a, b)))
        codes = sorted(r.status for r in res)
        msgs = [await r.json() for r in res]
        for r in res:
            r.release()
        assert codes == [200, 409], msgs
        assert any("already paused" in m.get("error", {}).get("message", "") for m in msgs)
        async with a.post(f"/api/jobs/{jid}/resume") as r:
            assert r.status == 200
        async with a.delete(f"/api/jobs/{jid}") as r:
            assert r.status == 409
        async with b.post(f"/api/jobs/{jid}/abort") as r:
            assert r.status == 200 and (await r.json())["job"]["state"] == "aborted"
        async with b.post(f"/api/jobs/{jid2}/start") as r:      # now the next one may
            assert r.status in (200, 202)


# -- OpenAPI ---------------------------------------------------------------------------------------
async def test_openapi_matches_routes(h):
    async with h.session() as s:
        async with s.get("/api/openapi.json") as r:
            doc = await r.json()
    assert doc["openapi"].startswith("3.1")
    described = {(p, m.upper()) for p, ops in doc["paths"].items() for m in ops}
    registered = route_table(h.server.app)
    assert registered == described, (registered - described, described - registered)
    assert doc == json.loads(json.dumps(spec()))
    for p, ops in doc["paths"].items():
        for m, op in ops.items():
            assert op["responses"] and op["summary"], (p, m)


# -- the real daemon -------------------------------------------------------------------------------
def start_daemon(procs, tmp_path, cfg: dict | None = None, extra=()):
    cfg = cfg or {}
    cfg.setdefault("server", {}).setdefault("log_file", "daemon.log")
    cfg.setdefault("inkjet", {"url": f"socket://127.0.0.1:{free_port()}"})
    cfg.setdefault("drive", {"url": f"tcp://127.0.0.1:{free_port()}"})
    path = tmp_path / "settings.yaml"
    import yaml
    path.write_text(yaml.safe_dump(cfg))
    data = tmp_path / "data"
    p = procs.start([PYTHON, "-m", "helixhost.cli", "serve", "--config", str(path), "--port", "0",
                     "--data-dir", str(data), *extra], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                    env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline, out = time.monotonic() + 30, []
    while time.monotonic() < deadline:
        r, _, _ = select.select([p.stdout], [], [], 0.5)
        if r:
            line = p.stdout.readline().decode()
            if not line:
                break
            out.append(line)
            m = re.match(r"helixhost: listening on https?://127\.0\.0\.1:(\d+)", line)
            if m:
                return p, int(m.group(1)), data, out
        elif p.poll() is not None:
            break
    raise AssertionError("daemon did not start:\n" + "".join(out))


def test_real_daemon(procs, tmp_path):
    p, port, data, out = start_daemon(procs, tmp_path)
    key = (data / "api_key").read_text().strip()
    assert oct((data / "api_key").stat().st_mode & 0o777) == "0o600"
    assert any(key in line for line in out)                        # printed once to the log
    base = f"http://127.0.0.1:{port}"

    async def go():
        async with aiohttp.ClientSession() as s:
            async with s.get(base + "/api/version") as r:
                assert r.status == 200
                sched = (await r.json())["scheduling"]
                assert sched["asked"] == "auto" and sched["policy"].startswith("SCHED_"), sched
            async with s.get(base + "/api/printer") as r:
                assert r.status == 401
            async with s.get(base + "/api/printer", headers={"X-Api-Key": key + "x"}) as r:
                assert r.status == 401 and "WWW-Authenticate" in r.headers
            hdr = {"X-Api-Key": key}
            async with s.get(base + "/api/printer", headers=hdr) as r:
                st = await r.json()
                assert r.status == 200 and st["machine"] == "helix-mini"
            async with s.post(base + "/api/jobs", json={"file": "builtin:propeller"}, headers=hdr) as r:
                jid = (await r.json())["job"]["id"]
            async with s.post(base + f"/api/jobs/{jid}/start", headers=hdr) as r:
                body = await r.json()
                assert r.status in (503, 409) and body["error"]["message"]
            async with s.post(base + "/api/access/oneshot", headers=hdr) as r:
                token = (await r.json())["token"]
            async with s.ws_connect(base + f"/websocket?token={token}") as ws:
                assert (await ws.receive_json(timeout=5))["type"] == "hello"
    asyncio.run(go())
    p.send_signal(signal.SIGTERM)
    rest = p.communicate(timeout=30)[0].decode()
    assert p.returncode == 0, rest
    assert "stopped" in rest
    log_text = (data / "daemon.log").read_text()
    assert "listening on" in log_text
    assert "scheduling of the event loop thread: SCHED_" in log_text      # it says what it got (issue 20)
    # restart on the same data: same key, the job is still there
    p2, port2, _, out2 = start_daemon(procs, tmp_path)
    assert not any("generated a new API key" in line for line in out2)

    async def again():
        async with aiohttp.ClientSession(headers={"X-Api-Key": key}) as s:
            async with s.get(f"http://127.0.0.1:{port2}/api/jobs") as r:
                assert [j["file"] for j in (await r.json())["jobs"]] == ["builtin:propeller"]
    asyncio.run(again())


def test_daemon_config_error_exit_2(tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("server:\n  prot: 80\n")
    r = subprocess.run([PYTHON, "-m", "helixhost.cli", "serve", "--config", str(cfg)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2
    assert str(cfg) in r.stderr and "'prot'" in r.stderr


def test_daemon_port_in_use(procs, tmp_path):
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run([PYTHON, "-m", "helixhost.cli", "serve", "--port", str(port), "--data-dir",
                            str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "cannot listen" in r.stderr and "--port" in r.stderr
