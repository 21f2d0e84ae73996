"""Exclude a part from the dashboard (issue 13) in headless chromium, against the real daemon on the real
simulator (recording): point at a part on the live disk, see it highlighted and named, click, confirm; and
the Exclude button of the parts list.  The pixel of a part is computed here from the job's geometry (the
placed box's centre in machine millimetres -> the disk's +-1.02 r_max square on the canvas), never from
the page's map; the result is judged by the daemon's job record and, at the end, by the simulated driver's
own record (printed/ PNGs) against the expectation test_exclude_hil computes independently."""
from __future__ import annotations

import base64
import time
import numpy as np
import pytest
import trimesh
import yaml
from selenium.webdriver.common.action_chains import ActionChains

from browser_util import chromium, console_errors, screenshot, text, visible, wait_for
from driver_record import wait_record_written
from test_dashboard_browser import API_KEY, Stack, _confirm, _daemon_missing, _login, _status, pytestmark
from test_printer_hil import RecordWatcher

pytestmark = pytestmark + [pytest.mark.timeout(300)]
HEIGHT_MM = 16.0          # 40 revolutions of helix-mini: time to point, click and confirm at time scale 1


class RecStack(Stack):
    """The Stack with the simulator recording (printed/) and the daemon writing sliced/ into one folder."""

    def __init__(self, tmp, rec):
        super().__init__(tmp)
        self.rec = rec
        start = self.procs.start

        def start_recording(argv, **kw):
            if "helixsim" in argv:
                argv = list(argv) + ["--record", str(rec)]
            return start(argv, **kw)
        self.procs.start = start_recording

    def start_daemon(self):
        cfg = self.cfg.read_text()
        if "record_dir" not in cfg:
            assert cfg.rstrip().splitlines()[-1].startswith("  "), "print: is no longer the last section"
            self.cfg.write_text(cfg + f"  record_dir: {self.rec}\n")
        super().start_daemon()


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    reason = _daemon_missing()
    if reason:
        pytest.skip(reason)
    tmp = tmp_path_factory.mktemp("dashex")
    s = RecStack(tmp, tmp / "rec")
    try:
        s.start()
        yield s
    finally:
        s.stop()


def _upload(d, name: str, data: bytes) -> str:
    """POST /api/files from the page itself (multipart, with the key), returning the stored name."""
    r = d.execute_async_script("""
        const [name, b64, key, done] = arguments;
        const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
        const fd = new FormData(); fd.append('file', new Blob([bytes]), name);
        fetch('/api/files', { method: 'POST', headers: { 'X-Api-Key': key }, body: fd })
          .then((r) => r.json()).then(done, (e) => done({ error: String(e) }));""",
                               name, base64.b64encode(data).decode(), API_KEY)
    assert "error" not in r, r
    return (r.get("file") or {}).get("name") or r.get("name")


def _boxes_job(d, stack, tmp) -> tuple[int, str]:
    box = trimesh.creation.box(extents=[10, 10, HEIGHT_MM])
    box.export(tmp / "box.stl")
    _upload(d, "box.stl", (tmp / "box.stl").read_bytes())
    doc = {"name": "boxes", "parts": [{"file": "box.stl", "translate_mm": [50, 0, 0], "copies": 3}]}
    (tmp / "boxes.yaml").write_text(yaml.safe_dump(doc))
    name = _upload(d, "boxes.yaml", (tmp / "boxes.yaml").read_bytes())
    jid = stack.api("POST", "/api/jobs", {"file": name})["job"]["id"]
    return jid, name


def _centres(stack, tmp) -> dict:
    """{part index: (x, y) mm} of the placed boxes, from the job file placed here (helixhost.geometry)."""
    from helixhost.geometry.machine import Machine
    from helixhost.geometry.model import prepare
    pm = prepare(str(tmp / "boxes.yaml"), Machine.load("helix-mini"))
    return {p.index: tuple(np.asarray(m.bounds).mean(axis=0)[:2]) for p, m in zip(pm.parts, pm.part_meshes)}


def _offset(d, xy) -> tuple[float, float]:
    """CSS offset from the disk canvas' centre of the machine point xy (mm): the canvas draws the disk picture
    into a square of side 2R (R = half the canvas less 2 px) spanning +-1.02 r_max, y up."""
    from helixhost.geometry.machine import Machine
    span = 1.02 * Machine.load("helix-mini").r_max_mm
    w, h, cw, ch = d.execute_script("const c = document.getElementById('disk-canvas'), r = c.getBoundingClientRect();"
                                    "return [c.width, c.height, r.width, r.height];")
    R = min(w, h) / 2 - 2
    return xy[0] / span * R * cw / w, -xy[1] / span * R * ch / h


