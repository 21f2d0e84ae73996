"""The printer on the plant's network (issue 24): events with an outbox (webhooks, MQTT) and the OPC UA
server, composed by the daemon as one component: ``services = PlantServices(settings, store, engine,
machine)``, ``await services.start()``, ``services.status()``, ``await services.close()``.
Nothing here runs on the print path: a target that is down only grows its backlog."""
from __future__ import annotations

import logging

from .config import MqttTarget, NotifySettings, OpcUaSettings, WebhookTarget

log = logging.getLogger("helixhost.notify")

__all__ = ["PlantServices", "NotifySettings", "OpcUaSettings", "WebhookTarget", "MqttTarget"]


class PlantServices:
    def __init__(self, settings, store, engine, machine):
        self.settings, self.store, self.engine, self.machine = settings, store, engine, machine
        self.outbox = None
        self.opcua = None
        self.buildbox = None
        self.opcua_error: str | None = None
        self.unavailable: list[dict] = []   # targets configured whose extra is not installed: {"target", "error"}

    def printer_state(self) -> dict:
        """What the retained MQTT status and OPC UA show of the printer (cheap, on the loop)."""
        st = self.engine.status() if self.engine is not None else None
        st = st or {}
        return {"printer": st.get("state") or (self.engine.state if self.engine is not None else "unknown"),
                "job_id": st.get("job_id")}

    async def start(self) -> None:
        from ..buildbox import BuildBox               # the interlock, the idle drive, scheduled starts
        self.buildbox = BuildBox(self.settings, self.store, self.engine)
        await self.buildbox.start()
        ns = self.settings.notify
        sinks = []
        name = getattr(self.machine, "name", "helix")
        for h in ns.webhooks:
            from .webhook import WebhookSink
            sinks.append(WebhookSink(h))
        if ns.mqtt is not None:
            from ...extras import MissingExtra, need
            try:        # paho-mqtt: the extra helixhost[plant]; without it the daemon runs on, saying so
                need("paho.mqtt.client", "plant", "notify.mqtt (events to the plant's MQTT broker)", "paho-mqtt")
            except MissingExtra as e:
                self.unavailable.append({"target": ns.mqtt.target, "error": str(e), "backlog": None,
                                         "last_ok": None, "delivered": 0})
                log.error("notify: %s", e)
            else:
                from .mqtt import MqttSink
                sinks.append(MqttSink(ns.mqtt, name, status_fn=self.printer_state))
        if sinks:
            from .outbox import Outbox
            self.outbox = Outbox(self.store, sinks, source=name, max_backlog=ns.max_backlog)
            await self.outbox.start()
            log.info("notify: delivering events to %s", ", ".join(s.target for s in sinks))
        if self.settings.opcua.enabled:
            try:
                from .opcua import OpcUaServer
                self.opcua = OpcUaServer(self.settings, self.store, self.engine, self.machine)
                await self.opcua.start()
            except ImportError as e:
                self.opcua_error = (f"opcua.enabled is true but asyncua is not installed ({e}); install the "
                                    f"extra: pip install 'helixhost[opcua]'")
                log.error("%s", self.opcua_error)
            except Exception as e:
                self.opcua_error = f"the OPC UA server did not start: {type(e).__name__}: {e}"
                log.exception("%s", self.opcua_error)

    def status(self) -> dict:
        return {"targets": (self.outbox.status() if self.outbox is not None else []) + list(self.unavailable),
                "opcua": (self.opcua.status() if self.opcua is not None else
                          {"enabled": bool(self.settings.opcua.enabled), "error": self.opcua_error})}

    async def close(self) -> None:
        if self.opcua is not None:
            try:
                await self.opcua.close()
            except Exception:
                log.exception("closing the OPC UA server failed")
        if self.outbox is not None:
            await self.outbox.close()
        if self.buildbox is not None:
            await self.buildbox.close()
