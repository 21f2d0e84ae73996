"""``helixhost demo [--out DIR] [--time-scale X] [--machine helix-mini]``: a whole simulated print.

Starts the simulated machine (``helixhost-sim``: drive + inkjet driver, recording what it fires) and
the daemon (``helixhost serve``) on free loopback ports, submits the built-in propeller through the
HTTP API, shows progress, waits for the end, stops everything it started (also on Ctrl-C or an
error), and writes into DIR:

- ``model.stl``: what it printed, in machine coordinates (mm);
- ``machine.yaml``: the machine profile used;
- ``sliced/rev_NNNNN.png``: the drop levels the host sent; ``printed/rev_NNNNN.png``: what the
  simulated driver fired (same format);
- ``printed.png``: an oblique 3-D picture of the fired drops;
- ``driver.json``: the simulated driver's own status as it stopped (its ``record``: which lines it fired, how often);
- ``report.json``: revolutions, lines_sent, lines_fired, underruns, retransmits, printed_identical,
  iou (0.5 mm voxels, printed and model by the same sub-sample rule: ``report.volume_iou``; the
  method and the earlier any-drop figure in ``iou_detail``), duration_s, time_scale, ``phases_s`` (wall seconds
  of each step: model, sim_start, daemon_start, upload, job_start, print, stop, compare, iou, picture) and
  ``total_s``, ...;
- ``logs/``: the simulated machine's and the daemon's logs (a failed demo quotes the simulated driver's
  underrun lines, the pauses, the speed changes and the daemon loop's lag from them and the report).
"""
from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_TIME_SCALE = 3.0


def register(sub) -> None:
    p = sub.add_parser("demo", help="print the built-in propeller on the simulated machine, end to end",
                       description="Start the simulated machine and the daemon, print the built-in propeller "
                                   "through the API and write what was sliced, what was printed, a picture and "
                                   "a report into --out.")
    p.add_argument("--out", default="demo-out", metavar="DIR", help="output folder (default ./demo-out)")
    p.add_argument("--time-scale", type=float, default=DEFAULT_TIME_SCALE, metavar="X",
                   help=f"simulated seconds per wall second (default {DEFAULT_TIME_SCALE:g})")
    p.add_argument("--machine", default="helix-mini", help="machine profile (default helix-mini)")
    p.add_argument("--timeout", type=float, default=600.0, metavar="S", help="give up after S seconds")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


