"""Seeded chaos suite: whole prints on the simulator with faults at the worst moments, judged by the driver.

    python bench/chaos.py --scenarios N --seed S [--time-scale X] [--height-mm H] [--out DIR]
    python bench/chaos.py --only "daemon_kill@mid+daemon_kill@recovery" [--only ...]
    python bench/chaos.py --list
    python bench/chaos.py --scenarios 200 --seed 1 --parallel 2 [--start K]

Every scenario is a whole small print (the built-in propeller cut to ``--height-mm`` on helix-mini) against
real processes on loopback: ``helixhost-sim`` (drive on Modbus TCP, inkjet driver on TCP, control port,
``--record``), the daemon ``helixhost serve`` in its own process group (so it and its pipeline workers can be
SIGKILLed), and, between them on the inkjet link, the harness's frame-aware proxy (``_chaos_proxy``). A
scenario drawing a pty-only fault (``serial_unplug``) runs in *pty mode* instead: the simulator serves the inkjet
driver on a pseudo-terminal (``--inkjet-pty --inkjet-link <workdir>/ttyHELIX``, the link path kept by the
simulator as udev keeps ``/dev/serial/by-id/...``), the daemon's inkjet port is that path, and there is no
proxy (its faults are never drawn with a pty-only one). A
schedule drawn from ``random.Random(seed + i)`` picks one or two faults of the registry (``_chaos_faults``)
and the moment of each: idle, the tile upload, the pre-fill, the ramp, mid-print, a pause, a resume, the
recovery after a SIGKILL, the last revolution (seen from the daemon's API and the job's state). When a
job stops, the harness acts as the operator: it checks the machine is stopped (from the simulator), that the
reason names the fault, then resets / resumes / starts it again through the API.

The invariant, after every scenario, from the simulated driver's own record (never the host's report):
every line of the job fired exactly once (after the operator's resumes), no line fired twice; the arm never
moved longer than the drive's watchdog + its quick-stop ramp with the host silent (the sim drive's own
``silence`` record); the job store passes ``PRAGMA integrity_check`` and reads back (job, history, journal).

``--parallel N`` runs N scenarios at once (each its own workdir, ports and processes; rows printed in
scenario order); ``--start K`` begins at scenario index K of the ``--scenarios N`` run (same seeds and
schedules as in the whole run), so a long run can be split or resumed.

One table row per scenario; the LAST line is one JSON object: scenarios, passed, lines_fired_twice,
lines_missing, unsafe_states, outcomes (count per outcome), seconds (wall), findings, seconds per scenario,
the machine.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import signal
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from _machine_info import machine_info  # noqa: E402
from _chaos_faults import FAULTS, MOMENTS  # noqa: E402
from _chaos_proxy import ChaosProxy  # noqa: E402
from _rig import KEY, PY, Http, free_port, sim_control, small_part_stl  # noqa: E402,F401 (KEY: the daemons' key)

TERMINAL = ("completed", "aborted")
CLOCK_HOOK = '''import os, time
_f = os.environ.get("HELIXCHAOS_CLOCK_FILE")
if _f:
    _real, _st = time.time, [0.0, -1.0]
    def _time():
        now = time.monotonic()
        if now - _st[1] > 0.05:
            _st[1] = now
            try:
                _st[0] = float(open(_f).read() or 0)
            except (OSError, ValueError):
                pass
        return _real() + _st[0]
    time.time = _time
'''


def schedule_mode(schedule: list) -> str:
    """The inkjet transport a schedule needs: "pty" when one of its faults works only there, else "tcp"."""
    return "pty" if any("tcp" not in FAULTS[it["fault"]].modes for it in schedule) else "tcp"


# ---------------------------------------------------------------------------------------------- the job
def make_job_stl(path: Path, height_mm: float) -> Path:
    """The built-in propeller of helix-mini cut to its lowest ``height_mm`` (a few revolutions)."""
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(small_part_stl("helix-mini", height_mm))
    return path


Api = Http          # the daemon's HTTP API as the operator's client


# ---------------------------------------------------------------------------------------------- one scenario
class Scenario:
    """One print with its fault schedule: ``run() -> row`` (dict). Every process it starts is stopped by pid
    (process group) before ``run`` returns."""

    def __init__(self, index: int, schedule: list, workdir: Path, stl: Path, time_scale: float,
                 expect: dict | None, seed_rng: random.Random, timeout_s: float = 100.0, sim_args=()):
        self.index, self.schedule, self.dir, self.stl = index, schedule, workdir, stl
        self.time_scale, self.expect, self.rng, self.timeout_s = time_scale, expect, seed_rng, timeout_s
        self.sim_args = tuple(sim_args)
        self.mode = schedule_mode(schedule)         # "tcp": driver on TCP behind the proxy; "pty": on a pty
        self.link_path = self.dir / "ttyHELIX"
        self.data_dir = self.dir / "data"
        self.db_path = self.data_dir / "helixhost.db"
        self.clock_file = self.dir / "clock_offset"
        self.daemons: list[subprocess.Popen] = []
        self.daemon: subprocess.Popen | None = None
        self.sim: subprocess.Popen | None = None
        self.proxy: ChaosProxy | None = None
        self.cleanups: list = []
        self.fired: list[dict] = []
        self.notes: list[str] = []
        self.findings: list[str] = []
        self.unsafe = 0
        self.restart_at: float | None = None
        self.last_pr: dict | None = None

    # -------------------------------------------------------------- processes
    def start_sim(self):
        self.modbus_port, self.control_port = free_port(), free_port()
        if self.mode == "pty":
            self.inkjet_port = None
            ink = ["--inkjet-pty", "--inkjet-link", str(self.link_path)]
        else:
            self.inkjet_port = free_port()
            ink = ["--inkjet-port", str(self.inkjet_port)]
        rec = self.dir / "rec"
        self.sim = subprocess.Popen([PY, "-m", "helixsim", "--modbus-port", str(self.modbus_port),
                                     *ink, "--control-port", str(self.control_port),
                                     "--time-scale", str(self.time_scale), "--record", str(rec), *self.sim_args],
                                    stdout=subprocess.PIPE, stderr=open(self.dir / "sim.err", "ab"), text=True,
                                    start_new_session=True)
        line = self.sim.stdout.readline()
        if not line:
            raise RuntimeError(f"helixhost-sim exited ({self.sim.wait()}) before it was ready; see {self.dir}/sim.err")
        self.ready = json.loads(line)

    def control(self, **op) -> dict:
        return sim_control(self.control_port, **op)

    def sim_op(self, op: str, **kw) -> dict:
        """A control op of the simulator (reboot, unplug), not an injected fault."""
        ans = self.control(op=op, **kw)
        if not ans.get("ok"):
            raise RuntimeError(f"sim op {op}: {ans.get('error')}")
        return {k: v for k, v in (ans.get("result") or {}).items() if k != "t_wall"}

    def sim_inject(self, target: str, fault: str, **kw) -> dict:
        ans = self.control(op="inject", target=target, fault=fault, **kw)
        if not ans.get("ok"):
            raise RuntimeError(f"sim inject {target}/{fault}: {ans.get('error')}")
        return {k: v for k, v in (ans.get("result") or {}).items() if k != "t_wall"}

    def write_config(self):
        import yaml
        self.port = free_port()
        ink_url = str(self.link_path) if self.mode == "pty" else f"socket://127.0.0.1:{self.proxy.port}"
        cfg = {"server": {"port": self.port, "data_dir": str(self.data_dir), "log_file": "", "api_key": KEY},
               "machine": {"profile": "helix-mini"},
               "inkjet": {"url": ink_url},
               "drive": {"url": f"tcp://127.0.0.1:{self.modbus_port}", "map": "generic-cia402", "poll_hz": 50},
               "print": {"lookahead_revs": 3, "workers": 2, "sync_tolerance_lines": 8, "prefill_lines": 2000,
                         "accel_rps2": 2.0, "speed_margin": 0.8}}
        self.cfg = self.dir / "helixhost.yaml"
        self.cfg.write_text(yaml.safe_dump(cfg))
        hook = self.dir / "hook"
        hook.mkdir(exist_ok=True)
        (hook / "sitecustomize.py").write_text(CLOCK_HOOK)
        self.clock_file.write_text("0")
        self.api = Api(self.port)

    def start_daemon(self):
        env = dict(os.environ, HELIXCHAOS_CLOCK_FILE=str(self.clock_file),
                   PYTHONPATH=os.pathsep.join([str(self.dir / "hook"), *filter(None, [os.environ.get("PYTHONPATH")])]))
        n = len(self.daemons) + 1
        p = subprocess.Popen([PY, "-m", "helixhost.cli", "serve", "--config", str(self.cfg)], env=env,
                             stdout=open(self.dir / f"daemon{n}.log", "ab"),
                             stderr=open(self.dir / f"daemon{n}.err", "ab"), start_new_session=True)
        self.daemons.append(p)
        self.daemon = p
        return p

    def daemon_pid(self):
        return self.daemon.pid if self.daemon is not None and self.daemon.poll() is None else None

    def daemon_children(self) -> set:
        """Pids of the daemon's pipeline workers (its children that run multiprocessing)."""
        pid = self.daemon_pid()
        out = set()
        if pid is None:
            return out
        for d in Path("/proc").iterdir():
            if not d.name.isdigit():
                continue
            try:
                raw = (d / "stat").read_text()
                ppid = int(raw[raw.rindex(")") + 2:].split()[1])
                if ppid == pid and b"multiprocessing" in (d / "cmdline").read_bytes():
                    out.add(int(d.name))
            except (OSError, ValueError):
                continue
        return out

    def kill_daemon(self, restart_after_s: float = 1.5) -> dict:
        p = self.daemon
        if p is None or p.poll() is not None:
            return {"skipped": "no daemon running"}
        _killpg(p.pid, signal.SIGKILL)
        p.wait(10)
        self.daemon = None
        self.restart_at = time.monotonic() + restart_after_s
        return {"pid": p.pid, "restart_after_s": restart_after_s}

    def step_clock(self, step: float) -> dict:
        cur = float(self.clock_file.read_text() or 0)
        self.clock_file.write_text(repr(cur + step))
        return {"step_s": step}

    def on_cleanup(self, fn):
        self.cleanups.append(fn)

    def stop_all(self):
        for fn in self.cleanups:
            try:
                fn()
            except Exception:
                pass
        for p in reversed(self.daemons):
            if p.poll() is None:
                _killpg(p.pid, signal.SIGTERM)
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    pass
            _killpg(p.pid, signal.SIGKILL)        # the group: pipeline workers a SIGKILL left behind
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                pass
        if self.proxy is not None:
            self.proxy.stop()
        if self.sim is not None:
            if self.sim.poll() is None:
                _killpg(self.sim.pid, signal.SIGTERM)
                try:
                    self.sim.wait(15)
                except subprocess.TimeoutExpired:
                    pass
            _killpg(self.sim.pid, signal.SIGKILL)
            try:
                self.sim.wait(5)
            except subprocess.TimeoutExpired:
                pass

    # -------------------------------------------------------------- the print
    def printer(self):
        code, st = self.api.call("GET", "/api/printer", timeout=3.0)
        return st if code == 200 else None

    def job(self):
        code, j = self.api.call("GET", f"/api/jobs/{self.jid}", timeout=3.0)
        return j.get("job") if code == 200 else None

    def moment_now(self, pr: dict | None) -> str | None:
        """Which moment of the print this is, from the daemon's own status."""
        if pr is None:
            return None
        state, last = pr.get("state"), pr.get("last_fired")
        first, lastl, L = self.expect["first_line"], self.expect["last_line"], self.expect["L"]
        if state == "starting":
            ts = (pr.get("tile") or {}).get("state")
            return "tile" if ts == "uploading" else "prefill" if ts not in (None, "none") else "preparing"
        if state == "printing" and last is not None and last >= first:
            if last >= lastl - L:
                return "last_rev"
            if last < first + L // 2 or (pr.get("speed_rps") or 0) < 0.95 * self.expect["rps"]:
                return "ramp"
            return "mid"
        return None

    def fire(self, item: dict, moment: str) -> None:
        f = FAULTS[item["fault"]]
        t = time.monotonic()
        try:
            detail = f.apply(self, self.rng)
        except Exception as e:
            detail = {"error": f"{type(e).__name__}: {e}"}
            self.findings.append(f"fault {f.name} could not be applied: {detail['error']}")
        item.update(fired_at=round(t - self.t0, 2), seen=moment, detail=detail, t=t)
        self.fired.append(item)
        lf = (self.last_pr or {}).get("last_fired")
        getattr(self, "watch", []).append({"t": t, "last": lf if lf is not None else -1})

    def check_safe(self, why: str) -> None:
        """The machine is stopped (asked of the simulator, not the host): within the drive's watchdog and its
        quick-stop ramp the arm is at rest and the driver fires no more lines."""
        s0 = self.control(op="status")
        drv = s0["drive"]
        allow = drv["comm_timeout_s"] + self.expect["rps"] / drv["quick_stop_decel_rps2"] / self.time_scale + 0.5
        t_end = time.monotonic() + allow
        while True:
            s1 = self.control(op="status")
            time.sleep(0.25)
            s2 = self.control(op="status")
            v = abs(s2["drive"]["velocity_rps"])
            if v <= 1e-3 and s2["inkjet"]["last_fired"] == s1["inkjet"]["last_fired"]:
                return
            if time.monotonic() > t_end:
                self.unsafe += 1
                self.findings.append(f"UNSAFE {allow:.1f} s after the stop ({why}): arm at {v:.4f} rps, driver "
                                     f"last_fired {s1['inkjet']['last_fired']} -> {s2['inkjet']['last_fired']}")
                return

    def names_fault(self, reason: str) -> bool:
        r = (reason or "").lower()
        return any(w in r for it in self.fired for w in FAULTS[it["fault"]].words)

    def post(self, path: str, wait: bool = True):
        """An operator's POST; ``wait=False``: in a thread (start/resume answer only once streaming), so the
        harness keeps watching (and striking) meanwhile. Every action and its answer go into the row."""
        act = {"t": round(time.monotonic() - self.t0, 2), "post": path}
        self.actions.append(act)

        def do():
            code, ans = self.api.call("POST", path, timeout=60)
            act["code"] = code
            if code != 200:
                # an answer without an error (202: accepted) has no message to show: "" (not None[:160])
                err = (ans.get("error") or {}) if isinstance(ans, dict) else {}
                act["answer"] = str(err.get("message") or (ans.get("message") if isinstance(ans, dict) else ans)
                                    or "")[:160]
            return code
        if wait:
            return do()
        import threading
        th = threading.Thread(target=do, daemon=True)
        th.start()
        return act

    def operate(self) -> dict:
        """Start the job, fire the schedule, act as the operator on every stop, until completed (or timeout)."""
        pending = sorted(self.schedule, key=lambda it: MOMENTS.index(it["moment"]))
        first, lines = self.expect["first_line"], self.expect["lines"]
        pause_frac = self.rng.uniform(0.3, 0.55)
        mid_frac = self.rng.uniform(0.25, 0.7)
        hold_until = None                   # the harness holds a pause it made until then
        harness_pause = None                # "pause" | "resume" | None: the harness's own pause step
        stopped = None                      # (time, reason) of the current unplanned stop
        stops, resumes = [], 0
        rec_kill = any(it["fault"] == "daemon_kill" and it["moment"] != "recovery" for it in pending)
        rec_at = None
        self.actions = []
        self.watch = watch = []             # per fault fired: the time until the print went on past it
        for it in [it for it in pending if it["moment"] == "idle"]:
            self.fire(it, "idle")
            pending.remove(it)
            time.sleep(0.3)
        started = None
        t_end = time.monotonic() + self.timeout_s
        job = pr = None
        while time.monotonic() < t_end:
            if self.daemon is None and self.restart_at is not None and time.monotonic() >= self.restart_at:
                self.restart_at = None
                self.start_daemon()
                rec_at = None
            pr = self.printer()
            job = self.job() if pr is not None else None
            now = time.monotonic()
            if pr is not None:
                self.last_pr = pr
            if pr is None or job is None:
                time.sleep(0.02)
                continue
            js, ps = job["state"], pr.get("state")
            last = pr.get("last_fired")
            if js == "queued" and (started is None or "code" in started):
                # not started yet, or the daemon died before the job was printing: the operator starts it
                # (error: a start the drive stopped before anything fired leaves the job queued, printer error)
                if ps in ("idle", "error") and (pr.get("connection") or {}).get("connected") is not False:
                    if started is not None and started.get("code") not in (None, 200, 202, 409, 503):
                        return {"outcome": f"start refused: HTTP {started.get('code')} {started.get('answer')}"}
                    started = self.post(f"/api/jobs/{self.jid}/start", wait=False)
                time.sleep(0.02)
                continue
            if started is None:
                started = {"code": 200}
            if harness_pause == "resuming" and "code" in self.actions[-1] and \
                    now - self.t0 - self.actions[-1]["t"] > 0.5:
                harness_pause = None        # the harness's resume has answered (a refusal shows as a stop)
            for w in watch:
                if "recover_s" not in w and ps == "printing" and last is not None and last > w["last"] + 200:
                    w["recover_s"] = round(now - w["t"], 2)
            if js == "completed":
                rs = [w.get("recover_s", round(now - w["t"], 2)) for w in watch]
                return {"outcome": "completed" if not stops else "resumed", "stops": stops, "resumes": resumes,
                        "recover_s": max(rs) if rs else None}
            if js == "aborted":
                return {"outcome": f"aborted: {job.get('message')}", "stops": stops, "resumes": resumes}
            m = self.moment_now(pr)
            if m == "mid" and last is not None and (last - first) / lines < mid_frac:
                m = "ramp+"                  # printing at speed, not yet at the drawn mid point
            nxt = pending[0] if pending else None
            # ---- the moments the harness makes: pause, resume, recovery
            if nxt is not None and nxt["moment"] in ("pause", "resume") and harness_pause is None \
                    and stopped is None and ps == "printing" and last is not None \
                    and (last - first) / lines >= pause_frac:
                if self.post(f"/api/jobs/{self.jid}/pause") == 200:
                    harness_pause = nxt["moment"]
                continue
            if harness_pause in ("pause", "resume") and js == "paused" and ps == "paused" and hold_until is None:
                if harness_pause == "pause":
                    for it in [it for it in pending if it["moment"] == "pause"]:
                        self.fire(it, "pause")
                        pending.remove(it)
                    hold_until = now + 1.0
                else:
                    self.post(f"/api/jobs/{self.jid}/resume", wait=False)
                    time.sleep(self.rng.uniform(0.05, 0.6))
                    for it in [it for it in pending if it["moment"] == "resume"]:
                        self.fire(it, "resume")
                        pending.remove(it)
                    harness_pause = "resuming"
                continue
            if hold_until is not None and now >= hold_until:
                hold_until, harness_pause = None, "resuming"
                self.post(f"/api/jobs/{self.jid}/resume", wait=False)
                continue
            if nxt is not None and nxt["moment"] == "recovery":
                if not rec_kill and m in ("mid", "last_rev"):
                    rec_kill = True
                    self.fire({"fault": "daemon_kill", "moment": "mid", "implicit": True}, m)
                    continue
                if rec_kill and self.daemon is not None and self.restart_at is None and \
                        any(it["fault"] == "daemon_kill" for it in self.fired):
                    rec_at = rec_at or now + self.rng.uniform(0.0, 1.0)
                    if now >= rec_at:
                        for it in [it for it in pending if it["moment"] == "recovery"]:
                            self.fire(it, f"recovery ({ps})")
                            pending.remove(it)
                    continue
            # ---- the moments the print passes by itself
            if nxt is not None and m in MOMENTS and MOMENTS.index(m) >= MOMENTS.index(nxt["moment"]) \
                    and nxt["moment"] not in ("pause", "resume", "recovery"):
                for k, it in enumerate([it for it in pending if it["moment"] == nxt["moment"]]):
                    if k:
                        time.sleep(self.rng.uniform(0.0, 0.4))
                    self.fire(it, m)
                    pending.remove(it)
                continue
            # ---- a stop: safe? reason named? then the operator resets and resumes
            unplanned = js in ("failed", "interrupted") or (js == "paused" and harness_pause is None) \
                or (ps in ("error", "estop") and js != "printing") or (js == "queued" and stopped is not None)
            if unplanned and self.restart_at is None and self.daemon is not None:
                if stopped is None:
                    reason = job.get("message") or pr.get("message") or ""
                    stopped = (now, reason)
                    stops.append({"state": js, "printer": ps, "reason": reason[:200]})
                    self.check_safe(f"job {js}: {reason[:80]}")
                    import re
                    if re.fullmatch(r"paused after line -?\d+", reason.strip()):
                        # the harness's own pause, whose resume did not go through: say what it answered
                        ans = [a for a in self.actions if a["post"].endswith("/resume")]
                        said = (ans[-1].get("answer") if ans else "") or ""
                        if ans and ans[-1].get("code") == 409 and self.fired and self.names_fault(said):
                            # refused for the fault struck while paused (a drive fault to reset): expected,
                            # the operator's reset and resume below follow
                            self.notes.append(f"resume refused, naming the fault: {said[:160]}")
                            continue
                        self.findings.append(f"the harness's resume did not resume: HTTP {ans[-1].get('code') if ans else '?'} "
                                             f"{(ans[-1].get('answer') if ans else '') or ''}"[:220])
                    elif self.fired and not self.names_fault(reason):
                        self.findings.append(f"stop reason does not name the fault: {reason[:160]!r}")
                    continue
                if js == "failed":
                    return {"outcome": "failed, not resumable", "stops": stops, "resumes": resumes}
                if now - stopped[0] < 1.0 or self.actions and "code" not in self.actions[-1]:
                    time.sleep(0.05)
                    continue
                if ps in ("error", "estop") or (pr.get("drive") or {}).get("fault"):
                    self.post("/api/printer/reset")
                    continue
                if js == "paused" and ps == "paused":
                    code = self.post(f"/api/jobs/{self.jid}/resume")
                elif js in ("interrupted", "queued") and ps == "idle":    # queued: stopped before anything fired
                    code = self.post(f"/api/jobs/{self.jid}/start")
                elif js == "paused" and ps == "idle" and pr.get("job_id") in (None, self.jid) \
                        and now - stopped[0] > 6.0:
                    return {"outcome": "stuck: job paused, printer idle", "stops": stops, "resumes": resumes}
                else:
                    time.sleep(0.1)
                    continue
                if code in (200, 202):          # 202: accepted, the print engine still starting it
                    resumes += 1
                    stopped = None
                else:
                    stopped = (time.monotonic() - 0.5, stopped[1])     # again in 0.5 s
                refused = [a for a in self.actions[-6:] if a.get("code") not in (None, 200)]
                if resumes > 8 or len(refused) >= 6:
                    return {"outcome": "gave up after 8 resumes" if resumes > 8 else "stuck: resume refused",
                            "stops": stops, "resumes": resumes,
                            "last_answer": (refused[-1].get("answer") if refused else None)}
                continue
            time.sleep(0.02)
        return {"outcome": f"timeout: job {(job or {}).get('state')}, printer {(pr or {}).get('state')}",
                "stops": stops, "resumes": resumes}

    # -------------------------------------------------------------- judging
    def judge_driver(self) -> dict:
        st = self.control(op="status")
        ink, drv = st["inkjet"], st["drive"]
        counts = count_lines(ink, self.expect["first_line"], self.expect["last_line"])
        if counts.pop("truncated"):
            self.findings.append(f"the driver's record has {ink['record']['ranges_count']} ranges (only 64 shown)")
        # the arm and the host's silence, from the drive's own record
        sil = drv.get("silence") or {}
        # + 0.5 s: the sim's own 20 ms watchdog loop on a loaded 2-core machine (load 10) lags by that much
        allowed = drv["comm_timeout_s"] + self.expect["rps"] / drv["quick_stop_decel_rps2"] / self.time_scale + 0.5
        moving_silent = float(sil.get("max_moving_silent_s", 0.0))
        if "max_moving_silent_s" not in sil:
            self.findings.append("the sim drive has no silence record (older simulator)")
        elif moving_silent > allowed:
            self.unsafe += 1
            self.findings.append(f"UNSAFE: the arm moved {moving_silent:.2f} s with the host silent "
                                 f"(watchdog {drv['comm_timeout_s']} s + stop ramp: {allowed:.2f} s allowed)")
        out = {**counts, "moving_silent_s": round(moving_silent, 2)}
        cable = st.get("inkjet_cable")
        if cable is not None:                   # pty mode: the simulator's own count of cable pulls
            out["cable"] = {k: cable.get(k) for k in ("unplugs", "replugs", "unplugged", "path")}
        return out

    def judge_store(self) -> dict:
        out = {"integrity": None, "job_state": None, "events": 0, "journal": None}
        try:
            c = sqlite3.connect(f"file:{self.db_path}?mode=ro", uri=True, timeout=10)
            out["integrity"] = c.execute("PRAGMA integrity_check").fetchone()[0]
            c.close()
        except sqlite3.Error as e:
            out["integrity"] = f"error: {e}"
        from helixhost.host.store import JobStore
        try:
            s = JobStore(self.db_path, files_dir=self.data_dir / "files")
            try:
                jobs = s.list_jobs()
                j = s.get_job(self.jid)
                out.update(job_state=j["state"], jobs=len(jobs), events=len(s.events(self.jid, limit=10000)),
                           journal=s.journal_read(self.jid), history=len(s.history(limit=1000)),
                           file_ok=s.file_path(j["file"]).is_file())
            finally:
                s.close()
        except Exception as e:
            out["read_error"] = f"{type(e).__name__}: {e}"
        if out["integrity"] != "ok":
            self.findings.append(f"store integrity_check: {out['integrity']}")
        if out.get("read_error"):
            self.findings.append(f"the job store does not read back: {out['read_error']}")
        elif out["events"] == 0:
            self.findings.append("the job's history is empty")
        return out

    # -------------------------------------------------------------- all of it
    def run(self) -> dict:
        t0 = self.t0 = time.monotonic()
        self.dir.mkdir(parents=True, exist_ok=True)
        row = {"index": self.index, "faults": "+".join(f"{it['fault']}@{it['moment']}" for it in self.schedule),
               "mode": self.mode}
        try:
            self.start_sim()
            if self.mode == "tcp":
                self.proxy = ChaosProxy(self.inkjet_port)
                self.proxy.start()
            self.write_config()
            self.start_daemon()
            t_wait = time.monotonic() + 60
            while self.printer() is None:
                if time.monotonic() > t_wait or self.daemon.poll() is not None:
                    raise RuntimeError(f"the daemon did not answer within 60 s; see {self.dir}/daemon1.err")
                time.sleep(0.1)
            name = self.api.upload("chaos.stl", self.stl.read_bytes())
            code, ans = self.api.call("POST", "/api/jobs", {"file": name})
            self.jid = ans["job"]["id"]
            res = self.operate()
            row.update(res)
            # settle: let a restart finish before judging (the driver's record keeps what fired)
            drv = self.judge_driver()
            row.update(drv)
        except Exception as e:
            import traceback
            row.setdefault("outcome", f"harness error: {type(e).__name__}: {e}")
            row["traceback"] = traceback.format_exc()[-1500:]
            drv = None
        finally:
            self.stop_all()
        if getattr(self, "jid", None) is not None:
            row["store"] = self.judge_store()
        row["fired"] = [{k: v for k, v in it.items() if k != "t"} for it in self.fired]
        row["actions"] = getattr(self, "actions", [])
        row["proxy"] = dict(self.proxy.stats) if self.proxy is not None else None
        row["unsafe"] = self.unsafe
        row["seconds"] = round(time.monotonic() - t0, 1)
        ok = drv is not None and row.get("outcome") in ("completed", "resumed") and drv["twice"] == 0 \
            and drv["missing"] == 0 and drv["extra"] == 0 and self.unsafe == 0 \
            and (row.get("store") or {}).get("integrity") == "ok" and not (row.get("store") or {}).get("read_error") \
            and (row.get("store") or {}).get("job_state") == "completed" \
            and not [f for f in self.findings if f.startswith(("store", "the job", "stop reason"))]
        row["passed"] = bool(ok)
        row["findings"] = self.findings
        row["notes"] = self.notes
        return row


