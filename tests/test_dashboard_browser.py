"""The operator's dashboard (helixhost/web/) in headless Debian chromium.

Two layers:
* static: the page's own files served by a tiny aiohttp static server (no API at all): it loads with no
  JS errors, shows the login, says clearly that the daemon cannot be reached, lays out on a phone;
* end to end: the real daemon (``helixhost serve``) on the real simulator (``helixhost-sim``), both as
  subprocesses on free loopback ports: wrong key refused, log in, upload a small box, start, progress and the
  arm move, pause, resume, abort, log out, the phone layout with a print running.

Screenshots of every step go to test-artifacts/screenshots/.  Skips cleanly where chromium, chromedriver or
selenium is missing, and (end to end) where the daemon or the simulator is not built yet.
"""
from __future__ import annotations

import asyncio
import importlib.util
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from browser_util import (chromium, console_errors, horizontal_overflow, missing_reason, screenshot, text,
                          visible, wait_for)
from conftest import ProcessGroup, free_port, needs, wait_port
from driver_record import assert_fired_prefix

ROOT = Path(__file__).resolve().parents[1]
WEB = ROOT / "helixhost" / "web"

pytestmark = [pytest.mark.browser,
              needs(missing_reason())]

PHONE = (390, 844)


# ---------------------------------------------------------------------------------------------- static
@pytest.fixture(scope="module")
def static_url():
    """Serve helixhost/web/ (only the files, no API) from a thread on a free 127.0.0.1 port."""
    from aiohttp import web

    loop = asyncio.new_event_loop()
    port = free_port()
    started = threading.Event()
    state = {}

    async def index(request):
        return web.FileResponse(WEB / "index.html")

    async def run():
        app = web.Application()
        app.router.add_get("/", index)
        app.router.add_static("/", WEB)
        runner = web.AppRunner(app)
        await runner.setup()
        site = web.TCPSite(runner, "127.0.0.1", port)
        await site.start()
        state["runner"] = runner
        started.set()

    def main():
        asyncio.set_event_loop(loop)
        loop.run_until_complete(run())
        loop.run_forever()
        loop.run_until_complete(state["runner"].cleanup())
        loop.close()

    t = threading.Thread(target=main, daemon=True)
    t.start()
    assert started.wait(10), "static server did not start"
    yield f"http://127.0.0.1:{port}/"
    loop.call_soon_threadsafe(loop.stop)
    t.join(10)


def test_static_page_loads_and_shows_login(static_url):
    with chromium() as d:
        d.get(static_url)
        wait_for(lambda: visible(d, "login"), what="login form")
        assert d.title == "helixhost"
        assert not visible(d, "app"), "the dashboard must stay hidden until logged in"
        # no third-party resources: every script / stylesheet / image comes from the daemon itself
        external = d.execute_script("""
            return [...document.querySelectorAll('script[src],link[href],img[src]')]
              .map(e => e.src || e.href).filter(u => u && !u.startsWith(location.origin) && !u.startsWith('data:'));""")
        assert external == []
        screenshot(d, "static_login")
        errs = [e for e in console_errors(d) if "/api/" not in e]
        assert errs == [], errs


def test_static_login_without_daemon_says_what_is_wrong(static_url):
    """Logging in when there is no API behind the page gives a clear message, not a silent failure."""
    with chromium() as d:
        d.get(static_url)
        wait_for(lambda: visible(d, "login"), what="login form")
        d.find_element("id", "api-key").send_keys("some-key-123")
        d.find_element("id", "btn-login").click()
        msg = wait_for(lambda: visible(d, "login-error") and text(d, "login-error"), what="login error")
        assert "404" in msg or "Cannot reach" in msg, msg
        assert not visible(d, "app")
        screenshot(d, "static_login_no_api")


