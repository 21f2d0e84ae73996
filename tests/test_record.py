"""Serials, marks and the build record without a machine (issue 22): the serial pattern, 3MF UUIDs kept, marks
refused with their reason, the cut exact to the grid (judged by the contract's sample positions, computed here
from HelixSlicer.points), and the record written by the CLI."""
from __future__ import annotations

import json
import uuid
import zipfile

import numpy as np
import pytest
import trimesh
import yaml

from helixhost.geometry.machine import Machine
from helixhost.geometry.marks import MarkError, cut_runs, plan_marks
from helixhost.geometry.model import prepare
from helixhost.geometry.slicer import HelixSlicer
from helixhost.host import serials
from helixhost.host.store import JobStore


@pytest.fixture(scope="module")
def mini():
    return Machine.load("helix-mini")


def job_file(tmp, mark: dict, extents=(16, 16, 2.4), copies=2, name="tag.stl"):
    trimesh.creation.box(extents=list(extents)).export(tmp / name)
    (tmp / "j.yaml").write_text(yaml.safe_dump({"name": "t", "parts": [
        {"file": name, "translate_mm": [56, 0, 0], "copies": copies, "mark": mark}]}))
    return tmp / "j.yaml"


def test_serial_pattern_checked_and_formatted():
    assert serials.check_pattern(serials.DEFAULT_PATTERN) == serials.DEFAULT_PATTERN
    for bad, msg in (("{machine}-{lot}-{part}", "unknown field"), ("{machine}-{job}", "no {part}"),
                     ("fixed", "no field"), ("{part:xyz}", "Invalid format")):
        with pytest.raises(ValueError, match=msg):
            serials.check_pattern(bad)
    s = serials.format_serial(serials.DEFAULT_PATTERN, machine="helix-ref", created=1797897600.0, job=42, part=7,
                              build="abcd")
    assert s == "helix-ref-20261222-42-007"


def _3mf(path, build_uuid, item_uuid):
    box = trimesh.creation.box(extents=[10, 10, 4])
    vs = "".join(f'<vertex x="{x}" y="{y}" z="{z}"/>' for x, y, z in box.vertices)
    ts = "".join(f'<triangle v1="{a}" v2="{b}" v3="{c}"/>' for a, b, c in box.faces)
    model = (f'<?xml version="1.0" encoding="UTF-8"?><model unit="millimeter" '
             f'xmlns="http://schemas.microsoft.com/3dmanufacturing/core/2015/02" '
             f'xmlns:p="http://schemas.microsoft.com/3dmanufacturing/production/2015/06" requiredextensions="p">'
             f'<resources><object id="1" type="model" p:UUID="{uuid.uuid4()}"><mesh><vertices>{vs}</vertices>'
             f'<triangles>{ts}</triangles></mesh></object></resources>'
             f'<build p:UUID="{build_uuid}"><item objectid="1" p:UUID="{item_uuid}"/></build></model>')
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("[Content_Types].xml", '<?xml version="1.0" encoding="UTF-8"?><Types xmlns="http://schemas.'
                   'openxmlformats.org/package/2006/content-types"><Default Extension="rels" ContentType="application/'
                   'vnd.openxmlformats-package.relationships+xml"/><Default Extension="model" ContentType="application/'
                   'vnd.ms-package.3dmanufacturing-3dmodel+xml"/></Types>')
        z.writestr("_rels/.rels", '<?xml version="1.0" encoding="UTF-8"?><Relationships xmlns="http://schemas.'
                   'openxmlformats.org/package/2006/relationships"><Relationship Target="/3D/3dmodel.model" Id="rel0" '
                   'Type="http://schemas.microsoft.com/3dmanufacturing/2013/01/3dmodel"/></Relationships>')
        z.writestr("3D/3dmodel.model", model)


