"""The OPC UA address space of :mod:`.opcua`: browse names from OPC 40001-1 (Machinery), 40001-3 (Machinery
Jobs), 40501-1 (MachineTool) and 40540 (Additive Manufacturing), each in its specification's namespace."""
from __future__ import annotations

from ... import __version__

__all__ = ["build_model", "write_snapshot"]


async def build_model(server, machine, ns_uris: dict) -> dict:
    from asyncua import ua
    idx = {k: await server.register_namespace(u) for k, u in ns_uris.items()}
    objects = server.nodes.objects
    nodes: dict = {}

    async def var(parent, ns, name, value, vtype):
        v = await parent.add_variable(ua.NodeId(f"{machine.name}.{name}", idx["helix"]),
                                      ua.QualifiedName(name.split(".")[-1], idx[ns]), ua.Variant(value, vtype))
        nodes[name] = (v, vtype)
        return v

    async def obj(parent, ns, name):
        return await parent.add_object(ua.NodeId(f"{machine.name}.{name}", idx["helix"]),
                                       ua.QualifiedName(name.split(".")[-1], idx[ns]))

    machines = await objects.add_folder(ua.NodeId("Machines", idx["machinery"]), ua.QualifiedName("Machines", idx["machinery"]))
    m = await machines.add_object(ua.NodeId(machine.name, idx["helix"]), ua.QualifiedName(machine.name, idx["helix"]))
    ident = await obj(m, "di", "Identification")
    S, U32, D, LT, B, DT = (ua.VariantType.String, ua.VariantType.UInt32, ua.VariantType.Double,
                            ua.VariantType.LocalizedText, ua.VariantType.Boolean, ua.VariantType.DateTime)
    for name, value in (("Manufacturer", "helixhost"), ("Model", f"helix binder-jet printer ({machine.name})"),
                        ("ProductInstanceUri", f"urn:helixhost:{machine.name}"), ("SerialNumber", machine.name),
                        ("SoftwareRevision", __version__)):
        await var(ident, "di", f"Identification.{name}", value, S)
    await var(ident, "am", "Identification.AMTechnologyIdentifier", "BJT", S)
    st = await obj(m, "machinery", "MachineryItemState")
    await var(st, "machinery", "MachineryItemState.CurrentState", ua.LocalizedText("NotAvailable", "en"), LT)
    await var(st, "helix", "MachineryItemState.CurrentStateNumber", 0, U32)
    om = await obj(m, "machinery", "MachineryOperationMode")
    await var(om, "machinery", "MachineryOperationMode.CurrentState", ua.LocalizedText("None", "en"), LT)
    jm = await obj(m, "jobs", "JobManagement")
    job = await obj(jm, "jobs", "JobManagement.CurrentJob")
    await var(job, "jobs", "CurrentJob.JobOrderID", "", S)
    await var(job, "jobs", "CurrentJob.Name", "", S)
    await var(job, "jobs", "CurrentJob.State", "", S)
    await var(job, "helix", "CurrentJob.Progress", 0.0, D)
    run = await obj(job, "jobs", "CurrentJob.CurrentRun")
    await var(run, "jobs", "CurrentRun.RunNumber", 0, U32)
    await var(run, "am", "CurrentRun.CurrentLayer", 0, U32)
    await var(run, "am", "CurrentRun.TotalLayers", 0, U32)
    await var(run, "jobs", "CurrentRun.StartTime", "", S)
    eq = await obj(m, "mt", "Equipment")
    mats = await obj(eq, "am", "Equipment.Materials")
    for kind in ("Sand", "Binder", "Activator"):
        mo = await obj(mats, "am", f"Materials.{kind}")
        await var(mo, "am", f"{kind}.Name", kind.lower(), S)
        await var(mo, "am", f"{kind}.Identifier", "", S)
        await var(mo, "am", f"{kind}.RemainingQuantity", 0.0, D)
        await var(mo, "helix", f"{kind}.EngineeringUnits", "l" if kind == "Sand" else "ml", S)
        await var(mo, "am", f"{kind}.ReadyForProduction", False, B)
    notif = await obj(m, "mt", "Notification")
    await var(notif, "mt", "Notification.ActiveAlarms", [], S)
    return {"nodes": nodes, "last": {}}


async def write_snapshot(model: dict, snap: dict, item_state) -> None:
    from asyncua import ua
    nodes, last = model["nodes"], model["last"]
    state, mode = item_state(snap.get("state"), snap.get("engine_ok", False))
    job = snap.get("job") or {}
    values = {
        "MachineryItemState.CurrentState": ua.LocalizedText(state, "en"),
        "MachineryItemState.CurrentStateNumber": {"NotAvailable": 0, "OutOfService": 1, "NotExecuting": 2,
                                                  "Executing": 3}[state],
        "MachineryOperationMode.CurrentState": ua.LocalizedText(mode, "en"),
        "CurrentJob.JobOrderID": str(job.get("id") or ""), "CurrentJob.Name": str(job.get("name") or ""),
        "CurrentJob.State": str(job.get("state") or ""), "CurrentJob.Progress": float(snap.get("progress") or 0.0),
        "CurrentRun.RunNumber": 1 if job else 0, "CurrentRun.CurrentLayer": int(snap.get("layer") or 0),
        "CurrentRun.TotalLayers": int(snap.get("layers_total") or 0),
        "CurrentRun.StartTime": str(job.get("started") or ""),
        "Notification.ActiveAlarms": list(snap.get("alarms") or []),
    }
    for kind, m in (snap.get("materials") or {}).items():
        k = kind.capitalize()
        if f"{k}.Identifier" in nodes:
            values[f"{k}.Identifier"] = str(m.get("lot") or "")
            values[f"{k}.RemainingQuantity"] = float(m.get("remaining") or 0.0)
            values[f"{k}.ReadyForProduction"] = bool(m.get("remaining") and not m.get("low"))
    for name, value in values.items():
        if last.get(name) == value:
            continue
        node, vtype = nodes[name]
        await node.write_value(ua.DataValue(ua.Variant(value, vtype)))
        last[name] = value
