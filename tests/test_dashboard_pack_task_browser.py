"""The build planning card's progress bar and cancel button (issue 13) in headless chromium, against the real
daemon on the real simulator: the bar moves with the daemon's own packing task (GET /api/jobs/pack/{task},
read here over raw HTTP), Cancel stops it, and nothing is stored (the daemon's file list)."""
from __future__ import annotations

import re

from browser_util import chromium, screenshot, text, visible, wait_for
from test_dashboard_browser import pytestmark  # noqa: F401  (browser, skips)
from test_dashboard_planning_browser import _on_row, _ready, stack  # noqa: F401  (stack is the fixture)


def test_pack_progress_bar_and_cancel(stack):    # noqa: F811
    before = sorted(f["name"] for f in stack.api("GET", "/api/files")["files"])
    with chromium() as d:
        try:
            _ready(d, stack)
            d.find_element("id", "btn-pack-files").click()
            sel = '#pack-files li[data-file="builtin:propeller"]'
            wait_for(lambda: d.find_elements("css selector", sel), what="propeller listed")
            _on_row(d, sel, lambda li: d.execute_script("arguments[0].scrollIntoView({block: 'center'})", li))
            _on_row(d, sel, lambda li: li.find_element("css selector", "input[type=checkbox]").click())
            _on_row(d, sel, lambda li: li.find_element("css selector", "input[type=number]").clear())
            _on_row(d, sel, lambda li: li.find_element("css selector", "input[type=number]").send_keys("60"))
            assert not visible(d, "btn-pack-cancel") and not visible(d, "pack-progress")
            d.find_element("id", "btn-pack").click()
            tid = wait_for(lambda: d.find_element("id", "pack-progress").get_attribute("data-task"), timeout=30,
                           what="the packing task started")
            # the bar follows the daemon's task: wait until it has placed two parts, then compare
            wait_for(lambda: stack.api("GET", f"/api/jobs/pack/{tid}")["task"]["done"] >= 2, timeout=120,
                     what="two parts placed")
            def text_and_progress():                  # in one read: the task goes on between two reads
                return d.execute_script(
                    "return [document.getElementById('pack-progress-text').textContent,"
                    " document.getElementById('pack-progress').dataset.progress]")
            shown, frac = wait_for(lambda: (lambda tp, m: (int(m.group(1)), float(tp[1]))
                                            if m and int(m.group(1)) >= 2 else None)(
                *(lambda tp: (tp, re.match(r"(\d+) / 60 parts", tp[0] or "")))(text_and_progress())),
                timeout=10, what="the bar showing two parts")
            assert abs(frac - shown / 60) < 1e-3 and visible(d, "pack-progress") and visible(d, "btn-pack-cancel")
            # the bar's drawn width follows (it eases over 0.4 s, and the task goes on): drawn width and the
            # progress read in one go must agree once the easing has settled
            def bar_and_progress():
                return d.execute_script(
                    "const b = document.getElementById('pack-progress-bar');"
                    "return [b.getBoundingClientRect().width / b.parentElement.getBoundingClientRect().width,"
                    " parseFloat(document.getElementById('pack-progress').dataset.progress)]")
            wait_for(lambda: (lambda wp: abs(wp[0] - wp[1]) < 0.02)(bar_and_progress()), timeout=10,
                     what="the bar drawn at the task's progress")
            assert "of 60 parts placed" in text(d, "pack-status")
            screenshot(d, "e2e_pack_progress")
            d.find_element("id", "btn-pack-cancel").click()
            msg = wait_for(lambda: "cancelled" in (text(d, "pack-status") or "") and text(d, "pack-status"),
                           timeout=60, what="cancelled shown")
            task = stack.api("GET", f"/api/jobs/pack/{tid}")["task"]
            assert task["state"] == "cancelled" and 2 <= task["done"] < 60, task
            assert f"after {task['done']} of 60 parts" in msg and "nothing was stored" in msg, msg
            assert not visible(d, "btn-pack-cancel") and not visible(d, "pack-result") and not visible(d, "btn-pack-queue")
            assert d.find_element("id", "btn-pack").is_enabled()
            screenshot(d, "e2e_pack_cancelled")
        except BaseException:
            screenshot(d, "e2e_pack_task_FAILED")
            raise
    assert sorted(f["name"] for f in stack.api("GET", "/api/files")["files"]) == before