def test_static_phone_layout_has_no_horizontal_overflow(static_url):
    with chromium(*PHONE, mobile=True) as d:
        d.get(static_url)
        wait_for(lambda: visible(d, "login"), what="login form")
        # show the dashboard skeleton too (no data) to check its layout on the phone
        d.execute_script("document.getElementById('login').hidden = true; document.getElementById('app').hidden = false;")
        assert d.execute_script("return document.documentElement.clientWidth") == PHONE[0]
        assert horizontal_overflow(d) == []
        # the grid collapses to one column: the cards are stacked, each about as wide as the screen
        widths = d.execute_script("return [...document.querySelectorAll('#app > .card:not([hidden])')].map(c => c.getBoundingClientRect().width)")
        assert widths and all(w <= PHONE[0] and w > PHONE[0] * 0.8 for w in widths), widths
        screenshot(d, "static_phone_skeleton")


# ----------------------------------------------------------------------------------------- end to end
def _daemon_missing() -> str | None:
    if importlib.util.find_spec("helixhost.api") is None:
        return "helixhost.api (the daemon) is not built yet"
    if not (ROOT / "helixhost" / "commands" / "serve.py").exists():
        return "helixhost serve is not built yet"
    sim_main = (ROOT / "sim" / "__main__.py").read_text()
    if "not built yet" in sim_main:
        return "helixhost-sim is not built yet"
    return None


API_KEY = "dashboard-test-key-0123"
TIME_SCALE = 1.0   # > 1 trips motion's position_jump check (it compares wall-clock polls with sim velocity)


def _box_stl(path: Path, machine_name: str = "helix-mini") -> Path:
    """A small box (8 x 8 x 12 mm, 30 revolutions of helix-mini) as STL; the daemon places it on +x in the middle of the annulus."""
    import trimesh
    trimesh.creation.box(extents=(8.0, 8.0, 12.0)).export(path)
    return path