def test_uuids_kept_from_a_3mf_and_stored_once(tmp_path, mini):
    b, i = str(uuid.uuid4()), str(uuid.uuid4())
    _3mf(tmp_path / "part.3mf", b, i)
    assert serials.uuids_3mf(tmp_path / "part.3mf") == {"build": b, "items": [i]}
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    try:
        name = store.add_file("part.3mf", (tmp_path / "part.3mf").read_bytes())
        job = store.create_job(name)
        got = serials.ensure(store, job, serials.DEFAULT_PATTERN, mini)
        assert got["build"]["uuid"] == b and got["build"]["uuid_source"] == "3mf"
        assert got["parts"][0]["uuid"] == i and got["parts"][0]["uuid_source"] == "3mf"
        assert got["parts"][0]["serial"].startswith(f"helix-mini-") and got["parts"][0]["serial"].endswith("-001")
        # a second assignment (another pattern, a restart) keeps the first
        assert serials.ensure(store, job, "{job}-{part}", mini) == got
        # a job of copies of one 3MF part: copy 1 keeps it, the others are derived from it, all distinct
        (tmp_path / "c.yaml").write_text(yaml.safe_dump({"name": "c", "parts": [
            {"file": str(tmp_path / "files" / name), "translate_mm": [50, 0, 0], "copies": 3}]}))
        job2 = store.create_job(store.add_file("c.yaml", (tmp_path / "c.yaml").read_bytes()))
        ps = serials.ensure(store, job2, serials.DEFAULT_PATTERN, mini)["parts"]
        assert ps[0]["uuid"] == i and len({p["uuid"] for p in ps}) == 3
        assert ps[1]["uuid"] == str(uuid.uuid5(uuid.UUID(i), "copy 2"))
    finally:
        store.close()


@pytest.mark.parametrize("mark,extents,msg", [
    ({"face": "side", "module_mm": 0.6, "depth_mm": 0.8}, (16, 16, 16), "cannot resolve a 0.6 mm module"),
    ({"face": "top", "module_mm": 1.2, "depth_mm": 0.8}, (16, 16, 2.4), "face cannot hold the mark"),
    ({"face": "top", "module_mm": 0.6, "depth_mm": 0.2}, (16, 16, 2.4), "depth_mm 0.2 is less than one sample"),
    ({"face": "top", "module_mm": 0.6, "depth_mm": 3.0}, (16, 16, 2.4), "face cannot hold the mark"),
])
def test_marks_refused_with_the_reason(tmp_path, mini, mark, extents, msg):
    pm = prepare(str(job_file(tmp_path, {"code": "datamatrix", **mark}, extents)), mini)
    with pytest.raises(MarkError, match=msg):
        plan_marks(pm.parts, pm.part_meshes, mini, {1: "helix-mini-20261222-1-001", 2: "helix-mini-20261222-1-002"})


def test_bad_mark_key_named(tmp_path, mini):
    from helixhost.config import ConfigError
    with pytest.raises(ConfigError, match="mark.*face"):
        prepare(str(job_file(tmp_path, {"code": "datamatrix", "face": "bottom"})), mini)


def test_cut_is_exact_to_the_grid(tmp_path, mini):
    """Every sample cut is in a dark module and within the depth; every covered sample that is, is cut;
    nothing else changes (the quiet zone, the rest of the part, the other part)."""
    pm = prepare(str(job_file(tmp_path, {"code": "datamatrix", "face": "top", "module_mm": 0.6, "depth_mm": 0.8})),
                 mini)
    plans = plan_marks(pm.parts, pm.part_meshes, mini, {1: "A-001", 2: "A-002"})
    s = HelixSlicer(pm.mesh, mini)
    L = mini.lines_per_rev
    n = 5                                   # z 2.0..2.4: the top revolution, inside the mark's 0.8 mm
    full = s.coverage(n)
    off, st, sp = cut_runs(s.runs(n), n, mini, plans)
    got = np.zeros_like(full)
    for k in range(L):
        for a, b in zip(st[off[k]:off[k + 1]], sp[off[k]:off[k + 1]]):
            got[k, a:b] = True
    P = s.points(n)                          # the contract's positions, (L, N, 3)
    want_cut = np.zeros_like(full)
    for p in plans:                          # independent of cut_runs: the frame's formula on each sample
        Q = P - p.origin
        u, v, d = Q @ p.right, Q @ p.up, -(Q @ p.nrm)
        H, W = p.modules.shape
        c = np.floor(u / p.spec.module_mm + W / 2).astype(int)
        i = np.floor(H / 2 - v / p.spec.module_mm).astype(int)
        ins = (c >= 0) & (c < W) & (i >= 0) & (i < H) & (d >= 0) & (d < p.spec.depth_mm)
        dark = np.zeros_like(ins)
        dark[ins] = p.modules[i[ins], c[ins]]
        want_cut |= dark
    assert want_cut.any() and (full & want_cut).sum() > 1000
    np.testing.assert_array_equal(got, full & ~want_cut)


