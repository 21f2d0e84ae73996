"""``helixhost job ...``: control jobs on a running daemon over its HTTP API.

    helixhost job submit FILE [--name N] [--units U] [--start [--wait]]
    helixhost job start ID | pause [ID] | resume [ID] | abort [ID] | list [--state S] | status [--watch]
    helixhost job exclude ID PART      (stop printing one part: its index or label; the others go on)

Daemon URL: ``--url``, else ``$HELIXHOST_URL``, else from the settings (``--config``).  API key:
``--api-key``, else ``$HELIXHOST_API_KEY``, else the settings' key / ``data_dir/api_key`` (any key of
``helixhost keys add``; job control needs the operator role).  HTTPS: the daemon's certificate is
trusted from ``$HELIXHOST_CA_FILE``, else ``server.tls_cert`` of the settings, else the system's CAs.
Errors from the API are printed as one line (``helixhost: error 409 conflict: ...``), exit code 1.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import uuid
from pathlib import Path


class ApiFailure(Exception):
    def __init__(self, status: int, code: str, message: str):
        super().__init__(message)
        self.status, self.code, self.message = status, code, message

    def line(self) -> str:
        return f"helixhost: error {self.status} {self.code}: {self.message}" if self.status else \
            f"helixhost: error: {self.message}"


class Client:
    """Tiny synchronous client of the daemon's API (stdlib only)."""

    def __init__(self, url: str, api_key: str | None, timeout: float = 60.0, cafile: str | None = None):
        self.url = url.rstrip("/")
        self.api_key = api_key
        self.timeout = timeout
        # https with the daemon's own (e.g. self-signed) certificate: $HELIXHOST_CA_FILE or server.tls_cert
        import ssl
        self.ssl = ssl.create_default_context(cafile=cafile) if cafile else None

    def request(self, method: str, path: str, body: bytes | None = None, content_type: str | None = None):
        import urllib.error       # here: every `helixhost --help` imports this module
        import urllib.request
        req = urllib.request.Request(self.url + path, data=body, method=method)
        if self.api_key:
            req.add_header("X-Api-Key", self.api_key)
        if content_type:
            req.add_header("Content-Type", content_type)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout, context=self.ssl) as r:
                data = r.read()
                ctype = r.headers.get("Content-Type", "")
        except urllib.error.HTTPError as e:
            raw = e.read()
            try:
                err = json.loads(raw)["error"]
                raise ApiFailure(e.code, err.get("code", "error"), err.get("message", "")) from None
            except (ValueError, KeyError, TypeError):
                raise ApiFailure(e.code, "http_error", raw[:300].decode("utf-8", "replace") or e.reason) from None
        except urllib.error.URLError as e:
            raise ApiFailure(0, "unreachable", f"cannot reach the daemon at {self.url}: {e.reason}; is "
                                               f"'helixhost serve' running (or give --url)?") from None
        except (TimeoutError, OSError) as e:
            raise ApiFailure(0, "unreachable", f"no answer from the daemon at {self.url}: {e}") from None
        if "json" in ctype:
            return json.loads(data)
        return data

    def get(self, path):
        return self.request("GET", path)

    def post(self, path, obj=None):
        return self.request("POST", path, json.dumps(obj or {}).encode(), "application/json")

    def upload(self, path: Path, units: str | None = None, data: bytes | None = None) -> dict:
        boundary = uuid.uuid4().hex
        parts = []
        if units:
            parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="units"\r\n\r\n{units}\r\n'.encode())
        fname = path.name.replace('"', "_")
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="{fname}"\r\n'
                     f'Content-Type: application/octet-stream\r\n\r\n'.encode())
        parts.append(path.read_bytes() if data is None else data)
        parts.append(f"\r\n--{boundary}--\r\n".encode())
        return self.request("POST", "/api/files", b"".join(parts), f"multipart/form-data; boundary={boundary}")


def _with_parts_uploaded(c: Client, p: Path) -> bytes | None:
    """A job file's local parts (issue 24): the daemon resolves parts only among its uploaded files, so upload
    each part named by a local path first and send the job file naming the uploaded names (None: not a job
    file, sent as it is)."""
    if p.suffix.lower() not in (".yaml", ".yml"):
        return None
    import yaml
    data = yaml.safe_load(p.read_text())
    if not isinstance(data, dict) or "pattern" in data or not isinstance(data.get("parts"), list):
        return None
    for part in data["parts"]:
        f = part.get("file") if isinstance(part, dict) else None
        if isinstance(f, str) and not f.startswith("builtin:"):
            local = (p.parent / f).expanduser()
            if not local.is_file():
                raise ApiFailure(0, "no_file", f"{p}: part {f!r}: no such file ({local})")
            part["file"] = c.upload(local, part.get("units"))["file"]["name"]
            print(f"uploaded part {local.name} as {part['file']}")
    return yaml.safe_dump(data, sort_keys=False).encode()
