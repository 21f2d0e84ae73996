"""Independent receivers for the plant-network tests (issue 24): a real mosquitto broker on a free loopback
port, Debian's ``mosquitto_sub`` as the subscriber, and a plain HTTP receiver (``http.server``) that checks
each webhook's HMAC-SHA256 itself. None of them shares code with helixhost's notifier."""
from __future__ import annotations

import hashlib
import hmac
import http.server
import json
import shutil
import subprocess
import threading
from pathlib import Path

from conftest import free_port, needs, wait_port, wait_until


def need_mosquitto():
    """The mark for tests that need a real broker and an independent subscriber."""
    return needs(None if shutil.which("mosquitto") and shutil.which("mosquitto_sub") else
                 "mosquitto and mosquitto_sub are not installed (apt-get install mosquitto mosquitto-clients)")


class Broker:
    """mosquitto on 127.0.0.1:<free port>, restartable on the same port."""

    def __init__(self, procs, tmp: Path):
        self.procs, self.port = procs, free_port()
        self.conf = tmp / "mosquitto.conf"
        self.conf.write_text(f"listener {self.port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
        self.log = tmp / "mosquitto.log"
        self.proc = None
        self.start()

    def start(self) -> None:
        self.proc = self.procs.start(["mosquitto", "-c", str(self.conf)], stdout=open(self.log, "ab"),
                                     stderr=subprocess.STDOUT)
        wait_port(self.port, 15, self.proc)

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(10)


class Subscriber:
    """``mosquitto_sub -v`` on a topic, every message kept as (topic, payload)."""

    def __init__(self, procs, port: int, topic: str, out: Path):
        self.out = out
        self.proc = procs.start(["mosquitto_sub", "-h", "127.0.0.1", "-p", str(port), "-q", "1", "-v", "-t", topic,
                                 "-i", f"test-sub-{port}-{out.stem}"],  # one id each: two clients with one id kick each other off
                                stdout=open(out, "ab"), stderr=subprocess.STDOUT)

    def messages(self) -> list[tuple[str, str]]:
        out = []
        for line in self.out.read_text(errors="replace").splitlines():
            topic, _, payload = line.partition(" ")
            out.append((topic, payload))
        return out

    def events(self, topic_suffix: str = "/events") -> list[dict]:
        evs = []
        for topic, payload in self.messages():
            if topic.endswith(topic_suffix):
                try:
                    evs.append(json.loads(payload))
                except ValueError:
                    pass
        return evs


class WebhookReceiver:
    """An HTTP server on 127.0.0.1 that records every POST and checks its signature with the shared secret;
    ``fail_with`` (an HTTP status) makes it refuse deliveries while set."""

    def __init__(self, secret: str):
        self.secret = secret.encode()
        self.received: list[dict] = []
        self.bad_signatures = 0
        self.fail_with: int | None = None
        outer = self

        class H(http.server.BaseHTTPRequestHandler):
            def do_POST(self):
                body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
                if outer.fail_with:
                    self.send_response(outer.fail_with)
                    self.end_headers()
                    return
                want = "sha256=" + hmac.new(outer.secret, body, hashlib.sha256).hexdigest()
                if not hmac.compare_digest(want, self.headers.get("X-Helixhost-Signature-256", "")):
                    outer.bad_signatures += 1
                    self.send_response(401)
                    self.end_headers()
                    return
                ev = json.loads(body)
                ev["_header_id"] = self.headers.get("X-Helixhost-Event-Id")
                outer.received.append(ev)
                self.send_response(204)
                self.end_headers()

            def log_message(self, *a):
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), H)
        self.port = self.server.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}/hook"
        self._t = threading.Thread(target=self.server.serve_forever, daemon=True)
        self._t.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def store_event_ids(db: Path, first_id: int = 0) -> list[tuple[int, int | None, str, str]]:
    """The events the daemon's database holds, read with sqlite3 directly (not through helixhost)."""
    import sqlite3
    c = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return [tuple(r) for r in c.execute("SELECT id, job_id, kind, message FROM events WHERE id > ? ORDER BY id",
                                            (first_id,))]
    finally:
        c.close()


__all__ = ["Broker", "Subscriber", "WebhookReceiver", "need_mosquitto", "store_event_ids", "wait_until"]
