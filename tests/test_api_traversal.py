"""Path traversal against the real server, with raw bytes on a socket.

aiohttp's (and every browser's) client normalises ``..`` out of a URL before it sends it, so a test
through a client never shows the server an attack. Here each request line goes out exactly as written:
``/../``, ``%2e%2e/``, ``..%2f``, double encoding, backslashes, overlong UTF-8, under ``/``, ``/static/``
and ``/api/files/``. The served web folder is a copy of the dashboard with symlinks in it that point
out of it, and a secret file sits beside it; no byte of the secret may come back, whatever the answer."""
from __future__ import annotations

import asyncio
import logging
import secrets
import shutil

import pytest
from aiohttp.test_utils import TestServer

from helixhost.api import API_KEY_APP, WEB_DIR, Engine, make_app
from helixhost.logs import RingBufferHandler
from helixhost.store import JobStore
from test_api import KEY, MACHINE, box_stl, make_settings

pytestmark = pytest.mark.timeout(120)

DOT_DOT_SLASH = ["../", "%2e%2e/", "..%2f", "%2e%2e%2f", "%2E%2E%2F", ".%2e/", "%2e./", "%252e%252e%252f",
                 "..%252f", "..\\", "..%5c", "%2e%2e%5c", "%252e%252e%255c", "%c0%ae%c0%ae/", "..%c0%af",
                 "....//", "..;/"]
TARGETS = ["secret.txt", "outside/secret.txt", "outside%2fsecret.txt", "etc/passwd"]
PREFIXES = ["/", "/static/", "/api/files/"]


class Site:
    def __init__(self, tmp_path):
        self.tmp = tmp_path
        self.secret = ("SECRET-" + secrets.token_hex(16)).encode()
        out = tmp_path / "outside"
        out.mkdir()
        for p in (tmp_path / "secret.txt", out / "secret.txt", out / "secret.js"):
            p.write_bytes(self.secret + b"\n")
        web = tmp_path / "web"
        shutil.copytree(WEB_DIR, web)
        (web / "leak.txt").symlink_to(out / "secret.txt")            # a file symlink out of the folder
        (web / "leak.js").symlink_to("../outside/secret.js")         # relative, matching the static pattern
        (web / "out").symlink_to(out, target_is_directory=True)      # a folder symlink out of it
        (web / "alias.js").symlink_to("app.js")                      # inside the folder: fine to serve
        self.web = web
        self.data = tmp_path / "data"
        self.data.mkdir()


@pytest.fixture
async def site(tmp_path):
    s = Site(tmp_path)
    settings = make_settings(s.data)
    store = JobStore(s.data / "helixhost.db", files_dir=s.data / "files")
    ring = RingBufferHandler(100)
    logging.getLogger("helixhost").addHandler(ring)
    engine = Engine(settings, store, MACHINE)
    app = make_app(settings, store, KEY, machine=MACHINE, engine=engine, ring=ring, web_dir=s.web)
    srv = TestServer(app, host="127.0.0.1", port=0)
    await srv.start_server()
    await engine.start()
    s.port, s.store = srv.port, store
    yield s
    await app[API_KEY_APP].engine.close()
    await srv.close()
    store.close()
    logging.getLogger("helixhost").removeHandler(ring)