def _point(d, xy):
    ActionChains(d).move_to_element_with_offset(d.find_element("id", "disk-canvas"), *[round(v) for v in _offset(d, xy)]).perform()


def _pixel(d, xy) -> list:
    """The canvas' drawn RGBA at the machine point xy."""
    dx, dy = _offset(d, xy)
    return d.execute_script("""
        const c = document.getElementById('disk-canvas'), r = c.getBoundingClientRect();
        const x = Math.round(c.width / 2 + arguments[0] * c.width / r.width), y = Math.round(c.height / 2 + arguments[1] * c.height / r.height);
        return [...c.getContext('2d').getImageData(x, y, 1, 1).data];""", dx, dy)


def _job(stack, jid) -> dict:
    return stack.api("GET", f"/api/jobs/{jid}")["job"]


def test_click_a_part_on_the_disk_and_the_list_button(stack, tmp_path):
    watcher = RecordWatcher(stack.rec)
    with chromium() as d:
        try:
            _login(d, stack.url)
            wait_for(lambda: visible(d, "app") and visible(d, "whoami"), what="dashboard with role")
            jid, name = _boxes_job(d, stack, tmp_path)
            centres = _centres(stack, tmp_path)
            assert sorted(centres) == [1, 2, 3]
            btn = wait_for(lambda: d.find_elements("css selector", f'#job-list li[data-job-id="{jid}"] [data-action=start]'),
                           timeout=20, what="the job in the list")[0]
            wait_for(lambda: btn.is_enabled(), timeout=30, what="start enabled")
            btn.click()
            wait_for(lambda: _status(d).get("state") == "printing" and len(_status(d).get("parts") or []) == 3,
                     timeout=60, what="printing, three parts in the status")
            wait_for(lambda: d.find_element("id", "disk-canvas").get_attribute("data-partmap-rev"), timeout=20,
                     what="the part map loaded")
            wait_for(lambda: d.find_element("id", "disk-canvas").get_attribute("data-loaded") == "1", timeout=20,
                     what="the disk picture loaded")
            # the live disk picture shows the parts being printed (dark where they are, under the faint tint)
            wait_for(lambda: all(_pixel(d, centres[i])[0] < 120 for i in (1, 2, 3)), timeout=20,
                     what=f"the live disk showing the parts (pixels {[_pixel(d, centres[i]) for i in (1, 2, 3)]})")
            # nothing under the pointer at the axis (inside r_min)
            _point(d, (0.0, 0.0))
            assert (d.find_element("id", "disk-canvas").get_attribute("data-hover-part") or "") == ""
            # point at part 2: highlighted (amber on the canvas), named under the disk
            before = _pixel(d, centres[2])
            _point(d, centres[2])
            wait_for(lambda: d.find_element("id", "disk-canvas").get_attribute("data-hover-part") == "2", timeout=5,
                     what="part 2 under the pointer")
            assert "box.stl copy 2" in text(d, "disk-hint") and "click to exclude" in text(d, "disk-hint")
            px = wait_for(lambda: (lambda p: p if p[0] > 150 and p[0] - p[2] > 80 else None)(_pixel(d, centres[2])),
                          timeout=5, what=f"amber highlight at part 2 (was {before})")
            assert px[0] > px[2] + 80, px
            other = _pixel(d, centres[3])
            assert not (other[0] > 150 and other[0] - other[2] > 80), f"part 3 is highlighted too: {other}"
            screenshot(d, "e2e_exclude_hover")
            # click: the confirmation names the part; cancel changes nothing
            ActionChains(d).click().perform()
            wait_for(lambda: d.execute_script("return document.getElementById('confirm-dialog').open"), what="confirm")
            assert "part 2" in text(d, "confirm-title") and "box.stl copy 2" in text(d, "confirm-text")
            d.find_element("id", "confirm-cancel").click()
            assert not (_job(stack, jid).get("options") or {}).get("excluded")
            _point(d, (centres[2][0] + 0.5, centres[2][1]))
            _point(d, centres[2])
            ActionChains(d).click().perform()
            _confirm(d)
            ex = wait_for(lambda: (_job(stack, jid).get("options") or {}).get("excluded"), timeout=15,
                          what="the exclusion recorded in the job")
            assert [(e["part"], e["label"]) for e in ex] == [(2, "box.stl copy 2")]
            wait_for(lambda: [p.get("excluded_from") is not None for p in _status(d)["parts"]] == [False, True, False],
                     timeout=10, what="part 2 excluded in the live status")
            screenshot(d, "e2e_exclude_clicked")
            # the list button for part 3 (the panel lists the parts while printing), once part 2's line fired
            from helixhost.geometry.machine import Machine
            L = Machine.load("helix-mini").lines_per_rev
            wait_for(lambda: (_status(d).get("last_fired") or 0) > ex[0]["from_line"] + L, timeout=30,
                     what="part 2's exclusion line fired")
            d.find_element("css selector", "#parts-panel summary").click()
            btn = wait_for(lambda: [b for b in d.find_elements("css selector", "#parts-list li button")
                                    if b.is_displayed()], timeout=10, what="exclude buttons in the parts list")
            rows = d.find_elements("css selector", "#parts-list li")
            assert "excluded from line" in rows[1].text and rows[1].find_elements("css selector", "button") == []
            rows[2].find_element("css selector", "button").click()
            _confirm(d)
            ex = wait_for(lambda: len((_job(stack, jid).get("options") or {}).get("excluded") or []) == 2
                          and _job(stack, jid)["options"]["excluded"], timeout=15, what="the second exclusion")
            assert [e["part"] for e in ex] == [2, 3] and ex[0]["from_line"] <= ex[1]["from_line"]
            # an exclusion re-encodes the revolutions already queued and the next is due within a revolution
            # (0.7 s here): on a loaded machine the driver may run dry and the print pauses on the underrun,
            # as it should; the operator resumes it (pause/resume is exact, the driver's record shows it)
            resumed = {"at": -1e9, "times": 0}

            def finished():
                j = _job(stack, jid)
                if j["state"] == "paused" and "underrun" in (j.get("message") or "") and \
                        d.find_element("id", "btn-resume").is_enabled() and time.monotonic() - resumed["at"] > 15:
                    resumed.update(at=time.monotonic(), times=resumed["times"] + 1)
                    d.find_element("id", "btn-resume").click()
                return j if j["state"] in ("completed", "failed", "aborted") else None
            job = wait_for(finished, timeout=150, interval=0.5, what="the job finished")
            assert job["state"] == "completed", job
            assert resumed["times"] <= 2, f"resumed {resumed['times']} times after underruns"
            errs = [e for e in console_errors(d) if "favicon" not in e]
            assert errs == [], errs
        except BaseException:
            screenshot(d, "e2e_exclude_FAILED")
            raise
    wait_record_written(stack)
    printed = watcher.stop()
    from helixhost.geometry.machine import Machine
    from helixhost.geometry.slicer import HelixSlicer
    mini = Machine.load("helix-mini")
    revs = HelixSlicer(str(tmp_path / "boxes.yaml"), mini).revolutions
    A2, A3 = ex[0]["from_line"], ex[1]["from_line"]
    assert A2 < revs.stop * mini.lines_per_rev - mini.lines_per_rev, "excluded too late to prove anything"
    cut = _check_two(printed, tmp_path / "boxes.yaml", mini, revs, {2: A2, 3: A3})
    # the disk click came early enough to prove a cut (asserted above); the list button's exclusion comes
    # after a confirmation and, on a loaded machine, may land after part 3's last line (CI of this session):
    # then every revolution still equals the expectation above, with nothing of part 3 left to leave out
    assert cut[2], f"part 2 had nothing left to leave out: {cut}"


def _check_two(printed, path, mini, revs, excl: dict) -> dict:
    """Part 1 as in the uninterrupted print; parts 2 and 3 blank from their lines (test_exclude_hil's
    expectation, applied part by part)."""
    from helixhost.datapath import FiringPlanner
    from helixhost.geometry.model import prepare
    from helixhost.geometry.slicer import HelixSlicer
    from test_exclude_hil import decode
    L = mini.lines_per_rev
    pm = prepare(str(path), mini)
    full, planner = HelixSlicer(pm.mesh, mini), FiringPlanner(mini)
    parts = [HelixSlicer(m, mini) for m in pm.part_meshes]
    cut = {p: False for p in excl}
    for n in revs:
        assert n in printed, f"the driver recorded no revolution {n}"
        got, want = decode(printed[n]), planner.firing(full, n)
        expect = want.copy()
        for p, A in excl.items():
            cov = parts[p - 1].coverage(n)
            k = min(L, max(0, A - n * L))
            expect[k:][cov[k:]] = 0
            cut[p] |= bool(want[k:][cov[k:]].any())
        assert np.array_equal(got, expect), f"revolution {n}: the driver fired other than expected"
    return cut