def test_cli_writes_the_record_of_a_queued_job(tmp_path, mini, capsys):
    from helixhost.cli import main
    data = tmp_path / "data"
    store = JobStore(data / "helixhost.db", files_dir=data / "files")
    try:
        trimesh.creation.box(extents=[16, 16, 2.4]).export(tmp_path / "tag.stl")
        store.add_file("tag.stl", (tmp_path / "tag.stl").read_bytes())
        (tmp_path / "j.yaml").write_text(yaml.safe_dump({"name": "t", "parts": [
            {"file": "tag.stl", "translate_mm": [56, 0, 0], "copies": 2}]}))
        jid = store.create_job(store.add_file("j.yaml", (tmp_path / "j.yaml").read_bytes()))["id"]
    finally:
        store.close()
    cfg = tmp_path / "h.yaml"
    cfg.write_text(yaml.safe_dump({"server": {"data_dir": str(data), "log_file": ""},
                                   "machine": {"profile": "helix-mini"}}))
    assert main(["record", str(jid), "--out", str(tmp_path / "out"), "--config", str(cfg), "--json"]) == 0
    ans = json.loads(capsys.readouterr().out)
    assert ans["reproducible"] is False           # queued: nothing printed yet, and it says so
    rec = json.loads((tmp_path / "out" / "record.json").read_text())
    assert "queued" in rec["reproducible_why"]
    assert [p["status"] for p in rec["parts"]] == ["not printed", "not printed"]
    assert len({p["serial"] for p in rec["parts"]}) == 2
    assert (tmp_path / "out" / "record.pdf").read_bytes().startswith(b"%PDF")
    assert main(["record", "verify-marks", str(jid), "--config", str(cfg)]) == 1
    assert "no marked parts" in capsys.readouterr().err
    assert main(["record", "99", "--config", str(cfg)]) == 1


async def test_api_refuses_a_mark_at_queue_time_and_serves_parts_and_record(tmp_path):
    """POST /api/jobs of a job whose mark the face cannot hold: 422 mark_refused naming the part and no job
    queued; a good job: its serials at GET /parts, its record at GET /record and /record.pdf (viewer key)."""
    from test_api import _harness, upload
    hh, ring = await _harness(tmp_path)
    try:
        trimesh.creation.box(extents=[16, 16, 2.4]).export(tmp_path / "tag.stl")
        async with hh.session() as s:
            assert (await upload(s, "tag.stl", (tmp_path / "tag.stl").read_bytes()))[0] == 201
            for name, module in (("big.yaml", 1.2), ("ok.yaml", 0.6)):
                data = yaml.safe_dump({"name": name, "parts": [{"file": "tag.stl", "translate_mm": [56, 0, 0],
                                       "copies": 2, "mark": {"code": "datamatrix", "face": "top",
                                                             "module_mm": module, "depth_mm": 0.8}}]})
                assert (await upload(s, name, data.encode()))[0] == 201
            async with s.post("/api/jobs", json={"file": "big.yaml"}) as r:
                body = await r.json()
                assert r.status == 422 and body["error"]["code"] == "mark_refused", body
                assert "part 1" in body["error"]["message"] and "cannot hold" in body["error"]["message"]
            async with s.get("/api/jobs") as r:
                assert (await r.json())["jobs"] == []
            async with s.post("/api/jobs", json={"file": "ok.yaml"}) as r:
                jid = (await r.json())["job"]["id"]
            async with s.get(f"/api/jobs/{jid}/parts") as r:
                parts = (await r.json())["parts"]
            assert [p["part"] for p in parts] == [1, 2] and parts[0]["mark"]["module_mm"] == 0.6
            async with s.get(f"/api/jobs/{jid}/record") as r:
                ans = await r.json()
                assert r.status == 200, ans
            assert [p["serial"] for p in ans["record"]["parts"]] == [p["serial"] for p in parts]
            assert ans["reproducible"] is False
            async with s.get(f"/api/jobs/{jid}/record.pdf") as r:
                assert r.status == 200 and r.content_type == "application/pdf"
                assert (await r.read()).startswith(b"%PDF")
            async with s.get("/api/jobs/999/record") as r:
                assert r.status == 404
    finally:
        await hh.api.engine.close()
        await hh.server.close()
        hh.store.close()
        import logging
        logging.getLogger("helixhost").removeHandler(ring)
