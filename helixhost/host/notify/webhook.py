"""A webhook target: every event as one HTTP POST of JSON, signed with HMAC-SHA256.

Headers a receiver checks::

    Content-Type: application/json
    X-Helixhost-Event: job.completed
    X-Helixhost-Event-Id: 812                 (dedupe by this: a delivery may come again)
    X-Helixhost-Signature-256: sha256=<hex>   (HMAC-SHA256 of the raw body, key = the hook's secret)

Any 2xx answer acknowledges the event; anything else, or no answer within ``timeout_s``, is retried with
backoff by the outbox (:mod:`.outbox`).
"""
from __future__ import annotations

import hashlib
import hmac
import json

__all__ = ["WebhookSink", "sign"]


def sign(secret: str, body: bytes) -> str:
    return "sha256=" + hmac.new(secret.encode("utf-8"), body, hashlib.sha256).hexdigest()


class WebhookSink:
    def __init__(self, cfg, user_agent: str = "helixhost"):
        self.cfg = cfg
        self.target = cfg.target
        self.user_agent = user_agent
        self._session = None
        self.last_status: int | None = None

    async def start(self) -> None:
        import aiohttp
        self._session = aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=self.cfg.timeout_s))

    def status(self) -> dict:
        return {"kind": "webhook", "url": self.cfg.url, "last_status": self.last_status}

    async def deliver(self, ev: dict) -> None:
        body = json.dumps(ev, sort_keys=True, separators=(",", ":")).encode()
        headers = {"Content-Type": "application/json", "User-Agent": self.user_agent,
                   "X-Helixhost-Event": ev["event"], "X-Helixhost-Event-Id": str(ev["id"]),
                   "X-Helixhost-Signature-256": sign(self.cfg.secret, body)}
        async with self._session.post(self.cfg.url, data=body, headers=headers) as r:
            self.last_status = r.status
            await r.read()
            if not 200 <= r.status < 300:
                raise RuntimeError(f"{self.cfg.url} answered HTTP {r.status}")

    async def close(self) -> None:
        if self._session is not None:
            await self._session.close()
