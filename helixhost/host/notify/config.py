"""The ``notify:`` and ``opcua:`` sections of the daemon settings (issue 24), read like every other section:
typed, bounded, unknown keys refused, every error naming the file and the key.

```yaml
notify:
  max_backlog: 100000      # events a target may fall behind before the oldest are skipped (with a warning)
  webhooks:
    - name: mes            # a name for the dashboard and the cursor (letters, digits, - and _)
      url: https://mes.plant/hooks/helix
      secret_file: /etc/helixhost/mes.secret   # or secret: ... (>= 16 characters); HMAC-SHA256 key
      timeout_s: 10
  mqtt:
    host: 127.0.0.1
    port: 1883
    prefix: helixhost      # topics: <prefix>/<machine>/status (retained), <prefix>/<machine>/events
    client_id: helixhost-<machine>
    username: ...          # optional, with password or password_file
    replay: 200            # events sent again after a reconnect (consumers dedupe by id)
    replay_delay_s: 5      # how long after a reconnect the replay waits (a subscriber resubscribing)
opcua:
  enabled: false
  endpoint: opc.tcp://127.0.0.1:4840/helixhost
  allow_anonymous: false   # users are the API keys: user name = key name, password = the key
```
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from ...config import Section

__all__ = ["WebhookTarget", "MqttTarget", "NotifySettings", "OpcUaSettings", "notify_settings", "opcua_settings"]

_NAME = re.compile(r"^[A-Za-z0-9_-]{1,40}$")


@dataclass(frozen=True)
class WebhookTarget:
    name: str
    url: str
    secret: str = field(repr=False)
    timeout_s: float = 10.0

    @property
    def target(self) -> str:
        return f"webhook:{self.name}"


@dataclass(frozen=True)
class MqttTarget:
    host: str = "127.0.0.1"
    port: int = 1883
    prefix: str = "helixhost"
    client_id: str | None = None
    username: str | None = None
    password: str | None = field(default=None, repr=False)
    keepalive_s: int = 10
    replay: int = 200
    replay_delay_s: float = 5.0

    @property
    def target(self) -> str:
        return "mqtt"


@dataclass(frozen=True)
class NotifySettings:
    max_backlog: int = 100_000
    webhooks: tuple = ()
    mqtt: MqttTarget | None = None

    @property
    def targets(self) -> list:
        return [*self.webhooks, *([self.mqtt] if self.mqtt is not None else [])]


@dataclass(frozen=True)
class OpcUaSettings:
    enabled: bool = False
    endpoint: str = "opc.tcp://127.0.0.1:4840/helixhost"
    allow_anonymous: bool = False
    update_s: float = 0.5


def _secret(sec: Section, base: Path, min_len: int = 16) -> str:
    lit = sec.getstr("secret", None)
    path = sec.getstr("secret_file", None)
    if (lit is None) == (path is None):
        raise sec.error("secret", "set exactly one of secret or secret_file (the HMAC-SHA256 key)")
    if path is not None:
        p = Path(os.path.expandvars(path)).expanduser()
        p = p if p.is_absolute() else base / p
        try:
            lit = p.read_text().strip().splitlines()[0] if p.read_text().strip() else ""
        except OSError as e:
            raise sec.error("secret_file", f"cannot read {p}: {e.strerror or e}") from None
    if len(lit) < min_len:
        raise sec.error("secret" if path is None else "secret_file", f"the secret must be at least {min_len} characters")
    return lit


def notify_settings(top: Section, base: Path) -> NotifySettings:
    n = top.getsection("notify", {})
    max_backlog = n.getint("max_backlog", 100_000, minval=100, maxval=100_000_000)
    hooks, names = [], set()
    for i, h in enumerate(n.getsections("webhooks", [])):
        name = h.getstr("name")
        if not _NAME.match(name):
            raise h.error("name", f"{name!r}: use 1-40 letters, digits, - or _")
        if name in names:
            raise h.error("name", f"{name!r} is used by another webhook")
        names.add(name)
        url = h.getstr("url")
        if not url.startswith(("http://", "https://")):
            raise h.error("url", f"{url!r}: a webhook URL starts with http:// or https://")
        hooks.append(WebhookTarget(name=name, url=url, secret=_secret(h, base),
                                   timeout_s=h.getfloat("timeout_s", 10.0, above=0.0, maxval=300.0)))
        h.check_unused()
    mqtt = None
    n._used.add("mqtt")                 # optional: absent or empty = no MQTT
    if n.data.get("mqtt") is not None:
        m = n.getsection("mqtt")
        password = m.getstr("password", None)
        pf = m.getstr("password_file", None)
        if password is not None and pf is not None:
            raise m.error("password", "set either password or password_file, not both")
        if pf is not None:
            try:
                password = Path(pf).expanduser().read_text().strip()
            except OSError as e:
                raise m.error("password_file", f"cannot read {pf}: {e.strerror or e}") from None
        prefix = m.getstr("prefix", "helixhost").strip("/")
        if not prefix or any(c in prefix for c in "#+"):
            raise m.error("prefix", f"{prefix!r}: a topic prefix is not empty and has no # or +")
        mqtt = MqttTarget(host=m.getstr("host", "127.0.0.1"), port=m.getint("port", 1883, minval=1, maxval=65535),
                          prefix=prefix, client_id=m.getstr("client_id", None), username=m.getstr("username", None),
                          password=password, keepalive_s=m.getint("keepalive_s", 10, minval=2, maxval=3600),
                          replay=m.getint("replay", 200, minval=0, maxval=100_000),
                          replay_delay_s=m.getfloat("replay_delay_s", 5.0, minval=0.0, maxval=600.0))
    return NotifySettings(max_backlog=max_backlog, webhooks=tuple(hooks), mqtt=mqtt)


def opcua_settings(top: Section) -> OpcUaSettings:
    o = top.getsection("opcua", {})
    ep = o.getstr("endpoint", OpcUaSettings.endpoint)
    if not ep.startswith("opc.tcp://"):
        raise o.error("endpoint", f"{ep!r}: an OPC UA endpoint starts with opc.tcp://")
    return OpcUaSettings(enabled=o.getbool("enabled", False), endpoint=ep,
                         allow_anonymous=o.getbool("allow_anonymous", False),
                         update_s=o.getfloat("update_s", 0.5, minval=0.05, maxval=10.0))
