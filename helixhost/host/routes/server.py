"""Route component: the server itself: ``GET /api/version``, ``/api/openapi.json``, ``/api/logs``."""
from __future__ import annotations

from aiohttp import web

from ... import __version__
from ..http.jsonutil import query_int
from ..http.app import API_VERSION
from ..openapi import spec as openapi_spec


def add_routes(router, ctx) -> None:
    async def version(request):
        return web.json_response({"server": "helixhost", "api": API_VERSION, "version": __version__,
                                  "text": f"helixhost {__version__}",
                                  "upload_limit_mb": ctx.settings.server.upload_limit_mb,
                                  "scheduling": ctx.scheduling})

    async def openapi(request):
        return web.json_response(openapi_spec())

    async def logs(request):
        n = query_int(request, "lines", 200, "/api/logs?lines=100")
        lines = ctx.ring.lines(min(n, 100_000)) if ctx.ring is not None else []
        return web.json_response({"lines": lines})

    router.add_get("/api/version", version)
    router.add_get("/api/openapi.json", openapi)
    router.add_get("/api/logs", logs)