def register_client_options(parser) -> None:
    """--url, --api-key, --config, --data-dir, --timeout: how a command finds the running daemon."""
    parser.add_argument("--url", default=None, help="daemon URL (default: $HELIXHOST_URL or from the settings)")
    parser.add_argument("--api-key", default=None,
                        help="API key (default: $HELIXHOST_API_KEY, the settings, or data_dir/api_key)")
    parser.add_argument("--config", metavar="FILE", default=None, help="settings file to find the URL and key")
    parser.add_argument("--data-dir", metavar="DIR", default=None, help="daemon data folder (where api_key is)")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for each API answer")


def register(sub) -> None:
    p = sub.add_parser("job", help="submit and control print jobs on the running daemon",
                       description="Submit and control print jobs on a running 'helixhost serve'.")
    def common(parser, suppress: bool):
        d = (lambda v: argparse.SUPPRESS) if suppress else (lambda v: v)
        parser.add_argument("--url", default=d(None),
                            help="daemon URL (default: $HELIXHOST_URL or from the settings)")
        parser.add_argument("--api-key", default=d(None),
                            help="API key (default: $HELIXHOST_API_KEY, the settings, or data_dir/api_key)")
        parser.add_argument("--config", metavar="FILE", default=d(None),
                            help="settings file to find the URL and key (default: shipped)")
        parser.add_argument("--data-dir", metavar="DIR", default=d(None), help="daemon data folder (where api_key is)")
        parser.add_argument("--timeout", type=float, default=d(60.0), help="seconds to wait for each API answer")
    common(p, False)
    shared = argparse.ArgumentParser(add_help=False)
    common(shared, True)
    js = p.add_subparsers(dest="job_command", metavar="ACTION")
    s = js.add_parser("submit", parents=[shared], help="upload a model or job file and queue it")
    s.add_argument("file", help="mesh file (STL/OBJ/PLY/3MF) or job .yaml; or builtin:propeller")
    s.add_argument("--name", help="job name (default: the file name)")
    s.add_argument("--units", default=None, help="units of a bare mesh file: mm (default), cm, m, inch")
    s.add_argument("--start", action="store_true", help="start printing it right away")
    s.add_argument("--wait", action="store_true", help="with --start: show progress until the job ends")
    st = js.add_parser("start", parents=[shared], help="start a queued job")
    st.add_argument("id", type=int)
    for name, hlp in (("pause", "pause the printing job"), ("resume", "resume the paused job"),
                      ("abort", "abort the printing job (or cancel a queued one)")):
        a = js.add_parser(name, parents=[shared], help=hlp)
        a.add_argument("id", type=int, nargs="?", help="job id (default: the job printing or paused)")
    ex = js.add_parser("exclude", parents=[shared], help="stop printing one part of the printing job; the others go on")
    ex.add_argument("id", type=int, help="job id (printing or paused)")
    ex.add_argument("part", help="the part: its index (1..; helixhost estimate lists them) or its label")
    ls = js.add_parser("list", parents=[shared], help="list jobs")
    ls.add_argument("--state", help="only these states (comma-separated)")
    ls.add_argument("--json", action="store_true", help="print JSON")
    stt = js.add_parser("status", parents=[shared], help="machine and current job status")
    stt.add_argument("--watch", action="store_true", help="live progress bar until the job ends (Ctrl-C stops watching)")
    stt.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run, job_parser=p)


def _client(args) -> Client:
    url = args.url or os.environ.get("HELIXHOST_URL")
    key = args.api_key or os.environ.get("HELIXHOST_API_KEY")
    cafile = os.environ.get("HELIXHOST_CA_FILE")
    if not url or not key:
        from ..host.settings import Settings
        settings = Settings.load(args.config, overrides={"data_dir": args.data_dir})
        url = url or settings.server.url
        if cafile is None and settings.server.tls_cert is not None and url.startswith("https:"):
            cafile = str(settings.server.tls_cert)
        if not key:
            key = settings.read_api_key()
            if key is None:
                raise ApiFailure(0, "no_api_key", f"no API key: give --api-key or set HELIXHOST_API_KEY (the daemon "
                                                  f"writes its key to {settings.data_dir / 'api_key'} on first start)")
    return Client(url, key, timeout=args.timeout, cafile=cafile)


