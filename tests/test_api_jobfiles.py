"""Issue 24, items 4 and 5, over raw HTTP (urllib, not the API's own client code):

* a job file sent over the API names its parts only inside the daemon's files directory: an absolute path,
  ``..`` or a symlink out is refused (422 ``part_outside_files``), and no answer shows a path outside it;
* a missing, wrong or revoked key gets 401 with ``WWW-Authenticate``; a key whose role is too low gets 403
  naming the role.
"""
from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import urllib.error
import urllib.request
import uuid

import pytest
import trimesh

from test_api import KEY, _harness

PYTHON = sys.executable


def http(url: str, method: str = "GET", body: bytes | None = None, headers: dict | None = None):
    """(status, headers, JSON body) of one raw HTTP request."""
    req = urllib.request.Request(url, data=body, method=method, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, dict(r.headers), json.loads(r.read() or b"{}")
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), json.loads(e.read() or b"{}")


def multipart(name: str, data: bytes) -> tuple[bytes, str]:
    b = uuid.uuid4().hex
    body = (f"--{b}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"{name}\"\r\n"
            f"Content-Type: application/octet-stream\r\n\r\n").encode() + data + f"\r\n--{b}--\r\n".encode()
    return body, f"multipart/form-data; boundary={b}"


def stl() -> bytes:
    return trimesh.creation.box((10.0, 10.0, 10.0)).export(file_type="stl")


@pytest.fixture
async def hj(tmp_path):
    hh, ring = await _harness(tmp_path / "daemon")
    yield hh
    await hh.api.engine.close()
    await hh.server.close()
    hh.store.close()
    import logging
    logging.getLogger("helixhost").removeHandler(ring)


async def upload(h, name: str, data: bytes, key=KEY):
    body, ctype = multipart(name, data)
    return await asyncio.to_thread(http, h.url + "/api/files", "POST", body, {"X-Api-Key": key, "Content-Type": ctype})


async def test_a_job_file_names_its_parts_inside_the_files_directory_only(hj, tmp_path):
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (outside / "part.stl").write_bytes(stl())
    files_dir = hj.store.files_dir
    os.symlink(outside / "part.stl", files_dir / "link.stl")       # a symlink out, put there by hand
    st, _, body = await upload(hj, "part.stl", stl())
    assert st == 201, body
    st, _, body = await upload(hj, "good.yaml", b"name: good\nparts:\n  - file: part.stl\n")
    assert st == 201 and body["report"]["parts"] == 1, body           # a part uploaded before: accepted
    bad = {"absolute.yaml": f"parts:\n  - file: {outside / 'part.stl'}\n",
           "dotdot.yaml": "parts:\n  - file: ../../elsewhere/part.stl\n",
           "symlink.yaml": "parts:\n  - file: part.stl\n  - file: link.stl\n"}
    for name, text in bad.items():
        st, _, body = await upload(hj, name, text.encode())
        err = body["error"]
        assert st == 422 and err["code"] == "part_outside_files", (name, st, body)
        assert str(tmp_path) not in err["message"] and os.getcwd() not in err["message"], err
        assert name in err["message"] and "parts[" in err["message"] and "upload" in err["message"], err
    assert bad.keys().isdisjoint(f["name"] for f in hj.store.list_files())      # none was stored
    st, _, body = await upload(hj, "missing.yaml", b"parts:\n  - file: nothere.stl\n")
    assert st == 422 and "nothere.stl" in body["error"]["message"] and "upload it first" in body["error"]["message"]
    assert str(files_dir) not in body["error"]["message"] and os.getcwd() not in body["error"]["message"], body
    # a job file that reached the store some other way is refused when it is queued
    name = hj.store.add_file("sneaky.yaml", f"parts:\n  - file: {outside / 'part.stl'}\n".encode())
    st, _, body = await asyncio.to_thread(http, hj.url + "/api/jobs", "POST", json.dumps({"file": name}).encode(),
                                          {"X-Api-Key": KEY, "Content-Type": "application/json"})
    assert st == 422 and body["error"]["code"] == "part_outside_files" and str(tmp_path) not in json.dumps(body)
    assert hj.store.list_jobs() == []
    st, _, body = await asyncio.to_thread(http, hj.url + "/api/jobs", "POST", json.dumps({"file": "good.yaml"}).encode(),
                                          {"X-Api-Key": KEY, "Content-Type": "application/json"})
    assert st == 201, body


async def test_status_codes_for_keys_and_roles(hj):
    r = subprocess.run([PYTHON, "-m", "helixhost.cli", "keys", "--data-dir", str(hj.store.path.parent),
                        "add", "night-viewer", "--role", "viewer"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    viewer = r.stdout.strip().splitlines()[-1]                       # the new key, printed once
    url = hj.url + "/api/jobs"
    for headers in ({}, {"X-Api-Key": "not-a-key-at-all-x"}):
        st, hdr, body = await asyncio.to_thread(http, url, "GET", None, headers)
        assert st == 401 and hdr["WWW-Authenticate"].startswith("ApiKey realm=") and \
            body["error"]["code"] == "unauthorized", (headers, st, hdr, body)
    st, _, body = await asyncio.to_thread(http, url, "GET", None, {"X-Api-Key": viewer})
    assert st == 200, body
    st, hdr, body = await asyncio.to_thread(http, url, "POST", b'{"file": "builtin:propeller"}',
                                            {"X-Api-Key": viewer, "Content-Type": "application/json"})
    assert st == 403 and "WWW-Authenticate" not in hdr and body["error"]["code"] == "role_required"
    assert body["required_role"] == "operator" and "needs the operator" in body["error"]["message"], body
    r = subprocess.run([PYTHON, "-m", "helixhost.cli", "keys", "--data-dir", str(hj.store.path.parent),
                        "revoke", "night-viewer"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    st, hdr, body = await asyncio.to_thread(http, url, "GET", None, {"X-Api-Key": viewer})
    assert st == 401 and "WWW-Authenticate" in hdr and "revoked" in body["error"]["message"], (st, body)


async def test_the_cli_sends_a_local_job_file_with_its_parts(hj, tmp_path):
    """On the controller PC a job file names local parts (relative or absolute): ``helixhost job submit``
    uploads them first and sends the job file naming the uploaded files; the daemon's rule holds."""
    local = tmp_path / "work"
    (local / "sub").mkdir(parents=True)
    (local / "sub" / "bracket.stl").write_bytes(stl())
    (local / "lid.stl").write_bytes(stl())
    job = local / "two.yaml"
    job.write_text(f"name: two\nparts:\n  - file: sub/bracket.stl\n  - file: {local / 'lid.stl'}\n")
    p = await asyncio.create_subprocess_exec(PYTHON, "-m", "helixhost.cli", "job", "--url", hj.url, "--api-key", KEY,
                                             "submit", str(job), stdout=asyncio.subprocess.PIPE,
                                             stderr=asyncio.subprocess.PIPE)
    out, err = await asyncio.wait_for(p.communicate(), 120)
    assert p.returncode == 0, (out.decode(), err.decode())
    names = {f["name"] for f in hj.store.list_files()}
    assert {"bracket.stl", "lid.stl", "two.yaml"} <= names, names
    (jb,) = hj.store.list_jobs()
    assert jb["file"] == "two.yaml"
    text = hj.store.file_path("two.yaml").read_text()
    assert str(local) not in text and "bracket.stl" in text, text
