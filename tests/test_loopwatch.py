"""The slow-callback watch itself (tests/loopwatch.py, conftest's _no_slow_callbacks): a callback that holds a
loop is recorded, in this process and in a subprocess; one that awaits is not."""
from __future__ import annotations

import asyncio
import json
import os
import subprocess
import time

import loopwatch
from conftest import PYTHON, TESTS


async def test_a_blocking_callback_is_recorded_and_an_awaiting_one_is_not():
    async def blocks():
        time.sleep(0.25)

    async def awaits():
        await asyncio.sleep(0.25)

    with loopwatch.watching() as w:
        await asyncio.create_task(awaits(), name="awaits")
    assert w.slow == []
    with loopwatch.watching() as w:
        await asyncio.create_task(blocks(), name="blocks")
    assert len(w.slow) == 1, w.slow
    r = w.slow[0]
    assert "blocks" in r["callback"] and r["ms"] >= 200 and r["file"].endswith("test_loopwatch.py")


def test_a_subprocess_loop_writes_its_slow_callbacks_to_the_file(tmp_path):
    out = tmp_path / "slow.jsonl"
    env = {**os.environ, "PYTHONPATH": str(TESTS / "_site"), "HELIX_LOOPWATCH_FILE": str(out)}
    code = ("import asyncio, time\n"
            "async def hold():\n    time.sleep(0.3)\n"
            "asyncio.run(hold())\n")
    p = subprocess.run([PYTHON, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    recs = [json.loads(x) for x in out.read_text().splitlines()]
    assert len(recs) == 1 and recs[0]["ms"] >= 250 and recs[0]["pid"] != os.getpid(), recs


def test_only_the_package_is_the_host_whatever_the_folder_the_tree_is_cloned_into(tmp_path):
    """CI clones into .../helixhost/: a test file there is .../helixhost/tests/x.py. Matched by "/helixhost/",
    the tests' own set-up and the simulator counted as the host and failed the strict lifecycles."""
    import sys
    root = os.path.dirname(os.path.dirname(os.path.abspath(loopwatch.__file__)))
    ns: dict = {}
    exec(compile("import sys\ndef here():\n    return sys._getframe()\n",
                 os.path.join(root, "tests", "fake_test_file.py"), "exec"), ns)
    assert loopwatch._host_frames(ns["here"]()) == (None, None)         # a test's frame: not the host
    exec(compile("import sys\ndef here():\n    return sys._getframe()\n",
                 os.path.join(tmp_path, "helixhost", "tests", "x.py"), "exec"), ns)
    assert loopwatch._host_frames(ns["here"]()) == (None, None)         # a clone in a folder named helixhost
    exec(compile("import sys\ndef here():\n    return sys._getframe()\n",
                 os.path.join(root, "helixhost", "host", "x.py"), "exec"), ns)
    coro, anyf = loopwatch._host_frames(ns["here"]())
    assert anyf is not None and anyf.startswith(os.path.join(root, "helixhost", "host", "x.py"))


def test_the_simulator_is_no_host_process_in_a_clone_folder_named_helixhost():
    from conftest import _host_process
    pkg = loopwatch._HOST
    assert _host_process(os.path.join(pkg, "cli.py") + " serve --config x.yaml")
    assert _host_process("/venv/bin/helixhost serve --config x.yaml")
    assert not _host_process("/tmp/ci/helixhost/sim/__main__.py --modbus-port 0 --time-scale 5.0")
    assert not _host_process("/venv/bin/helixhost-sim --modbus-port 0")
