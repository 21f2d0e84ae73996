"""Marks printed on the simulator (issue 22): a 10-part job, each part's serial cut into its top face as a
Data Matrix; every mark read back from the simulated driver's own record (printed/rev_NNNNN.png) by the
geometry contract and decoded with libdmtx (the encoder is zxing-cpp's writer)."""
from __future__ import annotations

import pytest
import trimesh
import yaml

from driver_record import assert_fired_exactly, wait_record_written
from test_printer_hil import Rig, mini, wait_state  # noqa: F401  (fixture)

pytest.importorskip("pylibdmtx.pylibdmtx", reason="libdmtx (apt libdmtx0b) + pylibdmtx read the marks back")
pytestmark = pytest.mark.timeout(400)


def marked_job(store, tmp, parts=10, face="top"):
    trimesh.creation.box(extents=[16, 16, 2.4]).export(tmp / "tag.stl")
    store.add_file("tag.stl", (tmp / "tag.stl").read_bytes())
    job = {"name": "tags", "parts": [{"file": "tag.stl", "translate_mm": [56, 0, 0], "copies": parts,
                                      "mark": {"code": "datamatrix", "face": face, "module_mm": 0.6,
                                               "depth_mm": 0.8}}]}
    (tmp / "tags.yaml").write_text(yaml.safe_dump(job))
    name = store.add_file("tags.yaml", (tmp / "tags.yaml").read_bytes())
    return store.create_job(name), str(store.file_path(name))


async def test_ten_marked_parts_decode_from_the_driver_record(procs, tmp_path, mini):
    from helixhost.host.record.verify import printed_source, verify_marks
    async with Rig(procs, tmp_path, mini, time_scale=5.0, codec="auto") as r:
        job, path = marked_job(r.store, tmp_path)
        await r.pc.start_job(job["id"])
        await wait_state(r.pc, ("idle", "error"), 300)
        assert r.pc.state == "idle", r.pc.message
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])
        wait_record_written(r.sim)
        serials = r.store.serials_get(job["id"])
        assert [p["part"] for p in serials["parts"]] == list(range(1, 11))
        assert len({p["serial"] for p in serials["parts"]}) == 10
        assert len({p["uuid"] for p in serials["parts"]}) == 10
        L, N = mini.lines_per_rev, mini.num_nozzles
        # the driver's own record
        rows = verify_marks(r.store.get_job(job["id"]), serials, mini, path,
                            printed_source(tmp_path / "rec" / "printed", L, N))
        assert [x["decoded"] for x in rows] == [p["serial"] for p in serials["parts"]], rows
        # the host's side: the sliced pictures up to the last line the driver confirmed fired
        rows = verify_marks(r.store.get_job(job["id"]), serials, mini, path,
                            printed_source(tmp_path / "rec" / "sliced", L, N, r.store.get_job(job["id"])["last_line"]))
        assert all(x["ok"] for x in rows), rows
        # the build record: binder per part adds up to the simulator's own drop count; written twice,
        # byte-identical; the PDF read as a person would (pdftotext holds every serial)
        from helixhost.host import record
        out1 = record.write(r.store, job["id"], mini, tmp_path / "rec1", cache_dir=tmp_path / "cache")
        out2 = record.write(r.store, job["id"], mini, tmp_path / "rec2", cache_dir=tmp_path / "cache")
        assert out1["reproducible"] is True
        for name in ("record.json", "record.pdf"):
            assert (tmp_path / "rec1" / name).read_bytes() == (tmp_path / "rec2" / name).read_bytes(), name
        rec = out1["record"]
        sim_drops = sim_drop_count(tmp_path / "rec" / "printed")
        assert sum(p["drops_fired"] for p in rec["parts"]) == sim_drops > 0
        assert [p["serial"] for p in rec["parts"]] == [p["serial"] for p in serials["parts"]]
        assert rec["driver"]["firmware"] and rec["driver"]["protocol"]
        assert {e["kind"] for e in rec["events"]} >= {"start", "end"}
        audit = [a for a in r.store.audit_list(10) if a["method"] == "RECORD"]
        assert out1["sha256"]["record.pdf"] in audit[0]["detail"]
        check_pdf(tmp_path / "rec1" / "record.pdf", [p["serial"] for p in serials["parts"]])


def sim_drop_count(printed) -> int:
    import numpy as np
    from PIL import Image
    return sum(int(np.count_nonzero(np.asarray(Image.open(p)) < 255)) for p in sorted(printed.glob("rev_*.png")))


def check_pdf(pdf, serials):
    """pdftotext holds every serial; pdftoppm renders every page (the pages kept beside the PDF)."""
    import shutil
    import subprocess
    if not shutil.which("pdftotext") or not shutil.which("pdftoppm"):
        pytest.skip("poppler-utils (pdftotext, pdftoppm) not installed")
    text = subprocess.run(["pdftotext", "-layout", str(pdf), "-"], capture_output=True, text=True,
                          check=True).stdout
    missing = [s for s in serials if s not in text]
    assert not missing, f"serials not in the PDF's text: {missing}"
    assert "Timeline" in text and "Per-part fidelity" in text
    subprocess.run(["pdftoppm", "-r", "60", "-png", str(pdf), str(pdf.with_suffix(""))], check=True)
    pages = sorted(pdf.parent.glob("record-*.png"))
    assert len(pages) >= 3, pages


async def test_excluded_marked_part_is_recorded_from_its_line(procs, tmp_path, mini):
    """A part excluded mid-print: the record names it excluded from the line the job recorded, its binder
    stops there (the ledger, which adds up to the simulator's drops), its serial is unchanged; the other marked
    parts still decode from the driver's record, the excluded one's mark was never printed."""
    from helixhost.host import record
    from helixhost.host.record.verify import printed_source, verify_marks
    from test_printer_hil import wait_line
    async with Rig(procs, tmp_path, mini, time_scale=5.0, codec="auto") as r:
        job, path = marked_job(r.store, tmp_path, parts=3)
        await r.pc.start_job(job["id"])
        serials_before = r.store.serials_get(job["id"])
        await wait_line(r.pc, r.pc.info.first_line + mini.lines_per_rev, 60)
        ex = await r.pc.exclude(job["id"], 2)
        await wait_state(r.pc, ("idle", "error"), 300)
        assert r.pc.state == "idle", r.pc.message
        wait_record_written(r.sim)
        assert r.store.serials_get(job["id"]) == serials_before
        rec = record.build(r.store, job["id"], mini)
        p2 = rec["parts"][1]
        assert p2["status"] == "excluded" and p2["excluded_from_line"] == ex["from_line"]
        assert p2["serial"] == serials_before["parts"][1]["serial"]
        assert p2["printed_fraction_of_lines"] < 1.0 == rec["parts"][0]["printed_fraction_of_lines"]
        assert p2["binder_fired_vs_estimate"] < rec["parts"][0]["binder_fired_vs_estimate"] - 0.05
        assert sum(p["drops_fired"] for p in rec["parts"]) == sim_drop_count(tmp_path / "rec" / "printed")
        exc = [e for e in rec["events"] if e["kind"] == "exclude"]
        assert exc and exc[0]["line"] == ex["from_line"] and exc[0]["part"] == 2
        rows = verify_marks(r.store.get_job(job["id"]), r.store.serials_get(job["id"]), mini, path,
                            printed_source(tmp_path / "rec" / "printed", mini.lines_per_rev, mini.num_nozzles))
        assert [x["ok"] for x in rows] == [True, False, True], rows
        assert rows[1]["excluded_from_line"] == ex["from_line"]
