"""JobStore.close() beside a thread that is using its connection (a to_thread store call still running when a
daemon or a test tears the store down): no crash, and what comes after the close is a clean StoreError.

CI crashed a pytest worker with a segfault in ``busy_limit``: close() closed every thread's connection from the
closing thread, and sqlite3 freed what another thread's statement was using. Run in a subprocess (a segfault
must fail this test, not kill the worker); 300 rounds of a thread running statements up to a close() and on
after it. The old code died of SIGSEGV in every run (4 of 4); with the fix no thread's connection is closed
from another thread."""
from __future__ import annotations

import subprocess

from conftest import PYTHON, ROOT

SCRIPT = r"""
import os, sys, tempfile, threading
from helixhost.host.store import JobStore
from helixhost.host.store_errors import StoreError
for k in range(300):
    d = tempfile.mkdtemp()
    s = JobStore(os.path.join(d, "j.db"), files_dir=os.path.join(d, "f"))
    go, after = threading.Event(), []
    def use():
        c = s._db
        go.set()
        n = 0
        while not s._closed or n < 200:          # statements up to the close and a while after it
            if s._closed:
                n += 1
            c.execute("PRAGMA busy_timeout=100")
        try:
            s.get_job(1)
        except StoreError as e:
            after.append(str(e))
    t = threading.Thread(target=use)
    t.start()
    go.wait()
    s.close()
    t.join()
    assert after and "closed" in after[0], after
print("ok")
"""


def test_closing_the_store_beside_a_thread_using_it_does_not_crash():
    r = subprocess.run([PYTHON, "-c", SCRIPT], capture_output=True, text=True, timeout=120, cwd=str(ROOT))
    assert r.returncode == 0 and r.stdout.strip() == "ok", (r.returncode, r.stdout[-500:], r.stderr[-2000:])