async def raw(port: int, target: str, method: str = "GET", key: str | None = KEY) -> tuple[int, bytes]:
    """Send one request line exactly as given (no client-side normalisation); (status, whole response)."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        head = f"{method} {target} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n"
        if key:
            head += f"X-Api-Key: {key}\r\n"
        writer.write(head.encode("latin-1") + b"\r\n")
        await writer.drain()
        data = await asyncio.wait_for(reader.read(), 10)
    finally:
        writer.close()
    line = data.split(b"\r\n", 1)[0]
    assert line.startswith(b"HTTP/1."), (target, data[:200])
    return int(line.split()[1]), data


def attacks():
    for prefix in PREFIXES:
        for dd in DOT_DOT_SLASH:
            for depth in (1, 2, 3, 8):
                for t in TARGETS:
                    yield prefix + dd * depth + t


async def test_the_raw_client_reaches_real_files(site):
    """The control: the same raw requests do fetch what is in the folder (so a 404 below is a refusal),
    and a symlink that stays inside the folder is served."""
    app_js = (site.web / "app.js").read_bytes()
    for target in ("/app.js", "/static/app.js", "/alias.js", "/static/alias.js", "/static/./app.js"):
        st, body = await raw(site.port, target)
        assert st == 200 and body.endswith(app_js), target
    st, body = await raw(site.port, "/api/files")
    assert st == 200 and b'"files"' in body
    # the server process can read the secret (same user): refusing it is the server's decision
    assert (site.tmp / "outside" / "secret.txt").read_bytes().startswith(site.secret)


async def test_symlinks_out_of_the_served_folder_are_refused(site):
    for target in ("/leak.txt", "/leak.js", "/static/leak.txt", "/static/leak.js", "/static/out/secret.txt",
                   "/static/out/secret.js", "/static/out%2fsecret.js", "/static/leak.js?x=1"):
        st, body = await raw(site.port, target, key=None)
        assert st == 404, (target, st, body[:300])
        assert site.secret not in body, target
        assert b"not_found" in body and b"no dashboard file" in body, (target, body[-300:])


async def test_no_traversal_leaks_a_byte(site):
    statuses: dict[int, int] = {}
    n = 0
    for target in attacks():
        for method, key in (("GET", KEY), ("GET", None), ("HEAD", KEY), ("DELETE", KEY)):
            st, body = await raw(site.port, target, method, key)
            n += 1
            statuses[st] = statuses.get(st, 0) + 1
            assert site.secret not in body, (method, target, body[:400])
            assert b"root:x:0:0" not in body, (method, target)
            # refused: not found, a bad request, or (API paths without a key) unauthorized; never served
            allowed = {400, 404} if key or not target.startswith("/api/") else {400, 401, 404}
            if method == "DELETE" and not target.startswith("/api/"):
                allowed = allowed | {405}         # the dashboard's files have no DELETE
            assert st in allowed, (method, target, st, body[:400])
    print(f"\n{n} traversal requests, answers by status: {dict(sorted(statuses.items()))}")
    assert n > 2000 and statuses.get(404, 0) > n // 2, statuses
    # and nothing outside was touched (DELETE /api/files/<traversal> must not reach the file system)
    for p in (site.tmp / "secret.txt", site.tmp / "outside" / "secret.txt"):
        assert p.read_bytes() == site.secret + b"\n"
    assert (site.data / "helixhost.db").is_file()


async def test_an_upload_named_with_a_traversal_stays_in_the_files_folder(site):
    import aiohttp
    stl = box_stl()
    async with aiohttp.ClientSession(f"http://127.0.0.1:{site.port}", headers={"X-Api-Key": KEY}) as s:
        for name in ("../secret.txt.stl", "..\\..\\secret.stl", "%2e%2e%2fsecret.stl", "/etc/passwd.stl",
                     "outside/../../secret.stl"):
            form = aiohttp.FormData()
            form.add_field("file", stl, filename=name, content_type="application/octet-stream")
            async with s.post("/api/files", data=form) as r:
                body = await r.json()
                assert r.status == 201, (name, body)
            stored = body["file"]["name"]
            assert "/" not in stored and "\\" not in stored and not stored.startswith("."), (name, stored)
            assert (site.data / "files" / stored).read_bytes() == stl
    for p in (site.tmp / "secret.txt", site.tmp / "outside" / "secret.txt"):
        assert p.read_bytes() == site.secret + b"\n"
    assert not list(site.tmp.glob("*.stl")) and not list((site.tmp / "outside").glob("*.stl"))


async def test_an_index_html_symlinked_out_of_the_folder_is_not_served(site):
    (site.web / "index.html").unlink()
    (site.web / "index.html").symlink_to(site.tmp / "outside" / "secret.txt")
    for target in ("/", "/index.html", "/static/index.html"):
        st, body = await raw(site.port, target, key=None)
        assert site.secret not in body, (target, st)
        assert st in (200, 404), (target, st)
        if st == 200:                            # "/": the placeholder page, not the file
            assert target == "/" and b"are not installed" in body, body[-400:]
