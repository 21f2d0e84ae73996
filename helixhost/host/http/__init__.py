"""The HTTP core at the bottom of the API: errors, the event hub, JSON helpers.

Route components (one module per feature) import from here, never from :mod:`helixhost.host.api`.
A component exposes ``add_routes(router, ctx)``; ``ctx`` is the API object and offers, as its public
surface for components: ``ctx.store``, ``ctx.settings``, ``ctx.engine``, ``ctx.hub``, ``ctx.access``,
``ctx.machine_profile()`` (the daemon's Machine), ``await ctx.call(fn, *a)`` (a store call on a worker
thread, errors mapped to ApiError), ``await ctx.json_body(request)``, ``ctx.job_id(request)``,
``ctx.publish_job(event, job, **extra)``.
"""
from .errors import HTTP_CODES, ApiError, EngineUnavailable, error_response
from .hub import Hub
from .jsonutil import jsonable

__all__ = ["ApiError", "EngineUnavailable", "error_response", "HTTP_CODES", "Hub", "jsonable"]
