"""``helixhost job ...`` against a real ``helixhost serve`` subprocess (engine cannot reach a machine)."""
from __future__ import annotations

import os
import subprocess

import pytest
import trimesh

from conftest import PYTHON, ProcessGroup
from test_api import start_daemon


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cli")
    g = ProcessGroup()
    try:
        p, port, data, _ = start_daemon(g, tmp)
        yield {"url": f"http://127.0.0.1:{port}", "key": (data / "api_key").read_text().strip(),
               "data": data, "tmp": tmp}
    finally:
        g.stop_all()


def job(daemon, *args, key=None, url=None, env_key=True):
    env = {k: v for k, v in os.environ.items() if not k.startswith("HELIXHOST_")}
    if env_key:
        env["HELIXHOST_API_KEY"] = daemon["key"] if key is None else key
    cmd = [PYTHON, "-m", "helixhost.cli", "job", "--url", url or daemon["url"], *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env)


def test_submit_list_abort(daemon):
    stl = daemon["tmp"] / "cube.stl"
    trimesh.creation.box(extents=(15, 15, 15)).export(stl)
    r = job(daemon, "submit", str(stl), "--name", "cli cube")
    assert r.returncode == 0, r.stderr
    assert "uploaded cube.stl as cube.stl" in r.stdout and "queued" in r.stdout
    jid = int(r.stdout.split("job ")[1].split()[0])
    r = job(daemon, "list")
    assert r.returncode == 0 and "cli cube" in r.stdout and "queued" in r.stdout
    r = job(daemon, "list", "--state", "completed")
    assert r.returncode == 0 and "no jobs" in r.stdout
    r = job(daemon, "status")
    assert r.returncode == 0 and "helix-mini" in r.stdout
    r = job(daemon, "start", str(jid))                 # nothing listens on the machine's ports
    assert r.returncode == 1
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("helixhost: error ") and ("503" in err[0] or "409" in err[0])
    r = job(daemon, "abort", str(jid))
    assert r.returncode == 0 and "aborted" in r.stdout
    r = job(daemon, "abort", str(jid))
    assert r.returncode == 1 and "409" in r.stderr
    r = job(daemon, "pause")
    assert r.returncode == 1 and "no job is printing" in r.stderr


def test_bad_submit(daemon, tmp_path):
    bad = tmp_path / "broken.stl"
    bad.write_bytes(b"\0" * 80 + (1000).to_bytes(4, "little") + b"\1" * 100)
    r = job(daemon, "submit", str(bad))
    assert r.returncode == 1 and "422" in r.stderr and "truncated" in r.stderr
    r = job(daemon, "submit", str(tmp_path / "missing.stl"))
    assert r.returncode == 1 and "no such file" in r.stderr


def test_key_errors_and_unreachable(daemon):
    r = job(daemon, "list", key="wrong-wrong-wrong")
    assert r.returncode == 1 and "401" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = job(daemon, "list", "--data-dir", str(daemon["data"]), env_key=False)   # key from data_dir/api_key
    assert r.returncode == 0, r.stderr
    r = job(daemon, "--api-key", "x" * 10, "list", env_key=False)
    assert r.returncode == 1 and "401" in r.stderr
    from conftest import free_port
    r = job(daemon, "list", url=f"http://127.0.0.1:{free_port()}")
    assert r.returncode == 1 and "cannot reach the daemon" in r.stderr


async def test_watch_progress_bar_until_done(tmp_path):
    """``status --watch`` follows a job to its end (stand-in engine that progresses and completes)."""
    import asyncio
    import io
    from test_api import KEY, SlowStartController, _harness
    from helixhost.commands.job import Client, _watch

    class Progressing(SlowStartController):
        async def start_job(self, job_id):
            await super().start_job(job_id)

            async def run():
                for p in (0.25, 0.5, 0.75):
                    await asyncio.sleep(0.4)
                    self.store.update_job(job_id, progress=p)
                await asyncio.sleep(0.4)
                self.store.set_state(job_id, "completed", "all lines fired")
                self.state = "idle"
            self.task = asyncio.ensure_future(run())

    h, ring = await _harness(tmp_path, factory=Progressing)
    try:
        async with h.session() as s:
            async with s.post("/api/jobs", json={"file": "builtin:propeller", "name": "watched"}) as r:
                jid = (await r.json())["job"]["id"]
            async with s.post(f"/api/jobs/{jid}/start") as r:
                assert r.status in (200, 202)
        out = io.StringIO()
        rc = await asyncio.to_thread(_watch, Client(h.url, KEY), None, out)
        text = out.getvalue()
        assert rc == 0, text
        assert f"job {jid} completed: all lines fired" in text
        assert "100%" in text and "watched" in text
    finally:
        await h.api.engine.close()
        await h.server.close()
        h.store.close()
        import logging
        logging.getLogger("helixhost").removeHandler(ring)


def test_exclude_refused_when_not_printing(daemon):
    """``helixhost job exclude ID PART`` reaches POST /api/jobs/{id}/exclude; a queued job is refused with
    one line naming why (the mid-print exclusion itself: tests/test_exclude_hil.py)."""
    stl = daemon["tmp"] / "cube2.stl"
    trimesh.creation.box(extents=(10, 10, 10)).export(stl)
    r = job(daemon, "submit", str(stl))
    assert r.returncode == 0, r.stderr
    jid = int(r.stdout.split("job ")[1].split()[0])
    r = job(daemon, "exclude", str(jid), "1")
    err = r.stderr.strip().splitlines()
    assert r.returncode == 1 and len(err) == 1 and "409" in err[0] and "only a printing or paused job" in err[0], r.stderr
    r = job(daemon, "exclude", "99999", "1")
    assert r.returncode == 1 and "404" in r.stderr
    job(daemon, "abort", str(jid))
