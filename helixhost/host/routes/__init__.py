"""The API's route components, one module per feature (printer, files, jobs, control, websocket, server,
dashboard). Each exposes ``add_routes(router, ctx)`` and imports only the HTTP core
(:mod:`helixhost.host.http`), :mod:`.common` and the layers below; none imports another component or
:mod:`helixhost.host.api`, which composes them from its ``COMPONENTS`` table."""
