"""server.tls_cert/tls_key: the daemon serves HTTPS and WSS (a self-signed certificate made here with
the openssl command); a plain-HTTP client and a client that does not trust the certificate
are refused. Binds 127.0.0.1 only."""
from __future__ import annotations

import asyncio
import os
import shutil
import signal
import ssl
import subprocess

import aiohttp
import pytest

from conftest import PYTHON
from test_api import start_daemon

OPENSSL = shutil.which("openssl")


def self_signed(tmp_path):
    """A self-signed certificate for IP 127.0.0.1 and its key, made with the openssl command."""
    if OPENSSL is None:
        pytest.skip("the openssl command is not installed")
    c, k = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run([OPENSSL, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                    "-nodes", "-keyout", str(k), "-out", str(c), "-days", "1", "-subj", "/CN=helixhost test",
                    "-addext", "subjectAltName=IP:127.0.0.1"], check=True, capture_output=True, timeout=60)
    return c, k


def test_https_and_wss_with_a_self_signed_certificate(procs, tmp_path):
    cert, key = self_signed(tmp_path)
    p, port, data, out = start_daemon(procs, tmp_path, {"server": {"tls_cert": str(cert), "tls_key": str(key)}})
    assert any(f"listening on https://127.0.0.1:{port}" in line for line in out), out
    api_key = (data / "api_key").read_text().strip()
    trust = ssl.create_default_context(cafile=str(cert))

    async def go():
        async with aiohttp.ClientSession() as s:
            base = f"https://127.0.0.1:{port}"
            async with s.get(base + "/api/version", ssl=trust) as r:
                assert r.status == 200 and (await r.json())["server"] == "helixhost"
            hdr = {"X-Api-Key": api_key}
            async with s.post(base + "/api/access/oneshot", headers=hdr, ssl=trust) as r:
                tok = (await r.json())["token"]
            async with s.ws_connect(f"wss://127.0.0.1:{port}/websocket?token={tok}", ssl=trust) as ws:
                assert (await ws.receive_json(timeout=5))["type"] == "hello"
            with pytest.raises(aiohttp.ClientConnectorCertificateError):     # not trusted: refused
                async with s.get(base + "/api/version", ssl=ssl.create_default_context()):
                    pass
            with pytest.raises(aiohttp.ClientError):                         # plain HTTP on the TLS port
                async with s.get(f"http://127.0.0.1:{port}/api/version") as r:
                    await r.read()
    asyncio.run(go())
    # the CLI's job commands over HTTPS, trusting the daemon's certificate
    env = {**os.environ, "HELIXHOST_CA_FILE": str(cert), "HELIXHOST_API_KEY": api_key}
    job = [PYTHON, "-m", "helixhost.cli", "job", "--url", f"https://127.0.0.1:{port}", "list"]
    r = subprocess.run(job, capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 0, r.stderr + r.stdout
    env.pop("HELIXHOST_CA_FILE")
    r = subprocess.run(job, capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 1 and "CERTIFICATE_VERIFY_FAILED" in r.stderr, r.stderr
    p.send_signal(signal.SIGTERM)
    rest = p.communicate(timeout=30)[0].decode()
    assert p.returncode == 0, rest
    assert "NO TLS" not in "".join(out) + rest


def test_tls_settings_errors(tmp_path):
    from helixhost.config import ConfigError
    from helixhost.settings import Settings
    cert, key = self_signed(tmp_path)
    with pytest.raises(ConfigError, match="tls_key"):
        Settings.from_dict({"server": {"tls_cert": str(cert)}}, source="<t>")
    with pytest.raises(ConfigError, match="not a readable file"):
        Settings.from_dict({"server": {"tls_cert": str(cert), "tls_key": str(tmp_path / "nope.pem")}}, source="<t>")
    s = Settings.from_dict({"server": {"tls_cert": str(cert), "tls_key": str(key), "port": 8443}}, source="<t>")
    assert s.server.url == "https://127.0.0.1:8443"
    from helixhost.host.access import server_ssl_context
    assert server_ssl_context(s) is not None
    bad = Settings.from_dict({"server": {"tls_cert": str(key), "tls_key": str(cert)}}, source="<t>")
    with pytest.raises(ConfigError, match="cannot use them"):
        server_ssl_context(bad)
