"""The dashboard's build planning (issue 13) and calibration (issue 14) cards in headless chromium, against the
real daemon on the real simulator (the Stack of test_dashboard_browser, with a machine profile copied into the
test's folder because applying calibration readings writes it).

Judged outside the page: the profile file on disk (Machine.load), its dated history, the packed job file the
daemon stored (yaml), the daemon's own answers over a raw HTTP request, and its refusal of lower roles.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from selenium.common.exceptions import StaleElementReferenceException
import yaml

from browser_util import chromium, horizontal_overflow, screenshot, text, visible, wait_for
from test_dashboard_browser import (API_KEY, PHONE, ROOT, Stack, _box_stl, _confirm, _daemon_missing, _login,
                                    _status, pytestmark)  # noqa: F401  (pytestmark: browser, skips)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    reason = _daemon_missing()
    if reason:
        pytest.skip(reason)
    tmp = tmp_path_factory.mktemp("dashplan")
    prof = tmp / "profiles" / "helix-mini.yaml"
    prof.parent.mkdir()
    shutil.copy(ROOT / "config" / "machines" / "helix-mini.yaml", prof)
    s = Stack(tmp, profile=str(prof))
    s.profile_path = prof
    try:
        s.start()
        yield s
    finally:
        s.stop()


def _on_row(d, sel: str, step):
    """Run ``step(row)`` on the element ``sel`` found afresh: the pack list is re-rendered (keeping what is
    ticked) when the role or the file list arrives, so a row held across steps may be replaced under it."""
    for _ in range(10):
        try:
            return step(d.find_element("css selector", sel))
        except StaleElementReferenceException:
            time.sleep(0.2)
    raise AssertionError(f"{sel} kept being replaced")


def _key(stack, name, role) -> str:
    r = subprocess.run([sys.executable, "-m", "helixhost.cli", "keys", "--config", str(stack.cfg), "add", name,
                        "--role", role, "--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)["key"]


def _ready(d, stack, key=API_KEY):
    _login(d, stack.url, key=key)
    wait_for(lambda: visible(d, "app"), what="dashboard after login")
    wait_for(lambda: visible(d, "whoami"), what="role known")


def _idle(stack):
    st = stack.api("GET", "/api/printer")
    st = st.get("status", st)
    return st.get("state") in ("idle", "ready")


def test_calibration_job_sheet_start_and_readings_written(stack):
    from helixhost.geometry.machine import Machine
    from helixhost.calibration.apply import history_path
    before = stack.profile_path.read_text()
    assert Machine.load(stack.profile_path).nozzles_out == ()
    with chromium() as d:
        try:
            _ready(d, stack)
            assert visible(d, "card-cal") and visible(d, "readings-form") and not visible(d, "readings-admin-only")
            d.find_element("css selector", "#cal-kind option[value=nozzle-check]").click()
            d.find_element("id", "btn-cal-make").click()
            wait_for(lambda: "queued" in (text(d, "cal-status") or ""), timeout=60, what="calibration job queued")
            sheet = text(d, "cal-sheet")
            assert "NOZZLE" in sheet.upper() and "calibrate apply nozzle-check" in sheet, sheet
            wait_for(lambda: d.execute_script("const i = document.getElementById('cal-sheet-img');"
                                              "return i.complete && i.naturalWidth > 100"), timeout=60, what="sheet.png")
            # the daemon's own queue holds the job; the page lists it and starts it like any job
            jobs = [j for j in stack.api("GET", "/api/jobs")["jobs"] if "nozzle-check" in j["name"]]
            assert len(jobs) == 1 and jobs[0]["state"] == "queued", jobs
            jid = jobs[0]["id"]
            btn = wait_for(lambda: d.find_elements("css selector", f'#job-list li[data-job-id="{jid}"] [data-action=start]'),
                           timeout=20, what="calibration job in the list")[0]
            screenshot(d, "e2e_calibration_sheet")
            wait_for(lambda: btn.is_enabled() and _idle(stack), timeout=30, what="printer idle")
            btn.click()
            wait_for(lambda: _status(d).get("state") == "printing" and str(_status(d).get("job_id")) == str(jid),
                     timeout=90, what="calibration job printing")
            stack.api("POST", f"/api/jobs/{jid}/abort")
            wait_for(lambda: _status(d).get("state") not in ("printing", "paused", "pausing", "aborting"), timeout=60,
                     what="stopped after abort")

            # readings: a bad entry is named, the diff comes first, nothing written until confirmed
            d.find_element("id", "rd-missing").send_keys("5, x7")
            d.find_element("id", "btn-readings-check").click()
            msg = wait_for(lambda: visible(d, "readings-status") and text(d, "readings-status"), what="bad reading")
            assert '"x7"' in msg and "nozzle" in msg, msg
            box = d.find_element("id", "rd-missing")
            box.clear()
            box.send_keys("5-6")
            d.find_element("id", "btn-readings-check").click()
            diff = wait_for(lambda: visible(d, "readings-diff") and text(d, "readings-diff"), timeout=30, what="diff")
            assert "nozzles_out" in diff and "5" in diff and "6" in diff, diff
            assert "not written" in text(d, "readings-status")
            assert stack.profile_path.read_text() == before, "showing the diff must not write the profile"
            d.find_element("id", "btn-readings-write").click()
            _confirm(d)
            wait_for(lambda: d.find_element("id", "readings-status").get_attribute("data-written") == "1", timeout=30,
                     what="written")
            assert "restart" in text(d, "readings-status")
            screenshot(d, "e2e_calibration_written")
        except BaseException:
            screenshot(d, "e2e_calibration_FAILED")
            raise
    assert Machine.load(stack.profile_path).nozzles_out == (5, 6)
    hist = yaml.safe_load(history_path(stack.profile_path).read_text())
    assert hist[-1]["kind"] == "nozzle-check" and hist[-1]["changes"][0]["new"] == [5, 6]


def test_readings_need_an_admin_key(stack):
    """operator: the readings form is hidden and the page says why; if sent anyway, the daemon's 403 is shown
    plainly and nothing is written.  viewer: no pack or calibration buttons."""
    before = stack.profile_path.read_text()
    op = _key(stack, "line-operator", "operator")
    with chromium() as d:
        _ready(d, stack, key=op)
        assert text(d, "whoami") == "line-operator · operator"
        assert not visible(d, "readings-form") and visible(d, "readings-admin-only")
        assert "admin" in text(d, "readings-admin-only")
        assert visible(d, "btn-cal-make") and visible(d, "btn-pack")
        # force the form open (a stale page, a role changed): the server is the judge
        d.execute_script("document.getElementById('readings-form').hidden = false;")
        d.find_element("css selector", "#cal-kind option[value=density-ladder]").click()
        d.find_element("id", "rd-step").send_keys("3")
        d.find_element("id", "btn-readings-check").click()
        msg = wait_for(lambda: visible(d, "readings-status") and text(d, "readings-status"), timeout=20, what="403")
        assert "403" in msg and "admin" in msg, msg
        assert visible(d, "app"), "a role refusal must not log out"
        screenshot(d, "e2e_calibration_operator_refused")
    assert stack.profile_path.read_text() == before
    viewer = _key(stack, "wall-screen", "viewer")
    with chromium() as d:
        _ready(d, stack, key=viewer)
        assert not visible(d, "btn-pack") and not visible(d, "btn-cal-make") and not visible(d, "readings-form")
        assert visible(d, "card-pack") and visible(d, "card-cal")


def test_pack_queue_and_estimate(stack, tmp_path):
    stl = _box_stl(tmp_path / "plan_box.stl")
    with chromium() as d:
        try:
            _ready(d, stack)
            d.find_element("id", "file-input").send_keys(str(stl))
            d.find_element("id", "btn-upload").click()
            wait_for(lambda: "Queued job" in (text(d, "upload-status") or ""), timeout=30, what="uploaded")
            d.find_element("id", "btn-pack-files").click()
            sel = '#pack-files li[data-file="plan_box.stl"]'
            wait_for(lambda: d.find_elements("css selector", sel), what="uploaded part listed")
            _on_row(d, sel, lambda li: li.find_element("css selector", "input[type=checkbox]").click())
            _on_row(d, sel, lambda li: li.find_element("css selector", "input[type=number]").clear())
            _on_row(d, sel, lambda li: li.find_element("css selector", "input[type=number]").send_keys("3"))
            gap = d.find_element("id", "pack-gap")
            gap.clear()
            gap.send_keys("2")
            name = d.find_element("id", "pack-name")
            name.clear()
            name.send_keys("three-boxes")
            d.find_element("id", "btn-pack").click()
            wait_for(lambda: visible(d, "pack-result"), timeout=120,
                     what=f"pack result (status {text(d, 'pack-status')!r})")
            assert wait_for(lambda: d.execute_script("const i = document.getElementById('pack-picture');"
                                                     "return i.complete && i.naturalWidth > 200"), what="pack picture")
            summary = text(d, "pack-summary")
            assert "three-boxes.yaml" in summary and "parts3" in summary.replace(" ", ""), summary
            # the stored job file, read from the daemon's files folder: three placed copies of the box
            job_file = next((stack.tmp / "data").rglob("three-boxes.yaml"))
            parts = yaml.safe_load(job_file.read_text())["parts"]
            assert len(parts) == 3 and all("plan_box.stl" in str(p["file"]) for p in parts), parts
            screenshot(d, "e2e_pack_result")

            d.find_element("id", "btn-pack-queue").click()
            wait_for(lambda: "Queued job" in (text(d, "pack-status") or ""), timeout=20, what="packed job queued")
            jid = int(text(d, "pack-status").split("#")[1].split()[0])
            btn = wait_for(lambda: d.find_elements("css selector", f'#job-list li[data-job-id="{jid}"] [data-action=estimate]'),
                           timeout=20, what="estimate button on the packed job")[0]
            d.execute_script("arguments[0].scrollIntoView({block: 'center'})", btn)    # clear of the sticky top bar
            btn.click()
            shown = wait_for(lambda: d.execute_script(
                "const e = document.querySelector('#job-list li[data-job-id=\"' + arguments[0] + '\"] .estimate');"
                "return e && e.dataset.binderMl ? e.textContent : null", jid), timeout=120, what="estimate shown")
            est = stack.api("GET", f"/api/jobs/{jid}/estimate")["estimate"]     # the daemon's own figures
            assert f"binder {est['binder_ml']:.3f} ml" in shown, (shown, est)
            assert f"sand {est['sand_total_l']:.2f} l" in shown and "3 parts" in shown, shown
            assert est["binder_ml"] > 0 and len(est["parts"]) == 3
            revs = est["revolutions"][1] - est["revolutions"][0]
            assert f"{revs} revolutions" in shown
            screenshot(d, "e2e_pack_estimate")
            d.execute_cdp_cmd("Emulation.setDeviceMetricsOverride",
                              {"width": PHONE[0], "height": PHONE[1], "deviceScaleFactor": 3, "mobile": True})
            d.execute_script("document.getElementById('card-pack').scrollIntoView()")
            assert horizontal_overflow(d) == []
            screenshot(d, "e2e_phone_pack")
            d.execute_script("document.getElementById('card-cal').scrollIntoView()")
            screenshot(d, "e2e_phone_calibration")
        except BaseException:
            screenshot(d, "e2e_pack_FAILED")
            raise


def test_coupon_readings_show_the_fit(stack):
    """Caliper values made from a known print (xy: 1 % large, surfaces 0.2 mm out per side; z: true size, 0.1 mm
    out): the page shows the compensation the model M = g * D + 2 * sigma * e gives, and writes nothing."""
    before = stack.profile_path.read_text()
    g, e, ez = 1.01, 0.2, 0.1
    nominal = {"plate_x": (60, 1), "plate_y": (40, 1), "hole_6": (6, -1), "pin_5": (5, 1),
               "plate_z": (4, 1), "step_2": (8, 1), "step_4": (12, 1)}
    readings = {k: round((g * d + 2 * s * e) if k not in ("plate_z", "step_2", "step_4") else d + 2 * s * ez, 4)
                for k, (d, s) in nominal.items()}
    with chromium() as d:
        _ready(d, stack)
        d.find_element("css selector", "#cal-kind option[value=coupon]").click()
        for k, v in readings.items():
            d.find_element("id", "rd-" + k).send_keys(str(v))
        btn = d.find_element("id", "btn-readings-check")
        d.execute_script("arguments[0].scrollIntoView({block: 'center'})", btn)
        btn.click()
        diff = wait_for(lambda: visible(d, "readings-diff") and text(d, "readings-diff"), timeout=30,
                        what=f"coupon diff (status {text(d, 'readings-status')!r})")
        assert f"compensation.scale_xy: 1 -> {round(1 / g, 5)}" in diff, diff
        assert f"compensation.bleed_xy_mm: 0 -> {round(e / g, 4)}" in diff, diff
        assert f"compensation.bleed_z_mm: 0 -> {ez}" in diff and "scale_z:" not in diff.split("\n\n")[0], diff
        assert "xy: printed/nominal 1.01000" in diff and "4 readings, residual RMS 0.000 mm" in diff, diff
        fit = json.loads(d.find_element("id", "readings-diff").get_attribute("data-fit"))
        assert fit["xy"]["readings"] == 4 and fit["z"]["readings"] == 3
        assert d.find_element("id", "btn-readings-write").is_enabled()
        screenshot(d, "e2e_calibration_coupon_fit")
    assert stack.profile_path.read_text() == before


def test_pack_that_does_not_fit_names_the_parts(stack):
    """70 propellers do not fit helix-mini (the API test's case): the daemon's does_not_fit text, naming the
    parts left out, is shown; no picture, nothing to queue.  An empty selection is named before sending."""
    with chromium() as d:
        _ready(d, stack)
        d.find_element("id", "btn-pack-files").click()
        # the list is re-rendered (keeping what is ticked) when the role or the files arrive, so every step
        # finds the propeller's row afresh instead of holding an element that may be replaced under it
        sel = '#pack-files li[data-file="builtin:propeller"]'
        wait_for(lambda: d.find_elements("css selector", sel), what="propeller listed")

        def fresh(step):
            return _on_row(d, sel, step)

        fresh(lambda li: d.execute_script("arguments[0].scrollIntoView({block: 'center'})", li))
        for box in d.find_elements("css selector", "#pack-files input[type=checkbox]"):
            assert not box.is_selected()
        d.find_element("id", "btn-pack").click()
        wait_for(lambda: "tick at least one part" in text(d, "pack-status"), what="nothing ticked")
        fresh(lambda li: li.find_element("css selector", "input[type=checkbox]").click())
        fresh(lambda li: li.find_element("css selector", "input[type=number]").clear())
        fresh(lambda li: li.find_element("css selector", "input[type=number]").send_keys("70"))
        assert fresh(lambda li: (li.find_element("css selector", "input[type=checkbox]").is_selected(),
                                 li.find_element("css selector", "input[type=number]").get_attribute("value"))) \
            == (True, "70")
        d.find_element("id", "btn-pack").click()
        msg = wait_for(lambda: d.execute_script("const p = document.getElementById('pack-status');"
                                                "return p.classList.contains('bad') && /fit/.test(p.textContent) ? "
                                                "p.textContent : null"), timeout=180, what="does-not-fit message")
        import re
        n_out = int(re.search(r"(\d+) parts do not fit", msg).group(1))
        named = re.findall(r"builtin:propeller copy \d+", msg)
        assert 0 < n_out < 70 and len(named) == n_out and "partial" in msg, msg
        assert not visible(d, "pack-result") and not visible(d, "btn-pack-queue")
        screenshot(d, "e2e_pack_does_not_fit")
