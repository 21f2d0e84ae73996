"""Route components of the HTTP API: each module's ``add_routes(router, ctx)`` mounts its routes on the
aiohttp router with ``ctx`` the API (its public surface: store, settings, machine_profile(), call(), ...)."""
