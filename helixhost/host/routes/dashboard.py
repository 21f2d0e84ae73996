"""Route component: the operator's dashboard (``/``, ``/{file}``, ``/static/...`` from ``ctx.web_dir``),
open to everyone. Registered last: ``/{filename}`` would otherwise catch other routes."""
from __future__ import annotations

import logging
from pathlib import Path

from aiohttp import web

from ..http.errors import ApiError

log = logging.getLogger("helixhost.api")

STATIC_RE = r"[A-Za-z0-9_.-]+\.(?:html|js|mjs|css|png|svg|ico|json|map|woff2?|txt|webmanifest|jpg|webp)"
PLACEHOLDER = """<!doctype html><html lang="en"><head><meta charset="utf-8"><title>helixhost</title></head>
<body style="font-family:sans-serif;max-width:40em;margin:3em auto"><h1>helixhost</h1>
<p>The print host daemon is running. The dashboard files (helixhost/web/index.html) are not installed.</p>
<p>The API is described at <a href="/api/openapi.json">/api/openapi.json</a> (send the X-Api-Key header).</p>
</body></html>"""
NO_CACHE = {"Cache-Control": "no-cache"}


def web_file(web_dir: Path, rel: str) -> Path:
    """The dashboard file ``rel`` under ``web_dir`` (404 for anything else, a symlink out included)."""
    base = Path(web_dir).resolve()
    try:
        p = (base / rel).resolve()
    except (OSError, RuntimeError, ValueError):
        raise ApiError(404, "not_found", f"no dashboard file {rel!r}") from None
    if base not in p.parents or not p.is_file():
        raise ApiError(404, "not_found", f"no dashboard file {rel!r}")
    return p


def add_routes(router, ctx) -> None:
    async def index(request):
        f = ctx.web_dir / "index.html"
        if f.is_file():
            try:
                f = web_file(ctx.web_dir, "index.html")     # the same containment rule as every other file
            except ApiError:
                log.warning("%s leads out of the dashboard folder %s (symlink?): not served", f, ctx.web_dir)
            else:
                return web.FileResponse(f, headers=NO_CACHE)
        return web.Response(text=PLACEHOLDER, content_type="text/html")

    async def top_file(request):
        return web.FileResponse(web_file(ctx.web_dir, request.match_info["filename"]), headers=NO_CACHE)

    async def static(request):
        return web.FileResponse(web_file(ctx.web_dir, request.match_info["path"]), headers=NO_CACHE)

    router.add_get("/", index)
    router.add_get("/static/{path:.+}", static)
    router.add_get("/{filename:" + STATIC_RE + "}", top_file)
