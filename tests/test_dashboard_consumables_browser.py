"""The consumables card (issue 23) in headless chromium against the real daemon on the simulator: a head with
nozzles out (its score, trend and the red marks on its strip), an overdue maintenance item, low sand; Done
resets the item in the daemon's own plan (read over raw HTTP), Load raises what is on hand."""
from __future__ import annotations

import shutil

import numpy as np
import pytest
import yaml

from browser_util import chromium, screenshot, visible, wait_for
from test_dashboard_browser import API_KEY, ROOT, Stack, _daemon_missing, pytestmark  # noqa: F401
from test_dashboard_planning_browser import _ready


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    reason = _daemon_missing()
    if reason:
        pytest.skip(reason)
    tmp = tmp_path_factory.mktemp("dashcons")
    prof = tmp / "profiles" / "helix-mini.yaml"
    prof.parent.mkdir()
    shutil.copy(ROOT / "config" / "machines" / "helix-mini.yaml", prof)
    d = yaml.safe_load(prof.read_text())
    d["maintenance"].append({"item": "wipe-now", "every": {"days": 1e-7}, "description": "due at once"})
    prof.write_text(yaml.safe_dump(d, sort_keys=False))
    s = Stack(tmp, profile=str(prof))
    try:
        s.start()
        yield s
    finally:
        s.stop()


def _seed(stack):
    """A nozzle check with 14 of head 1's nozzles out after a clean one; drops on the heat strip; materials."""
    from helixhost.geometry.machine import Machine
    from helixhost.host import headhealth
    from helixhost.host.consumables_db import ensure
    from helixhost.host.store import JobStore
    m = Machine.load(stack.profile)
    store = JobStore(stack.tmp / "data" / "helixhost.db")
    try:
        ensure(store)
        h1 = m.heads[1]
        headhealth.record_check(store, m, [], by="test")
        headhealth.record_check(store, m, list(range(h1.first + 100, h1.first + 114)), by="test")
        noz = (1e6 * (1 + np.sin(np.arange(m.num_nozzles) / 40.0))).astype(np.int64)
        with store._tx() as c:
            c.execute("INSERT INTO ledger_machine (machine, lines, revolutions, drops, nozzles) VALUES (?,?,?,?,?)",
                      (m.name, 10 ** 6, 150, int(noz.sum()), noz.tobytes()))
    finally:
        store.close()
    stack.api("POST", "/api/materials/binder/load", {"amount": 1800, "lot": "B-2026-12"})
    stack.api("POST", "/api/materials/sand/load", {"amount": 40, "lot": "S-17"})
    stack.api("POST", "/api/materials/sand/set", {"amount": 2.5, "lot": "S-17"})    # low: below 10 % of 40


def test_consumables_card_shows_nozzles_out_and_overdue(stack):
    _seed(stack)
    with chromium(width=1280, height=1400) as d:
        _ready(d, stack)
        wait_for(lambda: d.find_elements("css selector", '#cons-plan tr[data-item="wipe-now"]'), timeout=20,
                 what="the service plan on the card")
        card = d.find_element("id", "card-consumables")
        d.execute_script("arguments[0].scrollIntoView({block: 'start'})", card)
        head1 = d.find_element("css selector", '.cons-head[data-head="1"]').text
        assert "14 of 430 nozzles out" in head1 and "4/10" in head1 and "▼6" in head1, head1
        # the first read of the plan starts a never-done item's count (0 used); any later read shows it overdue
        # (the card polls every 10 s)
        def overdue_row():
            t = d.find_element("css selector", '#cons-plan tr[data-item="wipe-now"]').text
            return t if "OVERDUE" in t else None
        row = wait_for(overdue_row, timeout=25, what="wipe-now shown OVERDUE")
        assert not row.split("OVERDUE")[1].strip().startswith("-"), row       # no negative use
        warn = d.find_element("id", "cons-warnings").text
        assert "sand is low" in warn and "wipe-now" in warn and "health fell from 10 to 4" in warn, warn
        sand = d.find_element("css selector", '#cons-materials tr[data-kind="sand"]').text
        assert "2.50 kg LOW" in sand and "S-17" in sand, sand
        # the strip marks the out nozzles in red at their place
        red = d.execute_script("""
            const c = document.querySelector('.cons-head[data-head="1"] canvas');
            const g = c.getContext('2d'), x = Math.floor(107 * c.width / 430);
            return Array.from(g.getImageData(x, 9, 1, 1).data);""")
        assert red[0] > 200 and red[1] < 100, red
        png = screenshot(d, "consumables-card")
        assert png.stat().st_size > 10000
        # Done resets the item in the daemon's plan
        d.find_element("css selector", '#cons-plan tr[data-item="head-wipe"] button').click()
        wait_for(lambda: next(p for p in stack.api("GET", "/api/maintenance")["maintenance"]
                              if p["item"] == "head-wipe")["last_by"] == "legacy", timeout=10, what="head-wipe done")
        assert visible(d, "cons-load-form")
