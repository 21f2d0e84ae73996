"""The MQTT target (paho-mqtt; its network loop runs in its own thread, never on the daemon's event loop).

Topic layout (``<p>`` = ``notify.mqtt.prefix``, ``<m>`` = the machine profile's name):

| topic | QoS | retained | what |
|---|---|---|---|
| ``<p>/<m>/status`` | 1 | yes | ``{"online": true, "printer": "printing", "job_id": 7, "time": ...}``; the last will sets ``{"online": false}`` |
| ``<p>/<m>/events`` | 1 | no | every event (:func:`.outbox.event_payload`), in order, at least once: dedupe by ``id`` |
| ``<p>/<m>/events/<event>`` | 1 | no | the same event again under its name (``job.completed``), for consumers that filter by topic |

An event counts as delivered when the broker's PUBACK for it came back. After a reconnect (the broker
restarted, the network dropped) the daemon waits ``replay_delay_s`` for subscribers to come back, then
sends the last ``replay`` events again (same ids), so a subscriber whose session the broker lost in the
restart gets what it missed.
"""
from __future__ import annotations

import asyncio
import json
import logging
import threading
import time

log = logging.getLogger("helixhost.notify.mqtt")

__all__ = ["MqttSink"]


class MqttSink:
    PUBACK_TIMEOUT_S = 10.0

    def __init__(self, cfg, machine_name: str, status_fn=None):
        self.cfg = cfg
        self.target = cfg.target
        self.machine = machine_name
        self.base = f"{cfg.prefix}/{machine_name}"
        self.status_fn = status_fn          # () -> dict of the printer's state for the retained status
        self._client = None
        self._connected = threading.Event()
        self._lock = threading.Lock()
        self._connects = 0
        self._replay_at: float | None = None
        self.disconnects = 0
        self.last_error: str | None = None
        self._status_task: asyncio.Task | None = None
        self._last_status: str | None = None

    # -- paho callbacks (its thread) ----------------------------------------------------------------
    def _on_connect(self, client, userdata, flags, reason_code, properties=None):
        if getattr(reason_code, "is_failure", False):
            self.last_error = f"broker refused the connection: {reason_code}"
            return
        with self._lock:
            self._connects += 1
            if self._connects > 1:       # a reconnect: replay what a subscriber may have missed
                self._replay_at = time.monotonic() + self.cfg.replay_delay_s
        self._last_status = None
        self._connected.set()
        self.last_error = None
        log.info("mqtt: connected to %s:%d", self.cfg.host, self.cfg.port)

    def _on_disconnect(self, client, userdata, flags, reason_code, properties=None):
        if self._connected.is_set():
            self.disconnects += 1
            log.warning("mqtt: lost the broker %s:%d (%s); reconnecting", self.cfg.host, self.cfg.port, reason_code)
        self._connected.clear()

    # -- the sink -------------------------------------------------------------------------------
    async def start(self) -> None:
        import paho.mqtt.client as mqtt
        c = mqtt.Client(callback_api_version=mqtt.CallbackAPIVersion.VERSION2,
                        client_id=self.cfg.client_id or f"helixhost-{self.machine}", clean_session=True)
        if self.cfg.username:
            c.username_pw_set(self.cfg.username, self.cfg.password)
        c.will_set(f"{self.base}/status", json.dumps({"online": False, "machine": self.machine}), qos=1, retain=True)
        c.on_connect, c.on_disconnect = self._on_connect, self._on_disconnect
        c.reconnect_delay_set(1, 10)
        c.max_inflight_messages_set(20)
        self._client = c
        c.connect_async(self.cfg.host, self.cfg.port, keepalive=self.cfg.keepalive_s)
        c.loop_start()
        self._status_task = asyncio.get_running_loop().create_task(self._status_loop(), name="mqtt-status")

    def status(self) -> dict:
        return {"kind": "mqtt", "broker": f"{self.cfg.host}:{self.cfg.port}", "topic": f"{self.base}/events",
                "connected": self._connected.is_set(), "disconnects": self.disconnects, "broker_error": self.last_error}

    def take_replay(self) -> int:
        with self._lock:
            if self._replay_at is not None and time.monotonic() >= self._replay_at and self._connected.is_set():
                self._replay_at = None
                return self.cfg.replay
        return 0

    def _publish_wait(self, topic: str, payload: str, retain: bool = False) -> None:
        """Publish at QoS 1 and wait for the PUBACK (a worker thread)."""
        if not self._connected.wait(self.PUBACK_TIMEOUT_S):
            raise ConnectionError(f"not connected to the broker {self.cfg.host}:{self.cfg.port}"
                                  + (f" ({self.last_error})" if self.last_error else ""))
        info = self._client.publish(topic, payload, qos=1, retain=retain)
        if info.rc != 0:
            raise ConnectionError(f"publish to {topic} failed (paho rc {info.rc})")
        info.wait_for_publish(self.PUBACK_TIMEOUT_S)
        if not info.is_published():
            raise TimeoutError(f"no PUBACK from the broker for {topic} within {self.PUBACK_TIMEOUT_S:g} s")

    async def deliver(self, ev: dict) -> None:
        body = json.dumps(ev, sort_keys=True, separators=(",", ":"))
        await asyncio.to_thread(self._publish_wait, f"{self.base}/events", body)
        await asyncio.to_thread(self._publish_wait, f"{self.base}/events/{ev['event']}", body)

    async def _status_loop(self) -> None:
        """The retained status topic follows the printer's state (looked at every 0.5 s, sent on a change)."""
        while True:
            await asyncio.sleep(0.5)
            if not self._connected.is_set():
                continue
            st = {}
            try:
                st = dict(self.status_fn() or {}) if self.status_fn else {}
            except Exception as e:
                st = {"printer": "unknown", "error": str(e)}
            msg = json.dumps({"online": True, "machine": self.machine, **st}, sort_keys=True)
            if msg != self._last_status:
                try:
                    await asyncio.to_thread(self._publish_wait, f"{self.base}/status", msg, True)
                    self._last_status = msg
                except Exception as e:
                    log.debug("mqtt: status not published: %s", e)

    async def close(self) -> None:
        if self._status_task is not None:
            self._status_task.cancel()
        c = self._client
        if c is None:
            return
        try:
            if self._connected.is_set():
                await asyncio.to_thread(self._publish_wait, f"{self.base}/status",
                                        json.dumps({"online": False, "machine": self.machine}), True)
        except Exception:
            pass
        c.disconnect()
        c.loop_stop()