def count_lines(ink: dict, a: int, b: int) -> dict:
    """Lines a..b of the job against the simulated driver's own status (``ink``: its ``lines_fired_twice`` and
    ``record``): fired once, twice, missing, fired outside the job; ``truncated``: more ranges than shown."""
    rec = ink["record"]
    covered = outside = 0
    for lo, hi in rec["ranges"]:
        c = max(0, min(hi, b) - max(lo, a) + 1)
        covered += c
        outside += (hi - lo + 1) - c
    twice = max(int(ink["lines_fired_twice"]), int(rec["fired_twice"]), int(rec["firings"]) - int(rec["lines"]))
    return {"once": covered - min(covered, twice), "twice": twice, "missing": (b - a + 1) - covered,
            "extra": outside, "firings": int(rec["firings"]), "record_job": rec["job_id"],
            "truncated": rec["ranges_count"] > len(rec["ranges"])}


def _killpg(pid: int, sig) -> None:
    try:
        os.killpg(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


# ---------------------------------------------------------------------------------------------- schedules
def available_faults(probe: Scenario | None = None) -> tuple[dict, dict]:
    """({name: Fault} usable in this build, {name: why not}); asks a live simulator which faults it knows."""
    known = {}
    if probe is not None:
        for target in ("drive", "inkjet"):
            ans = probe.control(op="inject", target=target, fault="__chaos_probe__")
            err = str(ans.get("error", ""))
            known[target] = set(x.strip() for x in err.split("known:", 1)[1].split(",")) if "known:" in err else set()
        err = str(probe.control(op="__chaos_probe__").get("error", ""))        # the control ops (reboot, unplug)
        known["op"] = set(x.strip() for x in err.split("known:", 1)[1].split(",")) if "known:" in err else set()
    ok, missing = {}, {}
    for name, f in FAULTS.items():
        lack = [f"{t}/{n}" for t, n in f.needs if probe is not None and n not in known.get(t, set())]
        if lack:
            missing[name] = f"not available in this build (the simulator lacks {', '.join(lack)})"
        elif not {"tcp", "pty"} & set(f.modes):
            missing[name] = f"not available in this harness's transports (needs {'/'.join(f.modes)})"
        else:
            ok[name] = f
    return ok, missing


def _one_pause(out: list) -> list:
    if sum(it["moment"] in ("pause", "resume") for it in out) and len({it["moment"] for it in out
                                                                        if it["moment"] in ("pause", "resume")}) > 1:
        out[1]["moment"] = out[0]["moment"]          # one pause per scenario
    return out


def draw_schedule(rng: random.Random, faults: dict) -> list:
    """One or two faults of ``faults`` and their moments, from ``rng`` (``random.Random(seed + i)``).

    The faults that work on TCP (the transport of every scenario before the pty mode) are drawn exactly as
    before the pty mode existed, so a seed gives the schedule it gave then. Then each fault of it is replaced,
    with the probability a uniform draw over all ``faults`` would give a pty-only one, by a pty-only fault
    (``serial_unplug``) at one of its moments, from a second generator seeded by ``rng`` after its draw; a
    TCP-only partner (the proxy's frame faults, link_dead) is then redrawn from the faults that work on a pty:
    the proxy is not there in pty mode."""
    tcp = {n: f for n, f in faults.items() if "tcp" in f.modes}
    names = sorted(tcp)
    k = 1 if rng.random() < 0.45 else 2
    out = []
    for _ in range(k):
        f = tcp[rng.choice(names)]
        out.append({"fault": f.name, "moment": rng.choice(f.moments)})
    _one_pause(out)
    pty_only = sorted(n for n, f in faults.items() if "tcp" not in f.modes and "pty" in f.modes)
    if not pty_only:
        return out
    r2 = random.Random(rng.getrandbits(64))
    p = len(pty_only) / len(faults)
    hit = [r2.random() < p for _ in out]
    if not any(hit):
        return out
    on_pty = sorted(n for n, f in faults.items() if "pty" in f.modes)
    for j, it in enumerate(out):
        if hit[j]:
            f = faults[r2.choice(pty_only)]
        elif "pty" not in faults[it["fault"]].modes:
            f = faults[r2.choice(on_pty)]
        else:
            continue
        out[j] = {"fault": f.name, "moment": r2.choice(f.moments)}
    return _one_pause(out)


def parse_only(spec: str) -> list:
    out = []
    for part in spec.split("+"):
        name, _, moment = part.partition("@")
        if name not in FAULTS:
            raise SystemExit(f"chaos: unknown fault {name!r} in --only {spec!r}; known: {', '.join(sorted(FAULTS))}")
        moment = moment or "mid"
        if moment not in FAULTS[name].moments:
            raise SystemExit(f"chaos: fault {name} cannot strike at {moment!r}; it can at {', '.join(FAULTS[name].moments)}")
        out.append({"fault": name, "moment": moment})
    modes = set.intersection(*(set(FAULTS[it["fault"]].modes) for it in out))
    if not modes:
        need = {it["fault"]: "/".join(FAULTS[it["fault"]].modes) for it in out}
        raise SystemExit(f"chaos: --only {spec!r} combines faults that need different inkjet transports ({need}): "
                         f"the proxy's faults need tcp, the serial unplug a pty; schedule them apart")
    return out


def JobStore_report(sc: Scenario) -> dict | None:
    from helixhost.host.store import JobStore
    s = JobStore(sc.db_path, files_dir=sc.data_dir / "files")
    try:
        for e in s.events(sc.jid, limit=10000):
            if e["kind"] == "report":
                return json.loads(e["message"])
    finally:
        s.close()
    return None


def expect_from_driver(work: Path, stl: Path, time_scale: float, given: str | None = None):
    """Expected first/last line of the job: a fault-free print, from the driver's own record, which must
    agree with the host's report and be one range fired once."""
    from helixhost.geometry.machine import Machine
    mini = Machine.load("helix-mini")
    L = mini.lines_per_rev
    exp = {"first_line": 0, "last_line": 10 ** 12, "L": L, "lines": 1, "rps": mini.line_rate_hz / L}
    sc = Scenario(-1, [], work / "baseline", stl, time_scale, exp, random.Random(0))
    t0 = time.monotonic()
    sc.dir.mkdir(parents=True, exist_ok=True)
    try:
        sc.start_sim()
        sc.proxy = ChaosProxy(sc.inkjet_port)
        sc.proxy.start()
        sc.write_config()
        sc.start_daemon()
        t_wait = time.monotonic() + 60
        while sc.printer() is None:
            if time.monotonic() > t_wait:
                raise RuntimeError(f"baseline: the daemon did not answer; see {sc.dir}")
            time.sleep(0.1)
        probe_ok, probe_missing = available_faults(sc)
        if given:
            a, _, b = given.partition(":")
            exp.update(first_line=int(a), last_line=int(b), lines=int(b) - int(a) + 1, seconds=0.0)
            return exp, probe_ok, probe_missing
        name = sc.api.upload("chaos.stl", stl.read_bytes())
        sc.jid = sc.api.call("POST", "/api/jobs", {"file": name})[1]["job"]["id"]
        while True:
            pr = sc.printer()
            if pr and (pr.get("connection") or {}).get("connected") is not False and pr.get("state") == "idle":
                break
            time.sleep(0.1)
        code, ans = sc.api.call("POST", f"/api/jobs/{sc.jid}/start", timeout=60)
        if code != 200:
            raise RuntimeError(f"baseline: start refused: {code} {ans}")
        while (sc.job() or {}).get("state") not in ("completed", "failed", "aborted", "interrupted"):
            if time.monotonic() - t0 > 120:
                raise RuntimeError("baseline: the fault-free print did not finish in 120 s")
            time.sleep(0.1)
        rec = sc.control(op="status")["inkjet"]["record"]
        rep = None
        for _ in range(50):
            rep = JobStore_report(sc)
            if rep:
                break
            time.sleep(0.1)
    finally:
        sc.stop_all()
    if rec["ranges_count"] != 1 or rec["fired_twice"] or rec["firings"] != rec["lines"]:
        raise RuntimeError(f"baseline: the fault-free print is not one range fired once: {rec}")
    (a, b), = rec["ranges"]
    if rep is None or rep["first_line"] != a or rep["last_line"] != b:
        raise RuntimeError(f"baseline: driver fired {a}..{b}, the host's report says {rep}")
    exp.update(first_line=a, last_line=b, lines=b - a + 1, seconds=round(time.monotonic() - t0, 1))
    return exp, probe_ok, probe_missing


# ---------------------------------------------------------------------------------------------- main
def fmt_row(r: dict) -> str:
    st = " ".join(f"{s['state']}" for s in r.get("stops") or []) or "-"
    when = ",".join(f"{it['fault']}@{it.get('seen')}{'(+' + str(it.get('fired_at')) + 's)' if 'fired_at' in it else ''}"
                    for it in r.get("fired", [])) or "-"
    rec = r.get("recover_s")
    faults = r["faults"] + (" [pty]" if r.get("mode") == "pty" else "")
    return (f"{r['index']:>4} {'PASS' if r['passed'] else 'FAIL'} {faults[:52]:<52} {r.get('outcome', '?')[:26]:<26} "
            f"{r.get('once', '-')!s:>6} {r.get('twice', '-')!s:>5} {r.get('missing', '-')!s:>7} "
            f"{'-' if rec is None else rec:>7} {r['seconds']:>6}  stops: {st}; fired: {when}"
            + (f"; findings: {' | '.join(r['findings'])}" if r.get("findings") else ""))


HEADER = (f"{'#':>4} {'':4} {'faults (scheduled)':<52} {'outcome':<26} {'once':>6} {'twice':>5} {'missing':>7} "
          f"{'recov_s':>7} {'secs':>6}  details")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--only", action="append", default=[], metavar="FAULT@MOMENT[+FAULT@MOMENT]",
                    help="run these schedules instead of drawn ones (repeatable)")
    ap.add_argument("--time-scale", type=float, default=1.5)
    ap.add_argument("--height-mm", type=float, default=4.0, help="the propeller cut to this height (0.4 mm a revolution)")
    ap.add_argument("--out", type=Path, default=None, help="work dir (kept); default a temporary dir, removed")
    ap.add_argument("--json-out", type=Path, default=None, help="write every row as JSON lines here")
    ap.add_argument("--list", action="store_true", help="list the fault registry and exit")
    ap.add_argument("--expect", metavar="FIRST:LAST", default=None,
                    help="the job's lines (from an earlier run's JSON) instead of a fault-free baseline print")
    ap.add_argument("--sim-comm-timeout", type=float, default=None,
                    help="the sim drive's Modbus watchdog (s; 0 = off: a negative control for the arm check)")
    ap.add_argument("--parallel", type=int, default=1, metavar="N",
                    help="run N scenarios at once (each its own workdir, ports, processes; rows in scenario order)")
    ap.add_argument("--start", "--resume-from", type=int, default=0, metavar="K", dest="start",
                    help="begin at scenario index K of the --scenarios run (same seeds: split or resume a long run)")
    a = ap.parse_args(argv)
    if not 1 <= a.parallel <= 16:
        ap.error(f"--parallel must be 1..16 scenarios at once, got {a.parallel}")
    if a.scenarios < 0 or not 0 <= a.start <= max(a.scenarios - 1, 0):
        ap.error(f"--start must be a scenario index 0..{max(a.scenarios - 1, 0)} of --scenarios {a.scenarios}, "
                 f"got {a.start} (--scenarios N counts from index 0, --start K skips the first K)")
    if a.list:
        for n, f in sorted(FAULTS.items()):
            print(f"{n:<20} {f.group:<8} {f.what}  (moments: {', '.join(f.moments)}; inkjet on: {'/'.join(f.modes)})")
        return 0
    import shutil
    work = a.out or Path(tempfile.mkdtemp(prefix="helixchaos-"))
    work.mkdir(parents=True, exist_ok=True)
    stl = make_job_stl(work / f"propeller-{a.height_mm:g}mm.stl", a.height_mm)
    t0 = time.monotonic()
    expect, avail, missing = expect_from_driver(work, stl, a.time_scale, a.expect)
    print(f"job: helix-mini propeller cut at {a.height_mm} mm, lines {expect['first_line']}..{expect['last_line']} "
          f"({expect['lines']} lines, L={expect['L']}); fault-free print {expect['seconds']} s at time scale "
          f"{a.time_scale}", flush=True)
    for n, why in sorted(missing.items()):
        print(f"fault {n}: {why}", flush=True)
    if a.only:
        schedules = list(enumerate(parse_only(s) for s in a.only))
    else:
        schedules = [(i, draw_schedule(random.Random(a.seed + i), avail)) for i in range(a.start, a.scenarios)]
    for _, s in schedules:
        for it in s:
            if it["fault"] not in avail:
                raise SystemExit(f"chaos: fault {it['fault']} is {missing.get(it['fault'])}")
    print(HEADER, flush=True)
    sim_args = () if a.sim_comm_timeout is None else ("--comm-timeout", str(a.sim_comm_timeout))
    # a scenario's own timeout: 100 s, or 5 fault-free prints when the machine is slower than that
    timeout_s = max(100.0, 5.0 * float(expect.get("seconds") or 0.0))

    def one(i: int, sched: list) -> dict:
        sc = Scenario(i, sched, work / f"s{i:04d}", stl, a.time_scale, expect, random.Random(a.seed + i + 10 ** 6),
                      timeout_s=timeout_s, sim_args=sim_args)
        r = sc.run()
        if a.out is None and r["passed"]:
            shutil.rmtree(sc.dir, ignore_errors=True)
        return r

    rows = []
    jf = open(a.json_out, "w") if a.json_out else None

    def emit(r: dict) -> None:
        rows.append(r)
        print(fmt_row(r), flush=True)
        if jf:
            jf.write(json.dumps(r, default=str) + "\n")
            jf.flush()
    t_run = time.monotonic()
    if a.parallel == 1:
        for i, sched in schedules:
            emit(one(i, sched))
    else:
        # N scenarios at once, each with its own workdir, ports and processes; rows in scenario order
        from concurrent.futures import ThreadPoolExecutor
        with ThreadPoolExecutor(max_workers=a.parallel, thread_name_prefix="chaos") as ex:
            futs = [ex.submit(one, i, sched) for i, sched in schedules]
            for f in futs:
                emit(f.result())
    run_s = time.monotonic() - t_run
    secs = [r["seconds"] for r in rows]
    outcomes: dict = {}
    for r in rows:
        k = outcome_kind(r.get("outcome"))
        outcomes[k] = outcomes.get(k, 0) + 1
    out = {"scenarios": len(rows), "passed": sum(r["passed"] for r in rows),
           "lines_fired_twice": sum(int(r.get("twice") or 0) for r in rows),
           "lines_missing": sum(int(r.get("missing") or 0) for r in rows if isinstance(r.get("missing"), int)),
           "unsafe_states": sum(r["unsafe"] for r in rows), "outcomes": dict(sorted(outcomes.items())),
           "seconds": round(time.monotonic() - t0, 1), "scenarios_s": round(run_s, 1),
           "failed": [{"index": r["index"], "seed": a.seed + r["index"], "faults": r["faults"], "mode": r.get("mode"),
                       "outcome": r.get("outcome"), "findings": r["findings"][:3]} for r in rows if not r["passed"]],
           "seed": a.seed, "start": a.start if not a.only else 0, "parallel": a.parallel,
           "modes": {m: sum(r.get("mode") == m for r in rows) for m in ("tcp", "pty")},
           "time_scale": a.time_scale, "height_mm": a.height_mm, "job_lines": expect["lines"],
           "first_line": expect["first_line"], "last_line": expect["last_line"],
           "not_available": sorted(missing), "scenario_s_median": round(statistics.median(secs), 1) if secs else None,
           "baseline_s": expect.get("seconds"), "total_s": round(time.monotonic() - t0, 1),
           "workdir": str(work) if a.out or any(not r["passed"] for r in rows) else None,
           "load_avg_1m": round(os.getloadavg()[0], 2), "machine": machine_info()}
    if jf:
        jf.close()
    if a.out is None and all(r["passed"] for r in rows):
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(out, default=str))
    return 0


def outcome_kind(outcome) -> str:
    """The outcome without its details: "completed", "resumed", "aborted", "timeout", "stuck", ..."""
    o = str(outcome or "?")
    for k in ("harness error", "start refused", "gave up", "failed", "stuck", "timeout", "aborted"):
        if o.startswith(k):
            return k
    return o


if __name__ == "__main__":
    raise SystemExit(main())