class Stack:
    """helixhost-sim + helixhost serve, each a subprocess in its own session, on free loopback ports."""

    def __init__(self, tmp: Path, profile: str = "helix-mini"):
        self.tmp = tmp
        self.profile = profile          # a machine name or a profile .yaml path (calibration writes to it)
        self.procs = ProcessGroup()
        self.url = None

    def start(self):
        modbus, inkjet, control, http = free_port(), free_port(), free_port(), free_port()
        sim_log = open(self.tmp / "sim.log", "w")
        sim = self.procs.start([sys.executable, "-m", "helixsim", "--modbus-port", str(modbus),
                                "--inkjet-port", str(inkjet), "--time-scale", str(TIME_SCALE),
                                "--control-port", str(control)],
                               stdout=subprocess.PIPE, stderr=sim_log, text=True)
        ready_line = self._read_ready(sim)
        ready = json.loads(ready_line)
        self.control_port = ready.get("control_port") or control
        inkjet_url = ready.get("inkjet_url") or f"socket://127.0.0.1:{inkjet}"
        data = self.tmp / "data"
        data.mkdir()
        cfg = self.tmp / "helixhost.yaml"
        cfg.write_text(
            "server:\n"
            f"  host: 127.0.0.1\n  port: {http}\n  api_key: {API_KEY}\n  data_dir: {data}\n"
            "  upload_limit_mb: 2\n  log_level: INFO\n"
            f"machine:\n  profile: {self.profile}\n"
            f"inkjet:\n  url: {inkjet_url}\n"
            f"drive:\n  url: tcp://127.0.0.1:{modbus}\n"
            "print:\n  workers: 1\n  lookahead_revs: 2\n"
            "  build_box_interlock: false\n")     # one daemon prints job after job for the browser tests
        self.cfg, self.http = cfg, http
        self.daemon_log = open(self.tmp / "daemon.log", "a")
        self.start_daemon()
        self.url = f"http://127.0.0.1:{http}/"
        return self

    def start_daemon(self):
        self.daemon = self.procs.start([sys.executable, "-m", "helixhost.cli", "serve", "--config", str(self.cfg)],
                                       stdout=self.daemon_log, stderr=subprocess.STDOUT)
        try:
            wait_port(self.http, timeout=30, proc=self.daemon)
        except Exception:
            raise AssertionError("daemon did not start:\n" + (self.tmp / "daemon.log").read_text()[-3000:])

    def stop_daemon(self):
        self.procs.stop(self.daemon)
        self.procs.procs.remove(self.daemon)

    def _read_ready(self, sim) -> str:
        result = {}

        def reader():
            result["line"] = sim.stdout.readline()
        t = threading.Thread(target=reader, daemon=True)
        t.start()
        t.join(30)
        line = result.get("line", "")
        if not line or '"ready"' not in line:
            raise AssertionError(f"helixhost-sim gave no ready line (got {line!r}):\n" +
                                 (self.tmp / "sim.log").read_text()[-3000:])
        return line

    def api(self, method: str, path: str, body=None, key: str = API_KEY):
        import urllib.request
        req = urllib.request.Request(self.url.rstrip("/") + path, method=method,
                                     data=None if body is None else json.dumps(body).encode(),
                                     headers={"X-Api-Key": key, "Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=10) as r:
            return json.loads(r.read() or b"null")

    def control(self, **op) -> dict:
        """One request on the simulator's control port (the driver's own status: tests/driver_record.py)."""
        import socket
        with socket.create_connection(("127.0.0.1", self.control_port), timeout=5) as c:
            c.sendall((json.dumps(op) + "\n").encode())
            buf = b""
            while not buf.endswith(b"\n"):
                chunk = c.recv(65536)
                if not chunk:
                    break
                buf += chunk
        return json.loads(buf)

    def stop(self):
        self.procs.stop_all()


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    reason = _daemon_missing()
    if reason:
        pytest.skip(reason)
    s = Stack(tmp_path_factory.mktemp("dash"))
    try:
        s.start()
        yield s
    finally:
        s.stop()


def _login(d, url, key=API_KEY):
    d.get(url)
    wait_for(lambda: visible(d, "login") or visible(d, "app"), what="page boot")
    if visible(d, "login"):
        box = d.find_element("id", "api-key")
        box.clear()
        box.send_keys(key)
        d.find_element("id", "btn-login").click()


def _status(d) -> dict:
    return d.execute_script("return window.helixDashboard.status") or {}


def _confirm(d):
    wait_for(lambda: d.execute_script("return document.getElementById('confirm-dialog').open"), what="confirm dialog")
    d.find_element("id", "confirm-ok").click()


def test_wrong_key_is_refused(stack):
    with chromium() as d:
        _login(d, stack.url, key="not-the-right-key")
        msg = wait_for(lambda: visible(d, "login-error") and text(d, "login-error"), what="refusal")
        assert "refused this API key" in msg and "api_key" in msg, msg
        assert not visible(d, "app")
        assert d.execute_script("return sessionStorage.getItem('helixhost.api_key')") is None
        screenshot(d, "e2e_wrong_key")


def test_print_from_the_browser(stack, tmp_path):
    stl = _box_stl(tmp_path / "dash_box.stl")
    with chromium() as d:
        try:
            _print_from_the_browser(d, stack, stl, tmp_path)
        except BaseException:
            screenshot(d, "e2e_FAILED")
            raise


def _print_from_the_browser(d, stack, stl, tmp_path):
    if True:
        _login(d, stack.url)
        wait_for(lambda: visible(d, "app"), what="dashboard after login")
        wait_for(lambda: d.execute_script("return window.helixDashboard.wsOpen"), timeout=15, what="WebSocket open")
        wait_for(lambda: _status(d).get("state"), what="first status")
        screenshot(d, "e2e_logged_in")

        # a file over the daemon's 2 MiB limit: refused, and the operator reads why next to the upload form
        big = tmp_path / "too_big.stl"
        big.write_bytes(b"solid x\n" + os.urandom(3 * 1024 * 1024))
        d.find_element("id", "file-input").send_keys(str(big))
        d.find_element("id", "btn-upload").click()
        msg = wait_for(lambda: d.execute_script(
            "const u = document.getElementById('upload-status');"
            "return u.classList.contains('bad') && !u.hidden ? u.textContent : null"), timeout=30, what="413 shown")
        assert "limit" in msg and "2" in msg and "upload_limit_mb" in msg, msg
        assert visible(d, "error-banner")
        screenshot(d, "e2e_upload_too_big")
        d.find_element("id", "error-close").click()

        # upload and queue
        d.find_element("id", "file-input").send_keys(str(stl))
        d.find_element("id", "btn-upload").click()
        wait_for(lambda: "Queued job" in (text(d, "upload-status") or ""), timeout=30,
                 what=f"job queued (upload status: {text(d, 'upload-status')!r})")
        li = wait_for(lambda: d.find_elements("css selector", "#job-list li[data-state=queued]"), timeout=15,
                      what="queued job in the list")[0]
        job_id = li.get_attribute("data-job-id")
        # its preview picture arrives (fetched with the key, shown as a blob URL)
        wait_for(lambda: d.execute_script(
            "const i = document.querySelector('#job-list li[data-job-id=\"' + arguments[0] + '\"] img');"
            "return i && i.complete && i.naturalWidth > 0", job_id), timeout=30, what="job preview image")
        screenshot(d, "e2e_queued")

        # start: progress moves and the arm turns
        d.find_element("css selector", f'#job-list li[data-job-id="{job_id}"] [data-action=start]').click()
        wait_for(lambda: _status(d).get("state") == "printing", timeout=60, what="printing state")
        p0 = wait_for(lambda: (_status(d).get("progress") or 0) > 0 and _status(d)["progress"], timeout=60,
                      what="progress > 0")
        a0 = float(d.find_element("id", "disk-canvas").get_attribute("data-arm-deg"))
        wait_for(lambda: (_status(d).get("progress") or 0) > p0, timeout=30, what="progress moving")
        wait_for(lambda: abs(float(d.find_element("id", "disk-canvas").get_attribute("data-arm-deg") or a0) - a0) > 1,
                 timeout=10, what="arm angle changing")
        wait_for(lambda: d.find_element("id", "disk-canvas").get_attribute("data-loaded") == "1", timeout=15,
                 what="live disk picture")
        assert text(d, "revolution") != "—"
        assert float(d.find_element("id", "buffer-gauge").get_attribute("data-fill") or -1) >= 0
        screenshot(d, "e2e_printing")

        # light: the live pictures are polled at about 1 Hz (never faster than ~2 Hz) while printing
        d.execute_script("performance.setResourceTimingBufferSize(100000); performance.clearResourceTimings();")
        window_s = 4.0
        time.sleep(window_s)
        n_disk, n_all = d.execute_script(
            "const e = performance.getEntriesByType('resource');"
            "return [e.filter(x => x.name.includes('/api/printer/live/disk.png')).length, e.length];")
        print(f"\ndashboard while printing: {n_disk / window_s:.2f} disk.png/s, {n_all / window_s:.2f} requests/s")
        assert 1 <= n_disk <= 2 * window_s + 1, n_disk

        # pause, resume
        wait_for(lambda: d.find_element("id", "btn-pause").is_enabled(), what="pause enabled")
        d.find_element("id", "btn-pause").click()
        wait_for(lambda: _status(d).get("state") == "paused", timeout=60, what="paused")
        screenshot(d, "e2e_paused")
        wait_for(lambda: d.find_element("id", "btn-resume").is_enabled(), what="resume enabled")
        d.find_element("id", "btn-resume").click()
        wait_for(lambda: _status(d).get("state") == "printing", timeout=60, what="printing again")
        p1 = _status(d).get("progress") or 0
        wait_for(lambda: (_status(d).get("progress") or 0) > p1, timeout=30, what="progress after resume")

        # the phone layout with a print running
        d.execute_cdp_cmd("Emulation.setDeviceMetricsOverride",
                          {"width": PHONE[0], "height": PHONE[1], "deviceScaleFactor": 3, "mobile": True})
        time.sleep(0.5)
        assert horizontal_overflow(d) == []
        screenshot(d, "e2e_phone_printing")
        d.execute_cdp_cmd("Emulation.setDeviceMetricsOverride",
                          {"width": 1280, "height": 900, "deviceScaleFactor": 1, "mobile": False})

        # abort asks first; cancelling keeps printing
        d.find_element("id", "btn-abort").click()
        wait_for(lambda: d.execute_script("return document.getElementById('confirm-dialog').open"), what="confirm")
        screenshot(d, "e2e_abort_confirm")
        d.find_element("id", "confirm-cancel").click()
        time.sleep(0.5)
        assert _status(d).get("state") == "printing"
        d.find_element("id", "btn-abort").click()
        _confirm(d)
        wait_for(lambda: _status(d).get("state") not in ("printing", "paused", "pausing", "aborting"), timeout=60,
                 what="print stopped after abort")
        # it shows up in the history as aborted
        wait_for(lambda: "aborted" in (text(d, "history") or ""), timeout=20, what="aborted job in history")
        # log lines arrived and the tail stays bounded
        n = d.execute_script("return document.getElementById('log').childNodes.length")
        assert 0 < n <= 300
        screenshot(d, "e2e_aborted")
        errs = console_errors(d)
        assert not [e for e in errs if "Uncaught" in e], errs
        # the driver's own record: paused, resumed and aborted, every line up to the last fired fired once
        reports = [json.loads(e["message"]) for e in stack.api("GET", "/api/history?limit=500")["events"]
                   if e["kind"] == "report" and str(e.get("job_id")) == str(job_id)]
        assert reports, f"no report of job {job_id} in /api/history"
        last = assert_fired_prefix(stack, reports[0]["first_line"], job_id=int(job_id))
        assert last == reports[0]["last_fired"] < reports[0]["last_line"], (last, reports[0])

        # log out: back to the login, key forgotten
        d.find_element("id", "btn-logout").click()
        wait_for(lambda: visible(d, "login"), what="login after logout")
        assert d.execute_script("return sessionStorage.getItem('helixhost.api_key')") is None


def test_emergency_stop_and_reset(stack):
    """E-STOP asks first, stops the print, says so in the banner; Reset makes the printer ready again."""
    job = stack.api("POST", "/api/jobs", {"file": "builtin:propeller", "name": "estop-propeller"})["job"]
    with chromium() as d:
        _login(d, stack.url)
        wait_for(lambda: d.execute_script("return window.helixDashboard.wsOpen"), timeout=15, what="WebSocket open")
        btn = wait_for(lambda: d.find_elements("css selector", f'#job-list li[data-job-id="{job["id"]}"] [data-action=start]'),
                       timeout=15, what="propeller job listed")[0]
        wait_for(lambda: btn.is_enabled(), timeout=15, what="start enabled (printer idle)")
        btn.click()
        wait_for(lambda: _status(d).get("state") == "printing", timeout=90, what="printing the propeller")
        d.find_element("id", "btn-estop").click()
        wait_for(lambda: d.execute_script("return document.getElementById('confirm-dialog').open"), what="confirm")
        assert "EMERGENCY" in text(d, "confirm-title")
        screenshot(d, "e2e_estop_confirm")
        d.find_element("id", "confirm-ok").click()
        wait_for(lambda: _status(d).get("state") == "estop", timeout=30, what="estop state")
        assert visible(d, "error-banner")
        wait_for(lambda: visible(d, "btn-reset"), what="reset button")
        assert d.find_element("id", "btn-abort").get_attribute("disabled") is not None
        screenshot(d, "e2e_estop")
        d.find_element("id", "btn-reset").click()
        _confirm(d)
        wait_for(lambda: _status(d).get("state") == "idle", timeout=30, what="idle after reset")
        wait_for(lambda: not visible(d, "btn-reset"), what="reset button hidden")
        job_after = stack.api("GET", f"/api/jobs/{job['id']}")["job"]
        assert job_after["state"] in ("aborted", "failed", "interrupted"), job_after
        # the driver's own record: stopped part way (perhaps before the first line), each line up to its
        # last fired fired once
        reports = [json.loads(e["message"]) for e in stack.api("GET", "/api/history?limit=500")["events"]
                   if e["kind"] == "report" and str(e.get("job_id")) == str(job["id"])]
        assert reports, f"no report of job {job['id']} in /api/history"
        last = assert_fired_prefix(stack, reports[0]["first_line"], job_id=job["id"], may_be_empty=True)
        assert last < reports[0]["last_line"] and last == (reports[0]["last_fired"] if reports[0]["last_fired"]
                                                            is not None else reports[0]["first_line"] - 1), reports[0]


def test_reconnects_after_the_daemon_restarts(stack):
    """The daemon goes away: a visible 'disconnected' banner; it comes back: live again, without a reload."""
    with chromium() as d:
        _login(d, stack.url)
        wait_for(lambda: d.execute_script("return window.helixDashboard.wsOpen"), timeout=15, what="WebSocket open")
        stack.stop_daemon()
        banner = wait_for(lambda: visible(d, "ws-banner") and text(d, "ws-banner"), timeout=15, what="disconnected banner")
        assert "Disconnected" in banner and "Reconnecting" in banner, banner
        assert text(d, "conn") == "disconnected"
        screenshot(d, "e2e_disconnected")
        stack.start_daemon()
        wait_for(lambda: d.execute_script("return window.helixDashboard.wsOpen"), timeout=30, what="reconnected")
        wait_for(lambda: not visible(d, "ws-banner"), what="banner gone")
        assert text(d, "conn") == "live"
        assert visible(d, "app"), "still logged in after the reconnect"


def test_roles_audit_view_and_no_key_in_any_url(stack):
    """A viewer key: role shown, no upload form, no audit; the WebSocket URL carries a one-shot token, never
    the key (and the daemon's log never shows the viewer key); an admin key sees the audit trail."""
    r = subprocess.run([sys.executable, "-m", "helixhost.cli", "keys", "--config", str(stack.cfg), "add",
                        "floor-screen", "--role", "viewer", "--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    viewer = json.loads(r.stdout)["key"]
    with chromium() as d:
        _login(d, stack.url, key=viewer)
        wait_for(lambda: d.execute_script("return window.helixDashboard.wsOpen"), timeout=15, what="WebSocket open")
        wait_for(lambda: visible(d, "whoami"), what="role shown")
        assert text(d, "whoami") == "floor-screen · viewer"
        assert not visible(d, "upload-form") and not visible(d, "card-audit")
        assert visible(d, "btn-estop")                       # every role may stop the machine
        url = d.execute_script("return window.helixDashboard.ws.url")
        assert "token=" in url and viewer not in url and "api_key" not in url, url
        screenshot(d, "e2e_viewer")
        d.find_element("id", "btn-logout").click()
        wait_for(lambda: visible(d, "login"), what="login after logout")
        stack.api("POST", "/api/jobs", {"file": "builtin:propeller", "name": "audited"})     # the admin key
        _login(d, stack.url)
        wait_for(lambda: visible(d, "card-audit"), what="audit trail for admin")
        rows = wait_for(lambda: d.find_elements("css selector", "#audit tbody tr"), what="audit rows")
        assert any("POST /api/jobs" in row.text and "legacy (admin)" in row.text for row in rows)
        assert text(d, "whoami") == "legacy · admin"
        screenshot(d, "e2e_admin_audit")
    log = (stack.tmp / "data" / "helixhost.log")
    logs = log.read_text() if log.exists() else ""
    logs += (stack.tmp / "daemon.log").read_text()
    assert viewer not in logs and API_KEY not in logs.split("generated a new API key")[0]
