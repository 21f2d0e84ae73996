"""POST /api/jobs/pack and GET /api/jobs/{id}/estimate on the real API app (the print engine cannot
reach a machine; planning does not need one)."""
from __future__ import annotations

import base64
import io

import numpy as np
import pytest
from PIL import Image

from helixhost.model import prepare

from test_api import MACHINE, box_stl, h, upload  # noqa: F401  (h is the fixture)


async def test_pack_then_queue_then_estimate(h):    # noqa: F811
    async with h.session() as s:
        await upload(s, "cube.stl", box_stl(12.0))
        body = {"parts": [{"file": "cube.stl", "copies": 3}, {"file": "builtin:propeller", "copies": 2}],
                "gap_mm": 2.0, "rotate": "z", "name": "mix"}
        async with s.post("/api/jobs/pack", json=body) as r:
            assert r.status == 201, await r.text()
            d = await r.json()
        assert d["file"] == "mix.yaml" and d["summary"]["parts"] == 5 and len(d["placements"]) == 5
        job_path = h.store.file_path("mix.yaml")
        pm = prepare(str(job_path), MACHINE)                  # an ordinary job file, placed inside the volume
        assert len(pm.parts) == 5
        png = base64.b64decode(d["picture_png_base64"])
        assert Image.open(io.BytesIO(png)).size[0] > 200
        async with s.post("/api/jobs", json={"file": "mix.yaml"}) as r:
            assert r.status == 201
            job = (await r.json())["job"]
        async with s.get(f"/api/jobs/{job['id']}/estimate") as r:
            assert r.status == 200, await r.text()
            est = (await r.json())["estimate"]
        assert len(est["parts"]) == 5 and est["binder_ml"] > 0 and est["time_s"] > 0
        assert sum(p["binder_ml"] for p in est["parts"]) == pytest.approx(est["binder_ml"], rel=1e-4)
        async with s.get(f"/api/jobs/{job['id']}/estimate?preflight=0") as r:
            assert (await r.json())["estimate"]["binder_ml"] is None
        async with s.get(f"/api/jobs/{job['id']}/estimate?preflight=maybe") as r:
            assert r.status == 400
        async with s.get("/api/jobs/999/estimate") as r:
            assert r.status == 404


async def test_pack_errors(h):    # noqa: F811
    async with h.session() as s:
        async with s.post("/api/jobs/pack", json={"parts": []}) as r:
            assert r.status == 400 and "parts" in (await r.json())["error"]["message"]
        async with s.post("/api/jobs/pack", json={"parts": [{"file": "nope.stl"}]}) as r:
            assert r.status == 404
        async with s.post("/api/jobs/pack", json={"parts": [{"file": "builtin:propeller", "copies": 0}]}) as r:
            assert r.status == 400 and "copies" in (await r.json())["error"]["message"]
        async with s.post("/api/jobs/pack", json={"parts": [{"file": "builtin:propeller"}], "rotate": "x"}) as r:
            assert r.status == 400
        async with s.post("/api/jobs/pack", json={"parts": [{"file": "builtin:propeller", "copies": 70}]}) as r:
            assert r.status == 422
            e = await r.json()
        assert e["error"]["code"] == "does_not_fit" and "builtin:propeller copy 70" in e["unplaced"]
