"""Daemon settings: ``config/helixhost.yaml`` validated like a machine profile.

``Settings.load(path=None, overrides=None)`` reads the shipped default (``config/helixhost.yaml``,
package ``helixhost.profiles``) or the file given (``--config``); keys missing from the file take the
defaults below, so an operator's file only needs what it changes.  Every value is read through a
typed, bounded :class:`helixhost.config.Section` getter and unknown keys are rejected, each error a
:class:`ConfigError` naming the file and the key.

Attribute access, frozen dataclasses::

    s = Settings.load()
    s.server.port, s.server.data_dir, s.print.lookahead_revs, s.drive.url, s.inkjet.baudrate

Precedence for the data folder: ``overrides["data_dir"]`` (``--data-dir``) > ``$HELIXHOST_DATA_DIR``
> ``server.data_dir``.  Relative paths in the file are taken relative to the file's folder;
``log_file`` and ``print.record_dir`` relative to ``data_dir``.
"""
from __future__ import annotations

import logging
import os
import secrets
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ..config import ConfigError, Section, config_dir, load_yaml
from .notify.config import NotifySettings, OpcUaSettings, notify_settings, opcua_settings

log = logging.getLogger("helixhost.settings")

DEFAULT_PORT = 7126
API_KEY_FILE = "api_key"          # name of the generated key file inside data_dir


def default_config_path() -> Path:
    """The shipped default settings file (``config/helixhost.yaml``)."""
    return config_dir() / "helixhost.yaml"


@dataclass(frozen=True)
class ServerSettings:
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    api_key: str | None = None          # literal key (prefer api_key_file)
    api_key_file: Path | None = None    # file holding the key (first line)
    data_dir: Path = Path("~/.local/share/helixhost").expanduser()
    upload_limit_mb: float = 200.0
    log_file: Path | None = None        # absolute path, or None: no log file
    log_max_bytes: int = 5_000_000
    log_backups: int = 5
    log_level: str = "INFO"
    log_ring_lines: int = 2000          # log lines kept in memory for GET /api/logs and the WebSocket
    cors_origins: tuple = ()
    status_hz: float = 4.0              # WebSocket status rate
    control_timeout_s: float = 30.0     # longest an API control call waits for the print engine
    # access control (issue 15, helixhost.host.access)
    allow_key_in_url: bool = False      # accept the old /websocket?api_key= (keys end up in access logs)
    metrics_token: str | None = None    # bearer token a Prometheus scraper may use for GET /metrics only
    tls_cert: Path | None = None        # PEM certificate (chain): serve HTTPS and WSS
    tls_key: Path | None = None         # PEM private key of tls_cert
    auth_max_failures: int = 5          # failed authentications per client address before backoff
    auth_backoff_max_s: float = 300.0   # longest backoff after repeated failures
    # the event loop (issue 20, helixhost.host.scheduling, helixhost.host.http.looplag)
    scheduling: str = "auto"            # auto | rr | nice | off: elevated scheduling of the loop thread
    rt_priority: int = 10               # SCHED_RR priority of the loop thread (1..99)
    nice: int = -5                      # the loop thread's niceness when SCHED_RR is not to be had
    loop_warn_ms: float = 100.0         # a wake-up this late logs "event loop blocked N ms" (once a burst)

    @property
    def upload_limit_bytes(self) -> int:
        return int(self.upload_limit_mb * 1024 * 1024)

    @property
    def url(self) -> str:
        """Where a local client reaches the daemon."""
        host = self.host
        if host in ("0.0.0.0", "", "::"):
            host = "127.0.0.1"
        if ":" in host:
            host = f"[{host}]"
        return f"{'https' if self.tls_cert else 'http'}://{host}:{self.port}"


@dataclass(frozen=True)
class MachineSettings:
    profile: str = "helix-mini"


@dataclass(frozen=True)
class InkjetSettings:
    url: str = "socket://127.0.0.1:7200"
    baudrate: int = 3_000_000


@dataclass(frozen=True)
class DriveSettings:
    url: str = "tcp://127.0.0.1:5020"
    map: str = "generic-cia402"
    device_id: int = 1
    poll_hz: float = 50.0
    timeout_s: float = 0.5              # one Modbus request's response timeout (firmware_protocol/DRIVES.md)
    max_failed_polls: int = 3           # failed status polls in a row that call the drive's link lost
    rtu_retries: int = 2                # rtu://: a command without a good answer is sent again this often
    idle_disable_s: float = 60.0        # no job this long: the drive goes to 'switch on disabled' (0 = never; issue 24)