def _active_id(c: Client, states=("printing", "paused")) -> int:
    jobs = c.get("/api/jobs?state=" + ",".join(states))["jobs"]
    if not jobs:
        said = states[0] if len(states) == 1 else ", ".join(states[:-1]) + " or " + states[-1]
        raise ApiFailure(0, "no_job", f"no job is {said}; give the job id (helixhost job list)")
    return int(jobs[0]["id"])


def _note(j: dict) -> str:
    """The job's message, with who aborted it and when (the store's ``aborted_by`` / ``aborted_at``, from the
    audit trail) in place of the bare "aborted by the operator"."""
    msg = str(j.get("message") or "")
    if not j.get("aborted_by"):
        return msg
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(j.get("aborted_at") or 0)))
    how = f" ({j['aborted_how']})" if j.get("aborted_how") else ""
    rest = msg.removeprefix("aborted by the operator").lstrip(" ;,:")
    return f"aborted by {j['aborted_by']} at {when}{how}" + (f"; {rest}" if rest else "")


def _started(r: dict, jid) -> str:
    """The start answer for a terminal: the API's message names HTTP routes; an operator follows with the CLI."""
    state = (r.get("job") or {}).get("state")
    return (f"job {jid} is starting: follow it with 'helixhost job status --watch'" if state in (None, "queued", "starting")
            else f"job {jid} {state}")


def _progress_line(st: dict) -> str:
    """The printer's figures in words: '  revolution 12 of 30, z 4.66 mm, 1.40 turns/s, buffer 44 %, ~21 s left'."""
    bits = []
    rev, tot = st.get("revolution"), st.get("revolutions_total")
    if rev is not None and 0 <= rev < (tot or rev + 1):
        bits.append(f"revolution {rev + 1} of {tot}" if tot else f"revolution {rev + 1}")
        if st.get("z_mm") is not None:
            bits.append(f"z {st['z_mm']:.2f} mm")
    elif rev is not None and rev < 0:
        bits.append("the arm is moving to the first line")
    if st.get("speed_rps") is not None:
        bits.append(f"{st['speed_rps']:.2f} turns/s")
    if st.get("buffer_fill") is not None:
        bits.append(f"driver buffer {100 * st['buffer_fill']:.0f} %")
    if st.get("time_left_s") is not None:
        t = float(st["time_left_s"])
        bits.append(f"about {t:.0f} s left" if t < 120 else f"about {t / 60:.0f} min left")
    return ("  " + ", ".join(bits)) if bits else ""


def _fmt_job(j: dict) -> str:
    prog = f"{100 * float(j.get('progress') or 0):5.1f}%"
    note = _note(j)
    msg = f"  {note}" if note else ""
    return f"{j['id']:>5}  {j['state']:<11} {prog}  {j['name']} ({j['file']}){msg}"


FINAL = ("completed", "aborted", "failed")


def _watch(c: Client, job_id: int | None, out=sys.stdout) -> int:
    """Progress bar until the job ends; returns 0 if it completed, 1 otherwise."""
    from tqdm import tqdm
    bar = None
    last_state = None
    try:
        while True:
            st = c.get("/api/printer")
            jid = job_id or st.get("job_id")
            job = c.get(f"/api/jobs/{jid}")["job"] if jid is not None else None
            if job is None:
                print("helixhost: no job is printing", file=out)
                return 0
            if bar is None:
                total = st.get("revolutions_total") or job.get("revolutions") or 0
                bar = tqdm(total=1000, desc=f"job {job['id']} {job['name']}", unit="‰", file=out,
                           bar_format="{desc}: {percentage:3.0f}%|{bar}| {postfix}", leave=True)
            progress = float(job.get("progress") or 0.0)
            if (job["state"] not in FINAL and st.get("job_id") == job["id"]
                    and st.get("progress") is not None):
                progress = float(st["progress"])           # the engine's live figure, finer than the store's
            if job["state"] == "completed":
                progress = 1.0
            bar.n = int(round(1000 * min(1.0, max(0.0, progress))))
            post = [job["state"]]
            if st.get("job_id") == job["id"]:
                if st.get("revolution") is not None and st.get("revolutions_total"):
                    post.append(f"rev {st['revolution']}/{st['revolutions_total']}")
                if st.get("z_mm") is not None:
                    post.append(f"z {float(st['z_mm']):.2f} mm")
                if st.get("buffer_fill") is not None:
                    post.append(f"buf {100 * float(st['buffer_fill']):.0f}%")
                if st.get("time_left_s") is not None:
                    post.append(f"left {float(st['time_left_s']):.0f} s")
            bar.set_postfix_str(" ".join(post), refresh=False)
            bar.refresh()
            if job["state"] != last_state and last_state is not None and job.get("message"):
                bar.write(f"job {job['id']}: {job['state']}: {job['message']}", file=out)
            last_state = job["state"]
            if job["state"] in FINAL or job["state"] == "interrupted":
                bar.close()
                print(f"job {job['id']} {job['state']}" + (f": {job['message']}" if job.get("message") else ""),
                      file=out)
                return 0 if job["state"] == "completed" else 1
            time.sleep(0.5)
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        print("stopped watching (the job goes on)", file=out)
        return 0


