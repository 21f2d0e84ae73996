"""Consumables and maintenance over HTTP (issue 23), the check before a job starts, and their /metrics samples.

- ``GET /api/consumables`` (viewer): materials, machine counters, per-head health and drop strip, the plan,
  warnings: what the dashboard card shows.
- ``GET /api/materials`` (viewer); ``POST /api/materials/{kind}/load`` ``{"amount", "lot", "low"?, "note"?}``
  (operator); ``POST /api/materials/{kind}/set`` ``{"amount", "lot"?, "low"?, "note"?}`` (admin: a correction).
- ``GET /api/maintenance`` (viewer); ``POST /api/maintenance/{name}/done`` ``{"note"?}`` (operator).
- ``GET /api/heads`` (viewer): head health and the nozzle-check history.

:func:`pre_start` runs before ``POST /api/jobs/{id}/start`` of a queued job: the job's estimate (exact
binder; cached with ``GET /api/jobs/{id}/estimate``) against what is on hand -> 409 ``materials_short`` with
the figures (``short``), unless the body says ``{"override": true}`` (kept in the audit trail and as a job
event); an overdue ``blocking: true`` maintenance item -> 409 ``maintenance_overdue``; overdue items, low
materials and weak heads become ``warning`` events of the job.
"""
from __future__ import annotations

import asyncio
import json
import logging

from aiohttp import web

from ..http import ApiError
from .. import headhealth, ledger, maintenance, materials

log = logging.getLogger("helixhost.consumables")
STRIP_BINS = 64


def _who(request):
    from ..access import PRINCIPAL
    p = request.get(PRINCIPAL)
    return getattr(p, "name", None), getattr(p, "role", None)


