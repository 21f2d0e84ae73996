"""The app factory of the HTTP core: the middlewares every request passes (errors -> one JSON shape, CORS,
authentication through ``ctx.access``) and the composition of the route components.

:func:`build_app` makes the ``aiohttp`` application, sets ``ctx.app`` and calls each component's
``add_routes(router, ctx)`` in the order given (a component adds its start/stop hooks on ``ctx.app``).
"""
from __future__ import annotations

import asyncio
import importlib
import logging
import traceback

from aiohttp import web

from .errors import HTTP_CODES, ApiError, error_response

__all__ = ["API_VERSION", "build_app", "error_middleware", "cors_middleware", "auth_middleware", "load_components"]

log = logging.getLogger("helixhost.api")
API_VERSION = "0.1"


def error_middleware(settings):
    @web.middleware
    async def mw_errors(request, handler):
        try:
            return await handler(request)
        except ApiError as e:
            resp = error_response(e.status, e.code, e.message, e.extra)
            resp.headers.update(e.headers)
            return resp
        except web.HTTPException as e:
            if e.status < 400:
                raise
            if e.status == 413:
                msg = (f"upload too large: the limit is {settings.server.upload_limit_mb:g} MB "
                       f"(server.upload_limit_mb)")
            elif e.status == 404:
                msg = f"no such route or file: {request.method} {request.path} (GET /api/openapi.json lists the API)"
            elif e.status == 405:
                msg = f"{request.method} is not allowed on {request.path}"
            else:
                msg = e.text or e.reason
            return error_response(e.status, HTTP_CODES.get(e.status, "http_error"), msg)
        except asyncio.CancelledError:
            raise
        except Exception as e:
            log.error("internal error in %s %s: %s\n%s", request.method, request.path, e, traceback.format_exc())
            return error_response(500, "internal", f"internal error: {type(e).__name__}: {e}; the daemon keeps "
                                                   f"running; see the log (GET /api/logs) and report it")
    return mw_errors


def cors_middleware(settings):
    @web.middleware
    async def mw_cors(request, handler):
        origins = settings.server.cors_origins
        origin = request.headers.get("Origin")
        allowed = bool(origin) and ("*" in origins or origin.rstrip("/") in origins)
        if request.method == "OPTIONS" and request.headers.get("Access-Control-Request-Method"):
            if not allowed:
                return error_response(403, "forbidden", f"origin {origin!r} is not in server.cors_origins")
            resp = web.Response(status=204)
        else:
            resp = await handler(request)
        if allowed:
            resp.headers["Access-Control-Allow-Origin"] = origin
            resp.headers["Vary"] = "Origin"
            resp.headers["Access-Control-Allow-Headers"] = "X-Api-Key, Content-Type"
            resp.headers["Access-Control-Allow-Methods"] = "GET, POST, DELETE, OPTIONS"
            resp.headers["Access-Control-Expose-Headers"] = "WWW-Authenticate, Retry-After"
        return resp
    return mw_cors


def auth_middleware(access):
    @web.middleware
    async def mw_auth(request, handler):
        await access.authenticate(request)     # raises 401/403/429; sets request["principal"]
        return await handler(request)
    return mw_auth


def load_components(names, package: str | None = None) -> list:
    """The component modules named (``.routes.printer`` relative to ``package``); each must have add_routes."""
    mods = []
    for name in names:
        mod = importlib.import_module(name, package)
        if not callable(getattr(mod, "add_routes", None)):
            raise TypeError(f"route component {mod.__name__} has no add_routes(router, ctx)")
        mods.append(mod)
    return mods


def build_app(ctx, components, *, outer=(), client_max_size: int = 1024 ** 2) -> web.Application:
    """The application: middlewares ``outer`` (e.g. the audit), errors, CORS, auth (``ctx.access``); then each
    component's routes in order."""
    app = web.Application(middlewares=[*outer, error_middleware(ctx.settings), cors_middleware(ctx.settings),
                                       auth_middleware(ctx.access)], client_max_size=client_max_size)
    ctx.app = app
    for mod in components:
        mod.add_routes(app.router, ctx)
    return app
