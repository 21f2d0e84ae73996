"""Route components of the HTTP API: each module's ``add_routes(router, ctx)`` (see :mod:`helixhost.host.http`)."""