def snapshot(store, machine) -> dict:
    """Everything the card shows (runs on a worker thread)."""
    mats = materials.listing(store)
    cnt = maintenance.counters(store, machine)
    noz = ledger.machine_totals(store, machine.name)["nozzles"]
    heads = headhealth.health(store, machine)
    for h, hd in zip(heads, machine.heads):
        seg = noz[hd.first:hd.stop] if noz else [0] * hd.nozzles
        edges = [(i * hd.nozzles) // STRIP_BINS for i in range(STRIP_BINS + 1)]
        h["strip"] = [int(sum(seg[a:b])) for a, b in zip(edges, edges[1:])]
        h["drops"] = int(sum(seg))
    plan = maintenance.plan(store, machine)
    warnings = [f"{m['kind']} is low: {m['on_hand']:.2f} {m['unit']} on hand (lot {m['lot']})" for m in mats if m["low"]]
    warnings += [p["message"] for p in plan if p["state"] == "overdue"]
    warnings += [w for h in heads for w in h["warnings"]]
    return {"machine": machine.name, "materials": mats, "counters": cnt, "heads": heads, "maintenance": plan,
            "warnings": warnings}


def _estimate(ctx, jid: int, job: dict) -> dict:
    """The job's estimate with the exact binder (the cache GET /api/jobs/{id}/estimate fills, same key)."""
    from pathlib import Path
    from ...geometry.model import Job, Part, normalize_units
    from ...planning.estimate import estimate
    f = job["file"]
    src = f if f.startswith("builtin:") else str(ctx.store.file_path(f))
    units = (job.get("options") or {}).get("units", "mm")
    sha = f if f.startswith("builtin:") else ctx.store.get_file(f)["sha256"]
    cache = ctx.__dict__.setdefault("_estimate_cache", {})
    key = (jid, sha, units, "1")
    if key not in cache:
        model = src
        if units != "mm" and not src.startswith("builtin:") and Path(src).suffix.lower() not in (".yaml", ".yml"):
            model = Job(name=Path(src).stem, parts=[Part(Path(src), normalize_units(units, src))], source=src)
        d = estimate(model, ctx.machine_profile(), preflight=True, workers=1,
                     accel_rps2=ctx.settings.print.accel_rps2).to_dict()
        d["job_id"] = jid
        cache[key] = d
    return cache[key]


async def pre_start(ctx, request, jid: int) -> list[str]:
    """Refuse a start the materials or a blocking maintenance item do not allow (ApiError); the warnings."""
    body = await ctx.json_body(request) if request.can_read_body else {}
    override = bool(body.get("override")) if isinstance(body, dict) else False
    store, machine = ctx.store, ctx.machine_profile()
    job = await ctx.call(store.get_job, jid)
    plan = await ctx.call(maintenance.plan, store, machine)
    block = [p for p in plan if p["state"] == "overdue" and p["blocking"]]
    if block:
        raise ApiError(409, "maintenance_overdue", f"job {jid} not started: " + "; ".join(p["message"] for p in block)
                       + ": do it, then `helixhost maintenance done ITEM` (POST /api/maintenance/{name}/done)",
                       extra={"items": [p["item"] for p in block]})
    warnings = [p["message"] for p in plan if p["state"] == "overdue"]
    if job["state"] == "queued":
        mats = await ctx.call(materials.listing, store)
        if any(m["loaded_ever"] for m in mats):
            try:
                est = await asyncio.to_thread(_estimate, ctx, jid, job)
            except Exception as e:        # the start itself will say what is wrong with the model
                log.warning("job %s: no estimate for the materials check: %s", jid, e)
                est = None
            short = [] if est is None else await ctx.call(materials.shortfalls, store, materials.needs_of(est, machine))
            if short and not override:
                raise ApiError(409, "materials_short", f"job {jid} not started: it would run out: "
                               + "; ".join(s["message"] for s in short) + ". Load more (helixhost materials load "
                               "KIND AMOUNT --lot LOT), or start it anyway with {\"override\": true}",
                               extra={"short": short})
            if short:
                who, role = _who(request)
                detail = json.dumps({"override": "materials_short", "short": short})
                await ctx.call(store.audit_add, who, role, request.remote, "POST",
                               f"/api/jobs/{jid}/start#override", 200, detail)
                msg = f"started by {who} ({role}) although it would run out: " + "; ".join(s["message"] for s in short)
                await ctx.call(store.add_event, jid, "materials_override", msg)
                warnings.append(msg)
            warnings += [f"{m['kind']} is low: {m['on_hand']:.2f} {m['unit']} on hand" for m in mats if m["low"]]
    heads = await ctx.call(headhealth.health, store, machine)
    warnings += [w for h in heads for w in h["warnings"]]
    for w in warnings:
        await ctx.call(store.add_event, jid, "warning", w)
    if warnings:
        ctx.hub.publish({"type": "consumables", "event": "warning", "job_id": jid, "warnings": warnings})
    return warnings


async def metrics_samples(ctx, x) -> None:
    """The consumables' families on /metrics (``x``: helixhost.host.metrics.Exposition)."""
    try:
        s = await ctx.call(snapshot, ctx.store, ctx.machine_profile())
    except Exception as e:
        log.warning("consumables metrics left out: %s", e)
        return
    x.family("helixhost_material_on_hand", "gauge", "material on hand (binder/activator ml, sand kg)",
             [({"kind": m["kind"], "unit": m["unit"], "lot": m["lot"] or ""}, m["on_hand"]) for m in s["materials"]
              if m["loaded_ever"]])
    x.family("helixhost_material_low", "gauge", "1 when a material is at or below its low level",
             [({"kind": m["kind"]}, m["low"]) for m in s["materials"] if m["loaded_ever"]])
    c = s["counters"]
    x.counter("helixhost_drops_fired_total", "drops the driver fired (the fired ledger)", c["drops"])
    x.counter("helixhost_binder_fired_ml_total", "binder the driver fired (drops x drop volumes)", c["binder_ml"])
    x.counter("helixhost_revolutions_total", "revolutions printed", c["revolutions"])
    x.counter("helixhost_leadscrew_travel_mm_total", "lead-screw travel while printing", c["travel_mm"])
    x.counter("helixhost_printing_seconds_total", "time printing (lines fired / line rate)", c["hours"] * 3600.0)
    x.family("helixhost_head_drops_total", "counter", "drops fired per head",
             [({"head": str(h["head"])}, h["drops"]) for h in s["heads"]])
    x.family("helixhost_head_health", "gauge", "head health 0-10 from its nozzles out",
             [({"head": str(h["head"])}, h["score"]) for h in s["heads"]])
    x.family("helixhost_head_nozzles_out", "gauge", "nozzles out per head",
             [({"head": str(h["head"])}, h["out"]) for h in s["heads"]])
    x.family("helixhost_maintenance_due_ratio", "gauge", "use since last done / interval (>= 1 overdue)",
             [({"item": p["item"]}, p["fraction"]) for p in s["maintenance"]])
    x.family("helixhost_maintenance_overdue", "gauge", "1 when the item is overdue",
             [({"item": p["item"], "blocking": str(p["blocking"]).lower()}, p["state"] == "overdue")
              for p in s["maintenance"]])


def add_routes(router, ctx) -> None:
    if hasattr(ctx, "start_checks"):
        ctx.start_checks.append(pre_start)      # the materials and maintenance check before every start
    if hasattr(ctx, "metrics_sources"):
        ctx.metrics_sources.append(metrics_samples)   # materials, counters, heads, maintenance in /metrics
    def _kind(request) -> str:
        try:
            return materials._kind(request.match_info["kind"])
        except materials.MaterialError as e:
            raise ApiError(404, "not_found", str(e)) from None

    async def consumables(request):
        return web.json_response(await ctx.call(snapshot, ctx.store, ctx.machine_profile()))

    async def list_materials(request):
        return web.json_response({"materials": await ctx.call(materials.listing, ctx.store),
                                  "loads": await ctx.call(materials.loads, ctx.store, 20)})

    def _change(fn):
        async def handler(request):
            kind = _kind(request)
            body = await ctx.json_body(request)
            if "amount" not in body:
                raise ApiError(400, "bad_request", f'give the amount: {{"amount": 500, "lot": "B-2026-11"}} '
                                                   f'({kind} in {materials.KINDS[kind]})')
            who, _ = _who(request)
            try:
                m = await ctx.call(fn, ctx.store, kind, body.get("amount"), body.get("lot"), body.get("low"), who,
                                   body.get("note"))
            except materials.MaterialError as e:
                raise ApiError(400, "bad_request", str(e)) from None
            ctx.hub.publish({"type": "consumables", "event": "material", "material": m})
            return web.json_response({"material": m, "message": f"{kind}: {m['on_hand']:.2f} {m['unit']} on hand"})
        return handler

    async def get_plan(request):
        return web.json_response({"maintenance": await ctx.call(maintenance.plan, ctx.store, ctx.machine_profile()),
                                  "log": await ctx.call(maintenance.log, ctx.store, 20)})

    async def item_done(request):
        body = await ctx.json_body(request)
        who, _ = _who(request)
        try:
            it = await ctx.call(maintenance.done, ctx.store, ctx.machine_profile(), request.match_info["name"],
                                who, body.get("note"))
        except maintenance.MaintenanceError as e:
            raise ApiError(404, "not_found", str(e)) from None
        ctx.hub.publish({"type": "consumables", "event": "maintenance", "item": it})
        return web.json_response({"item": it, "message": f"{it['item']} done; counted again from now"})

    async def heads(request):
        m = ctx.machine_profile()
        return web.json_response({"heads": await ctx.call(headhealth.health, ctx.store, m),
                                  "checks": await ctx.call(headhealth.history, ctx.store, m.name, 50)})

    router.add_get("/api/consumables", consumables)
    router.add_get("/api/materials", list_materials)
    router.add_post("/api/materials/{kind}/load", _change(materials.load))
    router.add_post("/api/materials/{kind}/set", _change(materials.set_on_hand))
    router.add_get("/api/maintenance", get_plan)
    router.add_post("/api/maintenance/{name}/done", item_done)
    router.add_get("/api/heads", heads)


def openapi_paths(_op, _json, _err) -> dict:
    kind = {"name": "kind", "in": "path", "required": True,
            "schema": {"type": "string", "enum": list(materials.KINDS)}}
    item = {"name": "name", "in": "path", "required": True, "schema": {"type": "string"},
            "description": "maintenance item of the profile's maintenance: section"}
    amount = {"content": {"application/json": {"schema": {"type": "object", "required": ["amount"], "properties": {
        "amount": {"type": "number", "minimum": 0}, "lot": {"type": "string"}, "low": {"type": "number"},
        "note": {"type": "string"}}}}}}
    t = "consumables"
    return {
        "/api/consumables": {"get": _op("Materials, counters, head health and drop strips, service plan, warnings",
                                        {"200": _json("the consumables card")}, tag=t)},
        "/api/materials": {"get": _op("Materials on the machine and the last loads", {"200": _json("materials")}, tag=t)},
        "/api/materials/{kind}/load": {"post": _op("Load an amount of a material from a lot (adds to what is on hand)", {
            "200": _json("the material"), "400": _err("no or a bad amount"), "404": _err("no such material")},
            tag=t, params=[kind], body=amount)},
        "/api/materials/{kind}/set": {"post": _op("Set what is on hand (a correction after measuring)", {
            "200": _json("the material"), "400": _err("no or a bad amount"), "404": _err("no such material")},
            tag=t, params=[kind], body=amount)},
        "/api/maintenance": {"get": _op("The service plan: each item's use since last done, due/overdue",
                                        {"200": _json("items and the log")}, tag=t)},
        "/api/maintenance/{name}/done": {"post": _op("Mark a maintenance item done (its counters start again)", {
            "200": _json("the item"), "404": _err("no such item")}, tag=t, params=[item])},
        "/api/heads": {"get": _op("Head health (0-10) from the nozzle checks, trend, warnings; the check history",
                                  {"200": _json("heads and checks")}, tag=t)},
    }
