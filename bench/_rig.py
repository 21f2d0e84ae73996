"""What the daemon benches share (bench_idle, bench_longrun, bench_realtime, chaos): free loopback ports, the
simulator and a daemon as separate processes, the HTTP API and the simulator's control socket as an operator's
client, the small job they print, and the figures read from ``/proc`` (outside the code measured).
"""
from __future__ import annotations

import io
import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
import uuid
from pathlib import Path

KEY = "bench-rig-key-0123456789abcdef"
TICK = os.sysconf("SC_CLK_TCK")
PY = sys.executable

class RigError(RuntimeError):
    """A call the bench needs failed (the message names it and the answer)."""


_PORTS_GIVEN: set = set()
_PORTS_LOCK = threading.Lock()


def free_port() -> int:
    """A free loopback port, never one this run has handed out before (scenarios may run in parallel threads)."""
    with _PORTS_LOCK:
        for _ in range(100):
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                p = s.getsockname()[1]
            if p not in _PORTS_GIVEN:
                _PORTS_GIVEN.add(p)
                return p
    raise RuntimeError("bench: no fresh loopback port in 100 tries")


# ---------------------------------------------------------------------------------------------- /proc figures
def proc_cpu_s(pid: int) -> float:
    """utime + stime of a process in seconds (``/proc/<pid>/stat`` fields 14 and 15; 0 when it is gone).
    Tick-sampled: it under-counts short periodic wake-ups (see :func:`run_s`)."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
        fields = raw[raw.rindex(")") + 2:].split()
        return (int(fields[11]) + int(fields[12])) / TICK
    except (OSError, IndexError, ValueError):
        return 0.0


def run_s(pid: int) -> float:
    """CPU time of all threads of a process in seconds, exact (``/proc/<pid>/task/*/schedstat``: ns on the
    CPU). The tick-sampled utime/stime of ``/proc/<pid>/stat`` miss short periodic wake-ups (a 5 ms timer
    that runs 30 us between ticks is seldom caught), so both are reported; threads that ended are lost
    here, which an idle daemon does not have."""
    total = 0
    for t in Path(f"/proc/{pid}/task").iterdir():
        try:
            total += int((t / "schedstat").read_text().split()[0])
        except (OSError, ValueError, IndexError):
            pass
    return total / 1e9


# ---------------------------------------------------------------------------------------------- processes
def src_env(src: str | None) -> dict:
    """The environment of a child process; ``src`` (another source tree) first on its PYTHONPATH."""
    env = dict(os.environ)
    if src:
        env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    return env


def start_sim(*args: str, env: dict | None = None, stderr=subprocess.DEVNULL) -> tuple[subprocess.Popen, dict]:
    """``helixhost-sim ARGS`` in its own session; returns the process and its ready line (JSON)."""
    p = subprocess.Popen([PY, "-m", "helixsim", *args], stdout=subprocess.PIPE, stderr=stderr, text=True,
                         env=env, start_new_session=True)
    line = p.stdout.readline()
    try:
        return p, json.loads(line)
    except ValueError:
        stop(p)
        raise SystemExit(f"bench: helixhost-sim {' '.join(args)} printed no ready line ({line!r})") from None


def daemon_config(data: Path, http: int, inkjet_url: str, modbus: int, profile: str = "helix-mini",
                  poll_hz: float = 50, log_file: str = "", **sections) -> Path:
    """A daemon's config in ``data`` (loopback, the bench key, the simulator's URLs); more sections merged."""
    cfg = {"server": {"host": "127.0.0.1", "port": http, "data_dir": str(data), "api_key": KEY, "log_file": log_file},
           "machine": {"profile": profile},
           "inkjet": {"url": inkjet_url},
           "drive": {"url": f"tcp://127.0.0.1:{modbus}", "map": "generic-cia402", "poll_hz": poll_hz}}
    for k, v in sections.items():
        cfg[k] = {**cfg.get(k, {}), **v}
    path = data / "helixhost.yaml"
    path.write_text(json.dumps(cfg))
    return path


def start_daemon(cfg: Path, src: str | None = None, cwd: Path | None = None, **popen) -> subprocess.Popen:
    """``helixhost serve --config CFG`` in its own session (from another tree: run from the data dir, since
    ``-c`` puts the working directory first on sys.path)."""
    kw = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    kw.update(popen)
    return subprocess.Popen([PY, "-c", "import sys; from helixhost.cli import main; sys.exit(main())", "serve",
                             "--config", str(cfg)], env=src_env(src), cwd=cwd or cfg.parent,
                            start_new_session=True, **kw)


def stop(*procs: subprocess.Popen | None, wait_s: float = 15.0) -> None:
    """Terminate each process still running, kill it if it does not end within ``wait_s``."""
    for p in procs:
        if p is not None and p.poll() is None:
            p.terminate()
            try:
                p.wait(wait_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


# ---------------------------------------------------------------------------------------------- clients
def multipart(name: str, data: bytes) -> tuple[bytes, str]:
    """(body, content type) of a one-file upload (form field ``file``)."""
    b = uuid.uuid4().hex
    body = (f"--{b}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"{name}\"\r\n"
            f"Content-Type: application/octet-stream\r\n\r\n").encode() + data + f"\r\n--{b}--\r\n".encode()
    return body, f"multipart/form-data; boundary={b}"


class Http:
    """The daemon's HTTP API as an operator's client, with the bench key."""

    def __init__(self, port: int, key: str = KEY):
        self.port, self.key = port, key
        self.base = f"http://127.0.0.1:{port}"

    def call(self, method: str, path: str, body=None, timeout: float = 10.0, raw: bytes | None = None,
             ctype: str | None = None):
        """(status, json) or (None, error text) when nobody answers (the daemon is dead or starting)."""
        data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
        req = urllib.request.Request(self.base + path, data=data, method=method,
                                     headers={"X-Api-Key": self.key, "Content-Type": ctype or "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:
                return r.status, json.loads(r.read() or b"{}")
        except urllib.error.HTTPError as e:
            try:
                return e.code, json.loads(e.read() or b"{}")
            except ValueError:
                return e.code, {}
        except (OSError, ValueError) as e:
            return None, f"{type(e).__name__}: {e}"

    def json(self, method: str, path: str, body=None, timeout: float = 60.0, **kw) -> dict:
        """The answer of a call that must succeed; otherwise RigError, naming the call and the answer."""
        status, out = self.call(method, path, body, timeout, **kw)
        if status is None or status >= 400:
            raise RigError(f"bench: {method} {path}: {'HTTP ' + str(status) if status else 'no answer'}: "
                             f"{str(out)[:400]}")
        return out

    def upload(self, name: str, data: bytes, timeout: float = 30.0) -> str:
        """Upload a file; the name the daemon stored it under."""
        body, ctype = multipart(name, data)
        out = self.json("POST", "/api/files", raw=body, ctype=ctype, timeout=timeout)
        return (out.get("file") or {}).get("name") or out.get("name") or name

    def printer(self) -> dict:
        return self.json("GET", "/api/printer", timeout=5)

    def wait_state(self, want, timeout: float) -> dict:
        """Poll /api/printer until its state is one of ``want``; RigError when it is not in time."""
        t_end = time.monotonic() + timeout
        while True:
            status, st = self.call("GET", "/api/printer", timeout=5)
            st = st if status == 200 else {}
            if st.get("state") in want:
                return st
            if time.monotonic() > t_end:
                raise RigError(f"bench: the daemon is {st.get('state')!r} ({st.get('message')}) after "
                                 f"{timeout} s, wanted {want}")
            time.sleep(0.2)


async def sim_control_async(port: int, **op) -> dict:
    """:func:`sim_control` from a coroutine (asyncio streams)."""
    import asyncio
    r, w = await asyncio.open_connection("127.0.0.1", port)
    try:
        w.write(json.dumps(op).encode() + b"\n")
        await w.drain()
        return json.loads(await r.readline())
    finally:
        w.close()


def sim_control(port: int, **op) -> dict:
    """One request on the simulator's control socket (a JSON line each way)."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall((json.dumps(op) + "\n").encode())
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(1 << 20)
            if not chunk:
                break
            buf += chunk
    return json.loads(buf)


# ---------------------------------------------------------------------------------------------- the job
def small_part_stl(profile: str, height_mm: float) -> bytes:
    """The built-in propeller of ``profile`` cut to its lowest ``height_mm`` (a few revolutions), as STL."""
    import trimesh

    from helixhost.geometry.builtin import propeller
    from helixhost.geometry.machine import Machine
    m = propeller(Machine.load(profile))
    box = trimesh.creation.box(bounds=[m.bounds[0] - 1, [m.bounds[1][0] + 1, m.bounds[1][1] + 1, height_mm]])
    part = trimesh.boolean.intersection([m, box], engine="manifold")
    buf = io.BytesIO()
    part.export(buf, file_type="stl")
    return buf.getvalue()
