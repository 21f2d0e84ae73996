"""The build record's figures (issue 22), gathered from the store and the driver's record, never recomputed
from the job file (the estimate, which is a prediction, is the one figure made from it, and says so).

:func:`gather` -> a plain dict (the content of ``record.json``): what a foundry's quality engineer files for
an audit.  Deterministic: the same job's record gathered again is the same dict (no time of writing in it;
every list in a fixed order), so ``record.json`` and ``record.pdf`` written again are byte-identical while
the job is final; a job still printing says so (``build.final: false``) and its figures move.
"""
from __future__ import annotations

import datetime
import hashlib
import json
import re
from pathlib import Path

import numpy as np

__all__ = ["FORMAT", "gather", "iso"]

FORMAT = "helixhost-build-record/1"
_LINE = re.compile(r"\bline (\d+)")


def iso(t) -> str | None:
    if t is None:
        return None
    return datetime.datetime.fromtimestamp(float(t), tz=datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")[:-4] + "Z"


def _sha256_file(p) -> str | None:
    try:
        return hashlib.sha256(Path(p).read_bytes()).hexdigest()
    except OSError:
        return None


def _machine_block(machine) -> dict:
    src = getattr(machine, "source", "") or ""
    sha = _sha256_file(src) if src and Path(src).is_file() else None
    basis = "profile file"
    if sha is None:
        sha, basis = hashlib.sha256(machine.to_yaml().encode()).hexdigest(), "profile as loaded (YAML)"
    return {"name": machine.name, "profile": Path(src).name if src else None, "profile_sha256": sha,
            "sha256_of": basis, "nozzles": machine.num_nozzles, "lines_per_rev": machine.lines_per_rev,
            "layer_mm": machine.layer_mm, "r_min_mm": round(machine.r_min_mm, 3),
            "r_max_mm": round(machine.r_max_mm, 3), "nozzles_out": [int(j) for j in machine.nozzles_out]}


def _events(store, job_id: int) -> list[dict]:
    rows = list(reversed(store.events(job_id, 10_000)))          # oldest first
    return sorted(rows, key=lambda e: (e["time"], e["id"]))


def _timeline(evs: list[dict], excluded: list[dict]) -> tuple[list, dict | None, dict]:
    """(events a quality engineer reads: state changes, faults, exclusions, recoveries, with line and
    reason; the driver's HELLO; the job's last report)."""
    out, driver, report = [], None, {}
    reports = [e for e in evs if e["kind"] == "report"]
    for e in evs:
        kind, msg = e["kind"], e["message"] or ""
        if kind == "report":
            try:
                report = json.loads(msg)
            except ValueError:
                pass
            continue
        if kind == "driver":
            try:
                d = json.loads(msg)
            except ValueError:
                d = {"firmware": msg}
            if driver is None or d != driver:
                driver = d
            continue
        row = {"time": iso(e["time"]), "t": float(e["time"]), "kind": kind, "line": None, "reason": msg}
        if kind == "state":
            head, _, reason = msg.partition(": ")
            a, _, b = head.partition(" -> ")
            row.update(kind={"paused": "pause", "printing": "resume" if a in ("paused", "interrupted") else "start",
                             "interrupted": "interrupted", "completed": "end", "aborted": "abort",
                             "failed": "failure"}.get(b, "state"), state_from=a, state=b, reason=reason or None)
            if row["kind"] == "start" and a == "queued":
                row["reason"] = reason or None
            rep = next((r for r in reports if r["id"] > e["id"] and r["time"] - e["time"] < 5.0), None)
            if rep is not None and b in ("paused", "completed", "aborted", "failed", "interrupted"):
                try:
                    row["line"] = json.loads(rep["message"]).get("last_fired")
                except ValueError:
                    pass
        elif kind == "exclude":
            pass
        m = _LINE.search(msg)
        if row["line"] is None and m:
            row["line"] = int(m.group(1))
        out.append(row)
    for x in excluded:                       # the line an exclusion took effect from is the job's own record
        for row in out:
            if row["kind"] == "exclude" and x.get("label") and x["label"] in (row["reason"] or ""):
                row["line"] = int(x["from_line"])
                row["part"] = int(x["part"])
    return out, driver, report


def _operators(store, job_id: int) -> list[dict]:
    """Operator actions on the job from the audit trail (key name, what, result), oldest first."""
    try:
        rows = store.audit_list(100_000)
    except Exception:
        return []
    pre = f"/api/jobs/{job_id}/"
    out = []
    for r in reversed(rows):
        p = r["path"] or ""
        if (p == f"/api/jobs/{job_id}" or p.startswith(pre)) and not p.endswith("/record") and r["method"] != "RECORD":
            out.append({"time": iso(r["time"]), "who": r["who"], "role": r["role"], "action":
                        f"{r['method']} {p[len(pre):] or p}", "status": r["status"]})
    return out


def _checks(store, machine) -> dict:
    out = {"last_nozzle_check": None, "last_calibration": None}
    try:
        r = store._db.execute("SELECT time, nozzles_out FROM nozzle_checks WHERE machine=? ORDER BY time DESC "
                              "LIMIT 1", (machine.name,)).fetchone()
        if r is not None:
            out["last_nozzle_check"] = {"time": iso(r["time"]), "nozzles_out": json.loads(r["nozzles_out"] or "[]")}
    except Exception:
        pass
    try:
        import yaml

        from ...calibration.apply import history_path
        hp = history_path(Path(machine.source))
        hist = yaml.safe_load(hp.read_text(encoding="utf-8")) if hp.is_file() else None
        if hist:
            last = hist[-1]
            out["last_calibration"] = {"time": last.get("date"), "kind": last.get("kind")}
            nc = [h for h in hist if h.get("kind") == "nozzle_check"]
            if nc and out["last_nozzle_check"] is None:
                out["last_nozzle_check"] = {"time": nc[-1].get("date"), "nozzles_out": None}
    except Exception:
        pass
    return out


def _materials(store, job: dict) -> dict:
    try:
        from .. import materials
    except ImportError:
        return {"available": False, "why": "helixhost.host.materials is not in this build"}
    t0, t1 = job.get("started"), job.get("finished")
    loads = []
    for r in reversed(materials.loads(store, 100_000)):
        if t0 is not None and r["time"] >= t0 and (t1 is None or r["time"] <= t1):
            loads.append({"time": iso(r["time"]), "kind": r["kind"], "lot": r["lot"], "action": r["action"],
                          "amount": r["amount"], "by": r["by"]})
    before = {}
    for r in reversed(materials.loads(store, 100_000)):
        if t0 is not None and r["time"] < t0:
            before[r["kind"]] = r["lot"]
    return {"available": True, "used": materials.job_use(store, job["id"]),
            "lots_at_start": [{"kind": k, "lot": before[k]} for k in sorted(before)],
            "loaded_during_build": loads}


def _footprints(meshes) -> list:
    from scipy.spatial import ConvexHull
    out = []
    for m in meshes:
        xy = np.asarray(m.vertices)[:, :2]
        try:
            h = xy[ConvexHull(xy).vertices]
        except Exception:
            lo, hi = xy.min(axis=0), xy.max(axis=0)
            h = np.array([lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]])
        out.append([[round(float(a), 2), round(float(b), 2)] for a, b in h])
    return out