class DemoError(RuntimeError):
    pass


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port: int, proc: subprocess.Popen, what: str, log: Path | None, timeout: float = 60.0) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            tail = log.read_text(errors="replace")[-2000:] if log and log.exists() else ""
            raise DemoError(f"{what} exited with status {proc.returncode} before listening on port {port}\n{tail}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise DemoError(f"{what} does not listen on 127.0.0.1:{port} after {timeout:g} s")


def _wait_connected(api: "_Api", daemon: subprocess.Popen, log: Path, timeout: float = 60.0) -> None:
    """Until the daemon has connected to the simulated machine (the printer is idle)."""
    t_end = time.monotonic() + timeout
    while True:
        pr = api.call("GET", "/api/printer")
        st = pr.get("printer") or pr.get("status") or pr
        if st.get("state") == "idle":
            return
        if daemon.poll() is not None:
            raise DemoError(f"the daemon died (status {daemon.returncode}):\n{log.read_text(errors='replace')[-2000:]}")
        if time.monotonic() > t_end:
            raise DemoError(f"the daemon did not connect to the simulated machine in {timeout:g} s: the printer "
                            f"is {st.get('state')} ({st.get('message')})")
        time.sleep(0.05)


class _Api:
    def __init__(self, port: int, key: str):
        self.base, self.key = f"http://127.0.0.1:{port}", key

    def call(self, method: str, path: str, body=None, timeout: float = 60.0) -> dict:
        import urllib.error       # here: every `helixhost --help` imports this module
        import urllib.request
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base + path, data=data, method=method,
                                     headers={"X-Api-Key": self.key, "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:
                return json.loads(r.read() or b"{}")
        except urllib.error.HTTPError as e:
            raise DemoError(f"{method} {path}: HTTP {e.code}: {e.read().decode(errors='replace')}") from None

    def upload(self, name: str, data: bytes) -> str:
        import urllib.error       # here: every `helixhost --help` imports this module
        import urllib.request
        boundary = "helixhost" + secrets.token_hex(8)
        body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"{name}\"\r\n"
                f"Content-Type: application/octet-stream\r\n\r\n").encode() + data + \
            f"\r\n--{boundary}--\r\n".encode()
        req = urllib.request.Request(self.base + "/api/files", data=body, method="POST",
                                     headers={"X-Api-Key": self.key,
                                              "Content-Type": f"multipart/form-data; boundary={boundary}"})
        try:
            with urllib.request.urlopen(req, timeout=60) as r:
                out = json.loads(r.read())
        except urllib.error.HTTPError as e:
            raise DemoError(f"upload of {name}: HTTP {e.code}: {e.read().decode(errors='replace')}") from None
        f = out.get("file")
        return (f.get("name") if isinstance(f, dict) else f) or out.get("name") or name


class _Procs:
    """Processes this command started, each in its own session; stopped by pid, never by name."""

    def __init__(self):
        self.procs: list[subprocess.Popen] = []

    def start(self, args, **kw) -> subprocess.Popen:
        p = subprocess.Popen(args, start_new_session=True, **kw)
        self.procs.append(p)
        return p

    def stop_all(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    continue
        for p in reversed(self.procs):
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(5)


def run(args) -> int:
    if not (args.time_scale > 0):
        print(f"helixhost demo: --time-scale must be > 0, got {args.time_scale}", file=sys.stderr)
        return 2
    out = Path(args.out).resolve()
    procs = _Procs()

    def _term(signum, frame):
        raise KeyboardInterrupt
    old_term = signal.signal(signal.SIGTERM, _term)
    work = Path(tempfile.mkdtemp(prefix="helixhost-demo-"))
    try:
        report = _demo(args, out, work, procs)
    except DemoError as e:
        print(f"helixhost demo: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("helixhost demo: interrupted; stopping the simulator and the daemon", file=sys.stderr)
        return 130
    finally:
        procs.stop_all()
        signal.signal(signal.SIGTERM, old_term)
        shutil.rmtree(work, ignore_errors=True)
    ok = report["printed_identical"] and report["underruns"] == 0
    print(f"helixhost demo: {report['revolutions']} revolutions, {report['lines_fired']} lines fired, "
          f"{report['underruns']} underruns, printed identical to sliced: {report['printed_identical']}, "
          f"IoU {report['iou']:.3f}, {report['duration_s']:.1f} s at time scale {report['time_scale']:g}")
    print(f"helixhost demo: {report['total_s']:.1f} s in all: "
          + ", ".join(f"{k} {v:.1f}" for k, v in report["phases_s"].items()))
    print(f"helixhost demo: wrote {out}/ (model.stl, machine.yaml, sliced/, printed/, printed.png, report.json, "
          f"logs/)")
    if not ok:
        _say_why(out, report)
    return 0 if ok else 1


def _say_why(out: Path, report: dict) -> None:
    """A failed demo: where the print fell behind, from the simulated driver's log and the print's report."""
    log = out / "logs" / "sim.log"
    lines = [x for x in (log.read_text(errors="replace").splitlines() if log.exists() else [])
             if "underrun" in x]
    for x in lines[:5]:
        print(f"helixhost demo: simulated driver: {x.strip()}")
    lag = report.get("loop_lag_ms") or {}
    print(f"helixhost demo: pauses {report.get('interruptions')}; speed changes {report.get('speed_changes')} "
          f"(lowest factor {report.get('min_speed_factor')}); the daemon's event loop lag max "
          f"{lag.get('max')} ms, p99 {lag.get('p99')} ms; the logs are in {out}/logs/")


def _demo(args, out: Path, work: Path, procs: _Procs) -> dict:
    from ..geometry.machine import Machine

    t0 = time.monotonic()
    phases: dict[str, float] = {}          # wall seconds of each step, in order (report.json "phases_s")
    t_mark = [t0]

    def phase(name: str) -> None:
        now = time.monotonic()
        phases[name] = round(now - t_mark[0], 2)
        t_mark[0] = now

    machine = Machine.load(args.machine)
    out.mkdir(parents=True, exist_ok=True)
    for sub in ("sliced", "printed"):
        shutil.rmtree(out / sub, ignore_errors=True)
    for f in ("model.stl", "printed.png", "report.json", "driver.json"):
        (out / f).unlink(missing_ok=True)
    (out / "machine.yaml").write_text(machine.to_yaml())

    # the simulated machine and the daemon start side by side (on ports chosen here) while this process builds
    # the model; the daemon's first connection waits for the simulator if it is not listening yet
    mb, ink, ctl, port = _free_port(), _free_port(), _free_port(), _free_port()
    inkjet_url, drive_map = f"socket://127.0.0.1:{ink}", "generic-cia402"
    sim_log = work / "sim.log"
    sim = procs.start([sys.executable, "-m", "helixsim", "--modbus-port", str(mb), "--inkjet-port", str(ink),
                       "--control-port", str(ctl), "--time-scale", str(args.time_scale), "--record", str(out),
                       "--drive-map", drive_map],
                      stdout=subprocess.PIPE, stderr=open(sim_log, "wb"), text=True)
    key = secrets.token_urlsafe(18)
    settings = {"server": {"host": "127.0.0.1", "port": port, "api_key": key, "data_dir": str(work / "data"),
                           "log_file": "helixhost.log"},
                "machine": {"profile": machine.source or args.machine},
                "inkjet": {"url": inkjet_url},
                "drive": {"url": f"tcp://127.0.0.1:{mb}", "map": drive_map},
                "print": {"record_dir": str(out), "accel_rps2": 2.0}}
    import yaml
    cfg = work / "helixhost.yaml"
    cfg.write_text(yaml.safe_dump(settings))
    dlog = work / "daemon.log"
    daemon = procs.start([sys.executable, "-m", "helixhost.cli", "serve", "--config", str(cfg)],
                         stdout=open(dlog, "wb"), stderr=subprocess.STDOUT)
    from ..geometry.builtin import propeller
    model = propeller(machine)
    stl = work / "propeller.stl"
    model.export(stl)
    phase("model")
    line = sim.stdout.readline()
    if not line:
        raise DemoError(f"the simulator exited ({sim.wait()}):\n{sim_log.read_text(errors='replace')[-2000:]}")
    ready = json.loads(line)
    if ready.get("inkjet_url") != inkjet_url or ready.get("modbus_port") != mb:
        raise DemoError(f"the simulator listens elsewhere than the daemon was told ({inkjet_url}, Modbus port "
                        f"{mb}): its ready line is {line.strip()}")
    phase("sim_start")
    _wait_port(port, daemon, "the daemon (helixhost serve)", dlog)
    api = _Api(port, key)
    phase("daemon_start")

    # the job
    name = api.upload("propeller.stl", stl.read_bytes())
    job = api.call("POST", "/api/jobs", {"file": name, "name": "built-in propeller"})["job"]
    jid = job["id"]
    phase("upload")
    _wait_connected(api, daemon, dlog)
    # answers once the arm is on its way (the job set up on the slicing workers, the driver pre-filled), or 202
    started = api.call("POST", f"/api/jobs/{jid}/start").get("job") or {}
    printing = started.get("state") not in ("queued", "starting")
    if printing:
        phase("job_start")
    bar = None
    if not args.no_progress:
        from tqdm import tqdm
        bar = tqdm(total=1000, desc="printing", unit="‰", bar_format="{l_bar}{bar}| {elapsed} {postfix}")
    t_end = time.monotonic() + args.timeout
    resumes = []
    try:
        while True:
            job = api.call("GET", f"/api/jobs/{jid}")["job"]
            if job["state"] in ("completed", "failed", "aborted", "interrupted"):
                break
            if job["state"] == "paused":
                # the print engine paused by itself (an underrun, the driver's link lost): the cause is
                # gone in a simulation, so resume, as an operator would, a few times at most
                if len(resumes) >= 3:
                    raise DemoError(f"job {jid} paused a fourth time: {job.get('message')}")
                resumes.append(job.get("message"))
                if bar is not None:
                    bar.write(f"paused by the print engine: {job.get('message')}; resuming")
                time.sleep(0.5)
                api.call("POST", f"/api/jobs/{jid}/resume")
                continue
            if daemon.poll() is not None:
                raise DemoError(f"the daemon died (status {daemon.returncode}):\n"
                                f"{dlog.read_text(errors='replace')[-2000:]}")
            if time.monotonic() > t_end:
                raise DemoError(f"the print did not finish within {args.timeout:g} s (job {jid} {job['state']})")
            try:
                pr = api.call("GET", "/api/printer", timeout=5)
                st = pr.get("printer") or pr.get("status") or pr
            except (DemoError, OSError, ValueError):
                st = None
            if not printing and st is not None and st.get("state") == "printing" and st.get("job_id") == jid:
                printing = True
                phase("job_start")
            if bar is not None and st is not None:
                try:
                    prog = float(st.get("progress") or job.get("progress") or 0)
                    bar.n = int(prog * 1000)
                    bar.set_postfix_str(f"rev {st.get('revolution', '?')}/{st.get('revolutions_total', '?')} "
                                        f"z {st.get('z_mm', 0):.2f} mm buffer {100 * (st.get('buffer_fill') or 0):.0f}%")
                    bar.refresh()
                except (DemoError, OSError, ValueError):
                    pass
            time.sleep(0.2)
        if bar is not None:
            bar.n = 1000 if job["state"] == "completed" else bar.n
            bar.refresh()
    finally:
        if bar is not None:
            bar.close()
    if job["state"] != "completed":
        raise DemoError(f"job {jid} ended {job['state']}: {job.get('message')}")
    duration = time.monotonic() - t0
    if not printing:                 # over between two looks: its start and print are one figure
        phase("job_start")
    phase("print")
    procs.stop_all()                 # the simulator writes its last records as it stops
    phase("stop")
    # the two processes' logs, kept beside the output (the work folder goes): what an underrun or a pause
    # was, in the simulated driver's and the daemon's own words
    (out / "logs").mkdir(exist_ok=True)
    for src in (sim_log, dlog, work / "data" / "helixhost.log"):
        if src.exists():
            shutil.copyfile(src, out / "logs" / src.name)

    # the print's own report (kept by the print engine as a job event)
    from ..host.store import JobStore
    store = JobStore(work / "data" / "helixhost.db", files_dir=work / "data" / "files")
    try:
        rep = next((json.loads(e["message"]) for e in store.events(jid, limit=1000) if e["kind"] == "report"), {})
    finally:
        store.close()
    from ..host import report as R
    # every printed picture decoded once, for both the comparison and the drops
    cmp, fired = R.compare_and_fired(out / "sliced", out / "printed", machine)
    phase("compare")
    import trimesh
    printed_model = trimesh.load(out / "model.stl", force="mesh") if (out / "model.stl").exists() else model
    if not (out / "model.stl").exists():
        model.export(out / "model.stl")
    drops = R.drop_xyz(fired, machine)
    iou = R.volume_iou(fired, printed_model, machine, 0.5, drops=drops)
    phase("iou")
    (out / "printed.png").write_bytes(R.render_drops(
        drops, title=f"helixhost demo: built-in propeller on {machine.name}, {len(drops):,} drops"))
    phase("picture")
    report = {"revolutions": rep.get("revolutions", cmp["revolutions"]), "lines_sent": rep.get("lines_sent"),
              "lines_fired": rep.get("lines_fired"), "lines_total": rep.get("lines_total"),
              "underruns": rep.get("underruns"), "retransmits": rep.get("retransmits"),
              "printed_identical": cmp["identical"], "compare": cmp, "iou": iou["iou"], "iou_detail": iou,
              "drops": int(len(drops)), "duration_s": round(duration, 2),
              "print_duration_s": rep.get("duration_s"), "time_scale": args.time_scale,
              "machine": machine.name, "loop_lag_ms": rep.get("loop_lag_ms"),
              "speed_changes": rep.get("speed_changes"), "min_speed_factor": rep.get("min_speed_factor"),
              "job_id": jid, "interruptions": resumes, "phases_s": phases,
              "total_s": round(time.monotonic() - t0, 2)}
    (out / "report.json").write_text(json.dumps(report, indent=2))
    return report
