"""The print engine's events, for whoever in the API follows them (the WebSocket fan-out, the fault counter
of ``/metrics``): one subscription, handed out as an async iterator, given back when the follower stops."""
from __future__ import annotations

from .errors import ApiError

__all__ = ["engine_events"]


async def engine_events(engine, wait_s: float = 3600.0):
    """Yield each event dict of the engine's controller (waits up to ``wait_s`` for the engine; nothing when it
    is unavailable or cannot be subscribed to)."""
    try:
        ctl = await engine.get(timeout=wait_s)
    except ApiError:
        return
    sub = getattr(ctl, "subscribe", None)
    if sub is None:
        return
    q = sub()
    try:
        while True:
            ev = await q.get()
            if isinstance(ev, dict):
                yield ev
    finally:
        try:
            ctl.unsubscribe(q)
        except Exception:
            pass
