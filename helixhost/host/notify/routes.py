"""``GET /api/notify``: each delivery target's cursor, backlog, last delivery and error, and the OPC UA
server's state (the dashboard's "Plant network" card)."""
from __future__ import annotations

from aiohttp import web

from ..http.jsonutil import jsonable

__all__ = ["add_routes"]


def add_routes(router, ctx) -> None:
    async def notify_status(request):
        plant = request.app.get("plant") if hasattr(request.app, "get") else None
        if plant is None:
            return web.json_response({"targets": [], "opcua": {"enabled": False}, "note": "not started"})
        return web.json_response(jsonable(plant.status()))

    router.add_get("/api/notify", notify_status)


def openapi_paths(_op, _json) -> dict:
    return {"/api/notify": {"get": _op("Event delivery targets (cursor, backlog, last delivery, error) and the OPC UA "
                                       "server", {"200": _json("targets, opcua")}, tag="printer")}}
