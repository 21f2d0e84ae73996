"""The build record (issue 22): ``record.json`` + ``record.pdf`` of one job, as a foundry files it.

``build(store, job_id, machine, pattern, cache_dir)`` -> the record dict (:mod:`.gather`);
``write(...)`` writes both files and puts their sha256 into the audit trail; ``json_bytes`` / ``render_pdf``
(:mod:`.pdf`) make the files.  The same final job's record written again is byte-identical (no time of
writing in either file; reportlab ``invariant=1``); a job not final yet says so (``reproducible: false`` and
why).  Marks are read back by :mod:`.verify`.  Everything here is blocking work: call it off the event loop.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

__all__ = ["build", "json_bytes", "write", "model_path"]


def model_path(store, job: dict):
    f = job["file"]
    return f if f.startswith("builtin:") else str(store.file_path(f))


def _estimate(store, job: dict, machine, cache_dir) -> dict | None:
    """The job's estimate (planning.estimate with preflight: exact binder per part of the parts as designed,
    marks not cut), cached per job file and profile content in ``cache_dir``."""
    from .gather import _machine_block, _file_sha
    key = f"estimate-{job['id']}-{(_file_sha(store, job['file']) or job['file'])[:12]}-" \
          f"{_machine_block(machine)['profile_sha256'][:12]}.json".replace(":", "_")
    p = Path(cache_dir) / key if cache_dir else None
    if p is not None and p.is_file():
        try:
            return json.loads(p.read_text())
        except ValueError:
            pass
    from ...planning.estimate import estimate
    try:
        e = estimate(model_path(store, job), machine, preflight=True, workers=1).to_dict()
    except Exception as ex:          # an estimate that fails leaves the record without it, saying why
        return {"parts": [], "binder_ml": None, "why": f"{type(ex).__name__}: {ex}"}
    keep = {"binder_ml": e["binder_ml"], "parts": e["parts"], "revolutions": e["revolutions"]}
    if p is not None:
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(keep, sort_keys=True))
        os.replace(tmp, p)
    return keep


def build(store, job_id: int, machine, pattern: str | None = None, cache_dir=None) -> dict:
    from ... import __version__
    from .. import serials
    from .gather import gather
    job = store.get_job(job_id)
    if store.serials_get(job_id) is None:            # a job queued before serials existed: assign them now
        serials.ensure(store, job, pattern or serials.DEFAULT_PATTERN, machine, check_marks=False)
    est = _estimate(store, job, machine, cache_dir)
    rec = gather(store, job_id, machine, model_path(store, job), est, host_version=__version__)
    if est and est.get("why"):
        rec["binder"]["estimate_why"] = est["why"]
    last, counted = rec["lines"]["last_fired"], rec["binder"].get("counted_to_line")
    behind = last is not None and counted is not None and counted < last
    rec["reproducible"] = rec["build"]["final"] and not behind
    if not rec["build"]["final"]:
        rec["reproducible_why"] = (f"the job is {rec['build']['state']}: its events, lines and binder still "
                                   f"change; the record of a completed, aborted or failed job is byte-identical "
                                   f"each time it is written")
    elif behind:
        rec["reproducible_why"] = (f"the fired ledger has counted the drops up to line {counted} of the {last} the "
                                   f"driver fired (after a restart it counts the lines fired before it in the "
                                   f"background): the binder figures are still growing; ask again in a moment")
    return rec


def json_bytes(rec: dict) -> bytes:
    return (json.dumps(rec, sort_keys=True, indent=2, ensure_ascii=False) + "\n").encode("utf-8")


def write(store, job_id: int, machine, out_dir, pattern: str | None = None, cache_dir=None,
          who: str | None = None, role: str | None = None, remote: str | None = None) -> dict:
    """Write ``record.json`` and ``record.pdf`` into ``out_dir``; their sha256 into the audit trail.
    Returns ``{"json": path, "pdf": path, "sha256": {...}, "reproducible": bool, "record": dict}``."""
    from .pdf import render_pdf, require
    require()                        # before the work: the PDF needs the extra helixhost[record]
    rec = build(store, job_id, machine, pattern, cache_dir)
    jb, pb = json_bytes(rec), render_pdf(rec)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, data in (("record.json", jb), ("record.pdf", pb)):
        tmp = out / f".{name}.{os.getpid()}.tmp"
        tmp.write_bytes(data)
        os.replace(tmp, out / name)
        paths[name] = out / name
    sha = {"record.json": hashlib.sha256(jb).hexdigest(), "record.pdf": hashlib.sha256(pb).hexdigest()}
    audit(store, job_id, sha, who, role, remote)
    return {"json": paths["record.json"], "pdf": paths["record.pdf"], "sha256": sha,
            "reproducible": rec["reproducible"], "record": rec}


def audit(store, job_id: int, sha: dict, who=None, role=None, remote=None) -> None:
    try:
        store.audit_add(who, role, remote, "RECORD", f"/api/jobs/{int(job_id)}/record", 200,
                        json.dumps({"sha256": sha}, sort_keys=True))
    except Exception:       # the record was written; an audit trail that cannot take it is the store's problem
        pass
