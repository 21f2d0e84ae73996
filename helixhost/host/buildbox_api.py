"""The build box's routes (issue 24, :mod:`.buildbox`): ``GET /api/printer/build_box`` (its state, the job that
filled it, the last confirmation, the idle drive) and ``POST /api/printer/build_box``
``{"action": "open"|"emptied"|"exchanged", "note": "..."}`` (operator; audited like every POST)."""
from __future__ import annotations

import asyncio

from aiohttp import web

from . import buildbox
from .http.errors import ApiError
from .http.jsonutil import jsonable

__all__ = ["add_routes", "openapi_paths"]


def add_routes(router, ctx) -> None:
    def component(request):
        plant = request.app.get("plant")
        return getattr(plant, "buildbox", None) if plant is not None else None

    async def get(request):
        st = await ctx.call(buildbox.box_state, ctx.store)
        bb = component(request)
        st["interlock"] = bool(bb.enabled) if bb is not None else True
        st["idle_disable_s"] = bb.idle_disable_s if bb is not None else None
        return web.json_response(jsonable(st))

    async def post(request):
        body = await ctx.json_body(request)
        action = body.get("action")
        if action not in buildbox.ACTIONS:
            raise ApiError(400, "bad_request", f'give the action: {{"action": "{"|".join(buildbox.ACTIONS)}"}} '
                                               f'("open" before reaching in, "emptied" or "exchanged" after)')
        note = body.get("note")
        if note is not None and not isinstance(note, str):
            raise ApiError(400, "bad_request", '"note" must be text')
        bb = component(request)
        ctl = bb._controller() if bb is not None else None
        if ctl is not None and bb.busy(ctl) and ctl.state not in ("idle", "error"):
            raise ApiError(409, "conflict", f"the printer is {ctl.state} (job {ctl.job_id}): the build box may be "
                                            f"opened only with no job in hand; pause is not enough, abort or let it end")
        if ctl is not None:
            try:
                await asyncio.wait_for(bb.disable_drive(ctl, f"build box {action}"), 10)
            except Exception as e:
                raise ApiError(503, "drive", f"the drive could not be switched off before the box is opened "
                                             f"({type(e).__name__}: {e}); do not reach in; check the drive") from None
        from .access import PRINCIPAL
        p = request.get(PRINCIPAL)
        st = await ctx.call(buildbox.record, ctx.store, action, getattr(p, "name", None), note)
        return web.json_response(jsonable(st))

    router.add_get("/api/printer/build_box", get)
    router.add_post("/api/printer/build_box", post)


def openapi_paths(_op, _json, _err) -> dict:
    return {"/api/printer/build_box": {
        "get": _op("The build box: full/empty/open, the job that filled it, the last confirmation",
                   {"200": _json("state, job, last, interlock, idle_disable_s")}, tag="printer"),
        "post": _op("Open the build box (the drive goes limp first) or confirm it emptied/exchanged",
                    {"200": _json("the new state"), "400": _err("no such action"),
                     "409": _err("a job is in hand"), "503": _err("the drive could not be switched off")},
                    tag="printer", body={"required": True, "content": {"application/json": {"schema": {
                        "type": "object", "properties": {"action": {"type": "string", "enum": list(buildbox.ACTIONS)},
                                                         "note": {"type": "string"}}}}}})}}