def _line_span(meshes, machine) -> list:
    s, L = machine.layer_mm, machine.lines_per_rev
    dz = machine.nozzle_dz_mm
    out = []
    for m in meshes:
        lo, hi = float(m.bounds[0, 2]), float(m.bounds[1, 2])
        n0 = int(np.floor((lo - machine.z0_mm - dz.max()) / s)) - 1
        n1 = int(np.ceil((hi - machine.z0_mm - dz.min()) / s)) + 1
        out.append((max(0, n0) * L, n1 * L - 1))
    return out


def gather(store, job_id: int, machine, model_path, estimate: dict | None = None, host_version: str = "") -> dict:
    """The build record of job ``job_id`` (see the module docstring). ``model_path``: the job's model file
    (for the parts' placement: footprints and line spans); ``estimate``: ``planning.estimate(...).to_dict()``
    or None."""
    from ...geometry.model import prepare
    job = store.get_job(job_id)
    ser = store.serials_get(job_id) or {"build": None, "parts": []}
    units = (job.get("options") or {}).get("units")
    kw = {"units": units} if units and not str(model_path).lower().endswith((".yaml", ".yml")) else {}
    pm = prepare(model_path if isinstance(model_path, str) else model_path, machine, **kw)
    meshes = list(pm.part_meshes or [pm.mesh])
    excluded = list((job.get("options") or {}).get("excluded") or [])
    events, driver, report = _timeline(_events(store, job_id), excluded)
    try:
        from .. import ledger
        fired = ledger.by_part(store, job_id)
        totals = ledger.job_totals(store, job_id)
        binder_why = None
    except ImportError:
        fired, totals, binder_why = {}, None, "the fired ledger (helixhost.host.ledger) is not in this build"
    est_parts = {int(p["index"]): p for p in (estimate or {}).get("parts", [])}
    last = job.get("last_line")
    ex_by = {int(x["part"]): int(x["from_line"]) for x in excluded}
    first, final = report.get("first_line"), report.get("last_line")
    spans = [(max(a, first) if first is not None else a, min(b, final) if final is not None else b)
             for a, b in _line_span(meshes, machine)]
    foot = _footprints(meshes)
    sers = {int(p["part"]): p for p in ser["parts"]}
    parts = []
    for p, span, fp in zip(pm.parts, spans, foot):
        i = int(p.index)
        s = sers.get(i, {})
        f = fired.get(i)
        e = est_parts.get(i)
        a, b = span
        stop = min(b, ex_by.get(i, b + 1) - 1, last if last is not None else a - 1)
        frac = max(0.0, min(1.0, (stop - a + 1) / max(1, b - a + 1)))
        status = ("excluded" if i in ex_by else "printed" if job["state"] == "completed" else
                  "not printed" if last is None or last < a else "printing" if job["state"] in ("printing", "paused")
                  else "partly printed" if frac < 1 else "printed")
        fired_ml = None if f is None else round(float(f["binder_ml"]), 9)
        est_ml = None if e is None else round(float(e["binder_ml"]), 9)
        parts.append({
            "part": i, "label": p.label, "serial": s.get("serial"), "uuid": s.get("uuid"),
            "uuid_source": s.get("uuid_source"), "status": status,
            "excluded_from_line": ex_by.get(i),
            "drops_fired": None if f is None else int(f["drops"]), "binder_ml_fired": fired_ml,
            "binder_ml_estimate": est_ml,
            "binder_fired_vs_estimate": (round(fired_ml / est_ml, 6) if fired_ml is not None and est_ml else None),
            "lines": [a, b], "z_mm": [round(p.z_min_mm, 3), round(p.z_max_mm, 3)],
            "volume_mm3": None if e is None else e.get("volume_mm3"),
            "sliced_mm3": None if e is None else e.get("printed_mm3"),
            "printed_fraction_of_lines": round(frac, 6), "mark": s.get("mark"), "footprint_mm": fp})
    rec = {
        "format": FORMAT,
        "build": {"uuid": (ser["build"] or {}).get("uuid"), "uuid_source": (ser["build"] or {}).get("uuid_source"),
                  "serial_pattern": (ser["build"] or {}).get("serial_pattern"), "job_id": int(job["id"]),
                  "name": job["name"], "file": job["file"],
                  "file_sha256": _file_sha(store, job["file"]), "state": job["state"], "message": job.get("message"),
                  "final": job["state"] in ("completed", "aborted", "failed")},
        "machine": _machine_block(machine),
        "host": {"software": "helixhost", "version": host_version},
        "driver": driver or {"firmware": None, "protocol": None,
                             "why": "no driver HELLO was recorded for this job (printed before the record existed)"},
        "operator": _operator_of(store, job_id),
        "times": {"queued": iso(job.get("created")), "started": iso(job.get("started")),
                  "finished": iso(job.get("finished"))},
        "events": events,
        "lines": {"first": report.get("first_line"), "last": report.get("last_line"), "last_fired": last,
                  "total": report.get("lines_total"), "fired": report.get("lines_fired")},
        "parts": parts,
        "binder": {"fired_ml": None if totals is None else round(float(totals["binder_ml"]), 9),
                   "drops_fired": None if totals is None else int(totals["drops"]),
                   "counted_to_line": None if totals is None else int(totals["counted_to"]),
                   "estimate_ml": None if estimate is None else estimate.get("binder_ml"),
                   "source": "the fired ledger: drops the driver confirmed fired x the profile's drop volumes",
                   **({"why": binder_why} if binder_why else {})},
        "nozzles_out": {"profile": [int(j) for j in machine.nozzles_out]},
        "checks": _checks(store, machine),
        "materials": _materials(store, job),
        "actions": _operators(store, job_id),
    }
    return rec


def _file_sha(store, name: str) -> str | None:
    if name.startswith("builtin:"):
        return None
    try:
        return store.get_file(name)["sha256"]
    except Exception:
        return None


def _operator_of(store, job_id: int) -> dict:
    acts = _operators(store, job_id)
    start = next((a for a in acts if a["action"].endswith("start") and 200 <= int(a["status"] or 0) < 300), None)
    return {"started_by": start["who"] if start else None, "role": start["role"] if start else None,
            "source": "the API key that started the job (audit trail)" if start else
                      "no start request in the audit trail (started from the command line or a test)"}