def run(args) -> int:
    cmd = getattr(args, "job_command", None)
    if not cmd:
        args.job_parser.print_help()
        return 2
    try:
        c = _client(args)
        if cmd == "submit":
            f = args.file
            if f.startswith("builtin:"):
                name = f
            else:
                p = Path(f)
                if not p.is_file():
                    raise ApiFailure(0, "no_file", f"{f}: no such file")
                up = c.upload(p, args.units, _with_parts_uploaded(c, p))
                name = up["file"]["name"]
                print(f"uploaded {p.name} as {name} ({up['file']['size']} bytes)")
            body = {"file": name}
            if args.name:
                body["name"] = args.name
            if args.units:
                body["units"] = args.units
            job = c.post("/api/jobs", body)["job"]
            print(f"job {job['id']} queued: {job['name']}")
            if args.start:
                r = c.post(f"/api/jobs/{job['id']}/start")
                print(_started(r, job["id"]) if not args.wait else f"job {job['id']} is starting")
                if args.wait:
                    return _watch(c, job["id"])
            return 0
        if cmd == "start":
            r = c.post(f"/api/jobs/{args.id}/start")
            print(_started(r, args.id))
            return 0
        if cmd in ("pause", "resume", "abort"):
            jid = args.id
            if jid is None:
                jid = _active_id(c, ("printing", "paused", "interrupted") if cmd != "pause" else ("printing",))
            r = c.post(f"/api/jobs/{jid}/{cmd}")
            print(r.get("message", f"job {jid} {cmd}"))
            return 0
        if cmd == "exclude":
            part = int(args.part) if args.part.strip().isdigit() else args.part
            r = c.post(f"/api/jobs/{args.id}/exclude", {"part": part})
            print(r.get("message") or f"job {args.id}: part {args.part} excluded")
            return 0
        if cmd == "list":
            q = f"?state={args.state}" if args.state else ""
            jobs = c.get("/api/jobs" + q)["jobs"]
            if args.json:
                print(json.dumps(jobs, indent=2))
            elif not jobs:
                print("no jobs")
            else:
                print(f"{'id':>5}  {'state':<11} {'done':>6}  name (file)")
                for j in jobs:
                    print(_fmt_job(j))
            return 0
        if cmd == "status":
            if args.watch:
                return _watch(c, None)
            st = c.get("/api/printer")
            if args.json:
                print(json.dumps(st, indent=2))
                return 0
            eng = st.get("engine") or {}
            print(f"machine {st.get('machine')}: {st.get('state')}" + (f" ({st['message']})" if st.get("message") else ""))
            if not eng.get("available", True) or eng.get("error"):
                print(f"print engine: {eng.get('state')}: {eng.get('error')}")
            job = st.get("job")
            if job:
                live = st.get("state") in ("printing", "paused") and str(st.get("job_id")) == str(job.get("id"))
                if live and st.get("progress") is not None:   # the printer's own figure; the job record's lags
                    job = {**job, "progress": st["progress"]}
                print("job " + _fmt_job(job).strip())
                line = _progress_line(st) if live else ""   # otherwise the figures are the last job's, or none
                if line:
                    print(line)
            else:
                print("no job printing")
            return 0
        raise ApiFailure(0, "usage", f"unknown job action {cmd!r}")
    except ApiFailure as e:
        print(e.line(), file=sys.stderr)
        return 1
