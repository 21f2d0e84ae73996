"""The event hub: one bounded outgoing queue per WebSocket client."""
from __future__ import annotations

import asyncio

__all__ = ["Hub"]


class Hub:
    """One outgoing queue per WebSocket client; ``publish(msg)`` to all (slow clients drop messages)."""

    def __init__(self):
        self.clients: set[asyncio.Queue] = set()

    def add(self) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue(500)
        self.clients.add(q)
        return q

    def remove(self, q) -> None:
        self.clients.discard(q)

    def publish(self, msg: dict) -> None:
        for q in list(self.clients):
            try:
                q.put_nowait(msg)
            except asyncio.QueueFull:
                pass