@dataclass(frozen=True)
class PrintSettings:
    lookahead_revs: int = 3
    workers: int = 2
    sync_tolerance_lines: int = 8
    prefill_lines: int = 2000
    accel_rps2: float = 0.5
    speed_margin: float = 0.8
    record_dir: Path | None = None
    auto_resume: bool = True
    auto_resume_after_s: float = 5.0    # a job paused by a link loss resumes once the link was healthy this long (0: off)
    auto_resume_max: int = 3            # at most this many automatic resumes per job (0: off)
    codec: str | int = "auto"           # "auto", 1 (drop levels) or 2 (coverage runs on the driver's tile)
    serial_pattern: str = "{machine}-{yyyymmdd}-{job}-{part:03d}"   # part serials (helixhost.host.serials)
    build_box_interlock: bool = True    # a new job waits for the box to be confirmed empty (issue 24, host.buildbox)


@dataclass(frozen=True)
class Settings:
    server: ServerSettings = field(default_factory=ServerSettings)
    machine: MachineSettings = field(default_factory=MachineSettings)
    inkjet: InkjetSettings = field(default_factory=InkjetSettings)
    drive: DriveSettings = field(default_factory=DriveSettings)
    print: PrintSettings = field(default_factory=PrintSettings)
    notify: NotifySettings = field(default_factory=NotifySettings)     # issue 24: webhooks, MQTT (host.notify)
    opcua: OpcUaSettings = field(default_factory=OpcUaSettings)        # issue 24: the OPC UA server
    source: str = "<defaults>"

    # -- loading -------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | os.PathLike | None = None, overrides: dict | None = None) -> "Settings":
        """Read and validate a settings file (None: the shipped default).

        overrides: ``{"port": int, "data_dir": path, "host": str}`` from the command line.
        Raises ConfigError naming the file and key.
        """
        p = Path(path) if path is not None else default_config_path()
        data = load_yaml(p)
        return cls.from_dict(data, source=str(p), base_dir=p.resolve().parent, overrides=overrides)

    @classmethod
    def from_dict(cls, data: Any, source: str = "<settings>", base_dir: str | os.PathLike = ".",
                  overrides: dict | None = None) -> "Settings":
        top = Section(data, source)
        base = Path(base_dir)
        ov = dict(overrides or {})

        def path_of(sec: Section, key: str, default, rel_to: Path) -> Path | None:
            v = sec.getstr(key, default)
            if v is None or v == "":
                return None
            q = Path(os.path.expandvars(v)).expanduser()
            if "$" in str(q):
                raise sec.error(key, f"path {v!r} names an environment variable that is not set")
            return q if q.is_absolute() else (rel_to / q)

        # server -----------------------------------------------------------------------------
        s = top.getsection("server", {})
        host = s.getstr("host", "127.0.0.1")
        if not host.strip():
            raise s.error("host", "must not be empty; use 127.0.0.1 (this PC only) or 0.0.0.0 (every interface)")
        port = s.getint("port", DEFAULT_PORT, minval=0, maxval=65535)
        api_key = s.getstr("api_key", None)
        if api_key is not None and len(api_key.strip()) < 8:
            raise s.error("api_key", "must be at least 8 characters (or leave it out to have one generated)")
        api_key_file = path_of(s, "api_key_file", None, base)
        if api_key is not None and api_key_file is not None:
            raise s.error("api_key", "set either api_key or api_key_file, not both")
        data_dir = path_of(s, "data_dir", "~/.local/share/helixhost", base)
        env_dd = os.environ.get("HELIXHOST_DATA_DIR")
        if env_dd:
            data_dir = Path(env_dd).expanduser()
        if ov.get("data_dir") is not None:
            data_dir = Path(ov["data_dir"]).expanduser()
        data_dir = data_dir.absolute()
        upload_limit_mb = s.getfloat("upload_limit_mb", 200.0, above=0.0, maxval=10_000.0)
        log_file = path_of(s, "log_file", "helixhost.log", data_dir)
        log_max_bytes = s.getint("log_max_bytes", 5_000_000, minval=10_000, maxval=10_000_000_000)
        log_backups = s.getint("log_backups", 5, minval=0, maxval=100)
        log_level = s.getstr("log_level", "INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
        log_ring_lines = s.getint("log_ring_lines", 2000, minval=10, maxval=1_000_000)
        cors = s.getlist("cors_origins", [], item=_origin)
        status_hz = s.getfloat("status_hz", 4.0, minval=2.0, maxval=50.0)
        control_timeout_s = s.getfloat("control_timeout_s", 30.0, minval=1.0, maxval=600.0)
        loop = dict(scheduling=s.getstr("scheduling", "auto", choices=("auto", "rr", "nice", "off")),
                    rt_priority=s.getint("rt_priority", 10, minval=1, maxval=99),
                    nice=s.getint("nice", -5, minval=-20, maxval=0),
                    loop_warn_ms=s.getfloat("loop_warn_ms", 100.0, minval=10.0, maxval=60_000.0))
        if ov.get("port") is not None:
            port = int(ov["port"])
            if not 0 <= port <= 65535:
                raise ConfigError(f"--port {port}: must be between 0 and 65535")
        if ov.get("host"):
            host = str(ov["host"])
        server = ServerSettings(host=host, port=port, api_key=api_key, api_key_file=api_key_file,
                                data_dir=data_dir, upload_limit_mb=upload_limit_mb, log_file=log_file,
                                log_max_bytes=log_max_bytes, log_backups=log_backups, log_level=log_level,
                                log_ring_lines=log_ring_lines, cors_origins=tuple(cors),
                                status_hz=status_hz, control_timeout_s=control_timeout_s, **loop,
                                **_access_settings(s, base))

        # machine ----------------------------------------------------------------------------
        m = top.getsection("machine", {})
        profile = m.getstr("profile", "helix-mini")
        if not profile.strip():
            raise m.error("profile", "must name a machine profile (helix-mini, helix-ref) or a .yaml path")
        if profile.endswith((".yaml", ".yml")) and not Path(profile).expanduser().is_absolute():
            profile = str(base / Path(profile).expanduser())
        machine = MachineSettings(profile=profile)

        # inkjet -----------------------------------------------------------------------------
        i = top.getsection("inkjet", {})
        inkjet = InkjetSettings(url=_url(i, "url", InkjetSettings.url,
                                         ("socket://", "tcp://", "rfc2217://", "loop://", "spy://", "/", "COM")),
                                baudrate=i.getint("baudrate", 3_000_000, minval=9600, maxval=100_000_000))

        # drive ------------------------------------------------------------------------------
        d = top.getsection("drive", {})
        drive = DriveSettings(url=_url(d, "url", DriveSettings.url, ("tcp://", "rtu://")),
                              map=d.getstr("map", "generic-cia402"),
                              device_id=d.getint("device_id", 1, minval=0, maxval=247),
                              poll_hz=d.getfloat("poll_hz", 50.0, minval=1.0, maxval=1000.0),
                              timeout_s=d.getfloat("timeout_s", DriveSettings.timeout_s, minval=0.05, maxval=2.0),
                              max_failed_polls=d.getint("max_failed_polls", DriveSettings.max_failed_polls,
                                                        minval=1, maxval=20),
                              rtu_retries=d.getint("rtu_retries", DriveSettings.rtu_retries, minval=0, maxval=5),
                              idle_disable_s=d.getfloat("idle_disable_s", 60.0, minval=0.0, maxval=86400.0))

        # print ------------------------------------------------------------------------------
        pr = top.getsection("print", {})
        prt = PrintSettings(
            lookahead_revs=pr.getint("lookahead_revs", 3, minval=1, maxval=64),
            workers=pr.getint("workers", 2, minval=1, maxval=64),
            sync_tolerance_lines=pr.getint("sync_tolerance_lines", 8, minval=0, maxval=100_000),
            prefill_lines=pr.getint("prefill_lines", 2000, minval=0, maxval=10_000_000),
            accel_rps2=pr.getfloat("accel_rps2", 0.5, above=0.0, maxval=100.0),
            speed_margin=pr.getfloat("speed_margin", 0.8, above=0.0, maxval=1.0),
            record_dir=path_of(pr, "record_dir", None, data_dir),
            auto_resume=pr.getbool("auto_resume", True),
            auto_resume_after_s=pr.getfloat("auto_resume_after_s", 5.0, minval=0.0, maxval=3600.0),
            auto_resume_max=pr.getint("auto_resume_max", 3, minval=0, maxval=100),
            codec=_codec(pr, "codec", "auto"), serial_pattern=_serial_pattern(pr),
            build_box_interlock=pr.getbool("build_box_interlock", True))

        notify = notify_settings(top, base)
        opcua = opcua_settings(top)
        top.check_unused()
        return cls(server=server, machine=machine, inkjet=inkjet, drive=drive, print=prt, notify=notify,
                   opcua=opcua, source=source)

    # -- derived -------------------------------------------------------------------------------
    @property
    def data_dir(self) -> Path:
        return self.server.data_dir

    def with_server(self, **kw) -> "Settings":
        """A copy with some server fields changed (e.g. the port actually bound)."""
        return replace(self, server=replace(self.server, **kw))

    def read_api_key(self) -> str | None:
        """The key if one is configured or was generated before; None if none exists yet. Never creates."""
        if self.server.api_key:
            return self.server.api_key.strip()
        f = self.server.api_key_file or (self.data_dir / API_KEY_FILE)
        try:
            key = f.read_text(encoding="utf-8").strip().splitlines()
        except FileNotFoundError:
            if self.server.api_key_file is not None:
                raise ConfigError(f"{self.source}: server.api_key_file: {f} does not exist; create it "
                                  f"with the key on its first line, or remove the setting to have one generated")
            return None
        except OSError as e:
            raise ConfigError(f"{self.source}: server.api_key_file: cannot read {f}: {e.strerror or e}")
        if not key or len(key[0].strip()) < 8:
            raise ConfigError(f"{f}: the API key file is empty or its key is shorter than 8 characters; "
                              f"put a key on its first line (or delete the file to have one generated)")
        return key[0].strip()

    def ensure_api_key(self) -> tuple[str, bool]:
        """The API key, generating ``data_dir/api_key`` (mode 0600) if none is configured.

        Returns ``(key, generated)``; ``generated`` is True the one time a new key was written.
        """
        key = self.read_api_key()
        if key is not None:
            return key, False
        self.data_dir.mkdir(parents=True, exist_ok=True)
        f = self.data_dir / API_KEY_FILE
        key = secrets.token_urlsafe(24)
        try:
            fd = os.open(f, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:         # another process generated it just now
            return self.read_api_key(), False
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(key + "\n")
        os.chmod(f, 0o600)
        return key, True


def _origin(x, where):
    if not isinstance(x, str) or not (x == "*" or x.startswith(("http://", "https://"))):
        raise ConfigError(f"{where}: must be an origin like 'http://192.168.1.20:8080' or '*', got {x!r}")
    return x.rstrip("/")


#: print.codec values: auto = codec 2 when the driver's hello reports it, else codec 1
CODEC_CHOICES = ("auto", 1, 2)


def _serial_pattern(sec: Section) -> str:
    from .serials import DEFAULT_PATTERN, check_pattern      # issue 22: part serials
    try:
        return check_pattern(sec.getstr("serial_pattern", DEFAULT_PATTERN), "serial_pattern")
    except ValueError as e:
        raise sec.error(None, str(e)) from None


def _codec(sec: Section, key: str, default) -> str | int:
    """``auto``, 1 or 2 (YAML gives 1/2 as numbers; "1"/"2" as strings are taken too)."""
    v = sec.get(key, default)
    if isinstance(v, str) and v.strip() in ("auto", "1", "2"):
        v = v.strip()
        return v if v == "auto" else int(v)
    if isinstance(v, int) and not isinstance(v, bool) and v in (1, 2):
        return v
    raise sec.error(key, f"value {v!r} is not one of: auto, 1, 2 (auto = codec 2 when the inkjet driver "
                         f"supports it, else codec 1; 1 = drop levels; 2 = coverage runs on the driver's "
                         f"drop tile, needs a protocol 1.1 driver)")


def _url(sec: Section, key: str, default: str, schemes: tuple) -> str:
    v = sec.getstr(key, default)
    if not v.startswith(schemes):
        raise sec.error(key, f"{v!r} is not a supported URL; it must start with one of: {', '.join(schemes)}")
    return v


def _access_settings(s: Section, base: Path) -> dict:
    """server keys of issue 15: key in URL, scrape token, TLS files, brute-force backoff."""
    out = {"allow_key_in_url": s.getbool("allow_key_in_url", False),
           "metrics_token": s.getstr("metrics_token", None),
           "auth_max_failures": s.getint("auth_max_failures", 5, minval=1, maxval=1000),
           "auth_backoff_max_s": s.getfloat("auth_backoff_max_s", 300.0, minval=1.0, maxval=86_400.0)}
    if out["metrics_token"] is not None and len(out["metrics_token"].strip()) < 16:
        raise s.error("metrics_token", "must be at least 16 characters (it opens GET /metrics); generate one "
                                       "with: python -c 'import secrets; print(secrets.token_urlsafe(24))'")
    for k in ("tls_cert", "tls_key"):
        v = s.getstr(k, None)
        out[k] = None if not v else (lambda q: q if q.is_absolute() else base / q)(Path(v).expanduser())
    if (out["tls_cert"] is None) != (out["tls_key"] is None):
        raise s.error("tls_cert" if out["tls_cert"] is None else "tls_key",
                      "set both server.tls_cert and server.tls_key (PEM files), or neither")
    for k in ("tls_cert", "tls_key"):
        if out[k] is not None and not out[k].is_file():
            raise s.error(k, f"{out[k]} is not a readable file; give the PEM file's path")
    return out
