"""A plain install (``pip install -e .``, the README's first command) has none of the optional extras
(``record``: reportlab, zxing-cpp, pylibdmtx; ``plant``: paho-mqtt; ``opcua``: asyncua, cryptography): every
module still imports, the daemon starts and serves its API, and a feature of an extra answers with what to
install, never a crash. The extras' packages are hidden here by stub packages on PYTHONPATH that raise
ImportError, whatever this machine has installed (CI's stage 1 runs the demo in a real plain virtualenv)."""
from __future__ import annotations

import json
import os
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
import trimesh
import yaml

from conftest import PYTHON, free_port, wait_port

ROOT = Path(__file__).resolve().parents[1]
HIDDEN = ("reportlab", "zxingcpp", "pylibdmtx", "paho", "asyncua", "cryptography")
KEY = "plain-install-test-key-0123456789"


@pytest.fixture(scope="module")
def plain_env(tmp_path_factory) -> dict:
    """The environment of a process that sees none of the extras."""
    stubs = tmp_path_factory.mktemp("no-extras")
    for m in HIDDEN:
        (stubs / m).mkdir()
        (stubs / m / "__init__.py").write_text(
            f"raise ImportError({m!r} ' is hidden: tests/test_plain_install.py plays a plain install')\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(stubs), str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    return env


_IMPORT_ALL = """
import importlib, pathlib, sys, warnings
warnings.simplefilter("ignore")
for m in sys.argv[2].split(","):
    try:
        importlib.import_module(m)
    except ImportError as e:
        pass
    else:
        sys.exit(f"{m} imported: the stubs do not hide it")
root = pathlib.Path(sys.argv[1])
bad = []
for folder, top in (("helixhost", "helixhost"), ("sim", "helixsim")):
    for p in sorted((root / folder).rglob("*.py")):
        rel = p.relative_to(root / folder).with_suffix("")
        if rel.name == "__main__":
            continue
        name = ".".join([top, *rel.parts[:-1]] + ([] if rel.name == "__init__" else [rel.name]))
        try:
            importlib.import_module(name)
        except Exception as e:
            bad.append(f"{name}: {type(e).__name__}: {e}")
print("\\n".join(bad) or "OK")
"""


def test_every_module_imports_without_the_extras(plain_env):
    r = subprocess.run([PYTHON, "-c", _IMPORT_ALL, str(ROOT), ",".join(HIDDEN)], env=plain_env,
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0 and r.stdout.strip() == "OK", r.stdout[-3000:] + r.stderr[-3000:]


def _call(port: int, method: str, path: str, body=None, data: bytes | None = None, ctype="application/json"):
    if body is not None:
        data = json.dumps(body).encode()
    req = urllib.request.Request(f"http://127.0.0.1:{port}{path}", data=data, method=method,
                                 headers={"X-Api-Key": KEY, "Content-Type": ctype})
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, json.loads(r.read() or b"{}")
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"{}")


def _upload(port: int, name: str, data: bytes) -> str:
    b = "plaininstall0123"
    body = (f"--{b}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"{name}\"\r\n"
            f"Content-Type: application/octet-stream\r\n\r\n").encode() + data + f"\r\n--{b}--\r\n".encode()
    st, out = _call(port, "POST", "/api/files", data=body, ctype=f"multipart/form-data; boundary={b}")
    assert st in (200, 201), out
    f = out.get("file")
    return (f.get("name") if isinstance(f, dict) else f) or out.get("name") or name


def test_daemon_without_the_extras_serves_and_says_what_to_install(procs, tmp_path, plain_env):
    """No machine attached (the daemon keeps retrying), MQTT configured: the API answers; the MQTT target, a
    marked job and the build record each say which extra they need."""
    port = free_port()
    cfg = tmp_path / "helixhost.yaml"
    cfg.write_text(yaml.safe_dump({
        "server": {"host": "127.0.0.1", "port": port, "api_key": KEY, "data_dir": str(tmp_path / "data"),
                   "log_file": ""},
        "machine": {"profile": "helix-mini"},
        "inkjet": {"url": f"tcp://127.0.0.1:{free_port()}"},
        "drive": {"url": f"tcp://127.0.0.1:{free_port()}", "map": "generic-cia402"},
        "notify": {"mqtt": {"host": "127.0.0.1", "port": free_port()}}}))
    log = tmp_path / "daemon.log"
    d = procs.start([PYTHON, "-m", "helixhost.cli", "serve", "--config", str(cfg)], env=plain_env,
                    stdout=open(log, "wb"), stderr=subprocess.STDOUT)
    wait_port(port, 60, d)
    st, pr = _call(port, "GET", "/api/printer")
    assert st == 200, pr
    # the MQTT target is listed, failing, with what to install (the dashboard's Plant network card shows it)
    t_end = time.monotonic() + 30
    while True:
        st, n = _call(port, "GET", "/api/notify")
        assert st == 200, n
        if n.get("targets"):
            break
        assert time.monotonic() < t_end, n
        time.sleep(0.2)
    [t] = n["targets"]
    assert t["target"] == "mqtt" and "paho-mqtt: pip install 'helixhost[plant]'" in t["error"], t
    # a job with Data Matrix marks is refused at queue time, naming the extra
    trimesh.creation.box(extents=[16, 16, 2.4]).export(tmp_path / "tag.stl")
    _upload(port, "tag.stl", (tmp_path / "tag.stl").read_bytes())
    job = {"name": "tags", "parts": [{"file": "tag.stl", "translate_mm": [56, 0, 0], "copies": 2,
                                      "mark": {"code": "datamatrix", "face": "top", "module_mm": 0.6,
                                               "depth_mm": 0.8}}]}
    name = _upload(port, "tags.yaml", yaml.safe_dump(job).encode())
    st, out = _call(port, "POST", "/api/jobs", {"file": name})
    assert st == 422 and out["error"]["code"] == "mark_refused", out
    assert "zxing-cpp: pip install 'helixhost[record]'" in out["error"]["message"], out
    # a plain job queues; its build record answers 501 with what to install
    st, out = _call(port, "POST", "/api/jobs", {"file": "tag.stl"})
    assert st in (200, 201), out
    jid = out["job"]["id"]
    for path in (f"/api/jobs/{jid}/record", f"/api/jobs/{jid}/record.pdf"):
        st, out = _call(port, "GET", path)
        assert st == 501 and out["error"]["code"] == "extra_missing", out
        assert "the build record's PDF needs reportlab: pip install 'helixhost[record]'" in out["error"]["message"]
    st, out = _call(port, "GET", "/api/jobs")
    assert st == 200 and any(j["id"] == jid for j in out["jobs"]), out
    assert d.poll() is None, log.read_text()[-3000:]
    assert "Traceback" not in log.read_text(), log.read_text()[-3000:]


def test_cli_record_without_the_extra_says_what_to_install(tmp_path, plain_env):
    from helixhost.host.store import JobStore
    s = JobStore(tmp_path / "data" / "helixhost.db", files_dir=tmp_path / "data" / "files")
    try:
        name = s.add_file("cube.stl", trimesh.creation.box(extents=[5, 5, 5]).export(file_type="stl"))
        jid = s.create_job(name)["id"]
    finally:
        s.close()
    for what in ([str(jid)], ["verify-marks", str(jid)]):
        r = subprocess.run([PYTHON, "-m", "helixhost.cli", "record", *what, "--data-dir", str(tmp_path / "data")],
                           env=plain_env, capture_output=True, text=True, timeout=120)
        assert r.returncode == 1 and "pip install 'helixhost[record]'" in r.stderr, r.stdout + r.stderr
        assert "Traceback" not in r.stderr, r.stderr
