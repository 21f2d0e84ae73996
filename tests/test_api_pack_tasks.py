"""Packing as a background task over the API (issue 13): progress, result, cancel, one at a time, and the
WebSocket's pack events, on the real API app.  Judged outside the task: the job file the daemon stored
(placed again by helixhost.geometry), the file list (a cancelled packing stores nothing), and the events."""
from __future__ import annotations

import asyncio
import time

from helixhost.geometry.model import prepare

from test_api import KEY, MACHINE, box_stl, h, upload  # noqa: F401  (h is the fixture)


async def _poll(s, tid, until, timeout=120.0) -> list[dict]:
    """GET the task until ``until(task)``; returns every state seen."""
    seen, t_end = [], time.monotonic() + timeout
    while True:
        async with s.get(f"/api/jobs/pack/{tid}") as r:
            assert r.status == 200, await r.text()
            seen.append((await r.json())["task"])
        if until(seen[-1]):
            return seen
        assert time.monotonic() < t_end, f"task still {seen[-1]['state']} after {timeout} s: {seen[-1]}"
        await asyncio.sleep(0.05)


async def test_background_pack_progress_and_result(h):    # noqa: F811
    async with h.session() as s:
        await upload(s, "cube.stl", box_stl(12.0))
        async with s.post("/api/access/oneshot") as r:
            token = (await r.json())["token"]
        async with s.ws_connect(f"/websocket?token={token}") as ws:
            body = {"parts": [{"file": "cube.stl", "copies": 4}, {"file": "builtin:propeller", "copies": 2}],
                    "gap_mm": 2.0, "name": "bg", "background": True}
            async with s.post("/api/jobs/pack", json=body) as r:
                assert r.status == 202, await r.text()
                task = (await r.json())["task"]
            assert task["state"] == "running" and task["total"] == 6 and task["done"] == 0
            seen = await _poll(s, task["id"], lambda t: t["state"] != "running")
            events = []
            while True:
                msg = await ws.receive_json(timeout=10)
                if msg.get("type") == "pack":
                    events.append(msg["task"])
                    if msg["task"]["state"] != "running":
                        break
    done = seen[-1]
    assert done["state"] == "done", done
    dones = [t["done"] for t in seen]
    assert dones == sorted(dones) and done["done"] == 6 and done["progress"] == 1.0
    res = done["result"]
    assert res["file"] == "bg.yaml" and res["summary"]["parts"] == 6 and res["picture_png_base64"]
    pm = prepare(str(h.store.file_path("bg.yaml")), MACHINE)          # an ordinary job file, six parts placed
    assert len(pm.parts) == 6
    assert events[-1]["state"] == "done" and events[-1]["result"]["file"] == "bg.yaml"
    assert "picture_png_base64" not in events[-1]["result"], "the events must stay small"
    assert all(e["id"] == task["id"] for e in events)


async def test_cancel_a_running_pack_stores_nothing_and_one_at_a_time(h):    # noqa: F811
    async with h.session() as s:
        async with s.get("/api/files") as r:
            before = sorted(f["name"] for f in (await r.json())["files"])
        body = {"parts": [{"file": "builtin:propeller", "copies": 60}], "name": "big", "background": True,
                "partial": True}
        async with s.post("/api/jobs/pack", json=body) as r:
            assert r.status == 202, await r.text()
            tid = (await r.json())["task"]["id"]
        async with s.post("/api/jobs/pack", json=body) as r:           # a second one while it runs: refused
            assert r.status == 409
            e = await r.json()
        assert e["error"]["code"] == "busy" and tid in e["error"]["message"] and e["task"]["id"] == tid
        await _poll(s, tid, lambda t: t["done"] >= 1)
        async with s.delete(f"/api/jobs/pack/{tid}") as r:
            assert r.status == 202, await r.text()
            assert (await r.json())["task"]["state"] in ("cancelling", "cancelled")
        seen = await _poll(s, tid, lambda t: t["state"] not in ("running", "cancelling"), timeout=60)
        t = seen[-1]
        assert t["state"] == "cancelled" and 1 <= t["done"] < 60 and "nothing stored" in t["message"], t
        assert "result" not in t
        async with s.get("/api/files") as r:
            assert sorted(f["name"] for f in (await r.json())["files"]) == before
        async with s.delete(f"/api/jobs/pack/{tid}") as r:             # finished: cannot be cancelled again
            assert r.status == 409 and "cancelled" in (await r.json())["error"]["message"]
        async with s.get("/api/jobs/pack/nope") as r:
            assert r.status == 404 and "background" in (await r.json())["error"]["message"]
        # a background packing that does not fit fails with the synchronous call's error, parts named
        body = {"parts": [{"file": "builtin:propeller", "copies": 70}], "background": True}
        async with s.post("/api/jobs/pack", json=body) as r:
            tid = (await r.json())["task"]["id"]
        t = (await _poll(s, tid, lambda t: t["state"] != "running"))[-1]
        assert t["state"] == "failed" and t["error"]["code"] == "does_not_fit", t
        assert "builtin:propeller copy 70" in t["error"]["unplaced"]
