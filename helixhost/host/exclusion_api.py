"""Route component: excluding a part mid-print: ``POST /api/jobs/{id}/exclude`` ``{"part": index or label}``
(role operator; helixhost.host.exclusion)."""
from __future__ import annotations

import asyncio

from aiohttp import web

from .http.errors import ApiError


async def exclude_part(api, request):
    """200 ``{"job": ..., "exclusion": {"part", "label", "from_line", "message"}}``; 400 without a part,
    404 for no such job, 409 when the job is not the print in progress or the part is unknown/excluded."""
    jid = api.job_id(request)
    body = await api.json_body(request)
    part = body.get("part")
    if part is None or isinstance(part, bool) or not isinstance(part, (int, str)):
        raise ApiError(400, "bad_request", 'name the part to exclude: {"part": 2} (its index, as GET '
                                           '/api/jobs/{id}/estimate lists the parts) or {"part": "<label>"}')
    job = await api.call(api.store.get_job, jid)
    if job["state"] not in ("printing", "paused"):
        raise ApiError(409, "illegal_transition", f"cannot exclude a part of job {jid}: it is {job['state']}; "
                                                  f"only a printing or paused job can exclude a part")
    ctl = await api.engine.get(api.timeout)
    try:
        ex = await asyncio.wait_for(ctl.exclude(jid, part), api.timeout)
    except Exception as e:
        raise api.engine_error("exclude a part of", jid, e) from None
    job = await api.call(api.store.get_job, jid)
    api.publish_job("exclude", job, exclusion=ex)
    return web.json_response({"job": job, "exclusion": ex, "message": ex.get("message", "")})


def add_routes(router, ctx) -> None:
    async def job_exclude(request):
        return await exclude_part(ctx, request)
    router.add_post("/api/jobs/{id}/exclude", job_exclude)
