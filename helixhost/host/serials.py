"""Per-part UUIDs and serials (issue 22): every part of a job, kept with the job in the store.

A job's parts (``helixhost.geometry.model.prepare``: index 1.. over all copies) each get

* a UUID: the 3MF Production Extension's ``p:UUID`` of the file's build item where the part comes from a
  3MF that carries one (copy 1 keeps it; copy c > 1 gets ``uuid5(that UUID, "copy c")``), else a random
  UUID (uuid4);
* a serial from the settings' pattern ``print.serial_pattern`` (default
  ``{machine}-{yyyymmdd}-{job}-{part:03d}``; fields: ``machine``, ``yyyymmdd``, ``yymmdd``, ``job`` (the job
  id), ``part`` (the 1-based index), ``build`` (the build UUID's first 8 hex digits)); the date is the job's
  queue date (UTC), so a serial never depends on when it is asked for.

The build gets a UUID the same way (the 3MF's ``<build p:UUID>`` of a job that is one 3MF file).
Assigned once (the first start, queue or record of the job) and stored (tables ``job_builds`` and
``job_parts``, store schema 4): a restart, a kill -9 recovery or an exclusion never changes them.
"""
from __future__ import annotations

import datetime
import json
import string
import time
import uuid
import zipfile
from pathlib import Path

__all__ = ["DEFAULT_PATTERN", "FIELDS", "check_pattern", "format_serial", "PartSerialRecords", "ensure",
           "texts_of", "MIGRATION_SQL"]

DEFAULT_PATTERN = "{machine}-{yyyymmdd}-{job}-{part:03d}"
FIELDS = ("machine", "yyyymmdd", "yymmdd", "job", "part", "build")
MAX_SERIAL = 64

# store schema 4 (helixhost.host.store._MIGRATIONS)
MIGRATION_SQL = """
CREATE TABLE job_builds (
    job_id INTEGER PRIMARY KEY,
    uuid TEXT NOT NULL,
    uuid_source TEXT NOT NULL,
    serial_pattern TEXT NOT NULL,
    assigned REAL NOT NULL
);
CREATE TABLE job_parts (
    job_id INTEGER NOT NULL,
    part INTEGER NOT NULL,
    label TEXT NOT NULL,
    uuid TEXT NOT NULL,
    uuid_source TEXT NOT NULL,
    serial TEXT NOT NULL,
    mark TEXT,
    PRIMARY KEY (job_id, part)
);
"""


def _sample(pattern: str) -> str:
    return pattern.format(machine="helix-ref", yyyymmdd="20260101", yymmdd="260101", job=1, part=1,
                          build="0123abcd")


def check_pattern(pattern: str, where: str = "print.serial_pattern") -> str:
    """The pattern, or ValueError naming the field it does not know."""
    try:
        names = [f for _, f, _, _ in string.Formatter().parse(pattern) if f is not None]
    except ValueError as e:
        raise ValueError(f"{where}: {pattern!r} is not a format pattern ({e}); e.g. {DEFAULT_PATTERN!r}") from None
    bad = [f for f in names if f not in FIELDS]
    if bad or not names:
        raise ValueError(f"{where}: {pattern!r}: " + (f"unknown field(s) {', '.join(map(repr, bad))}" if bad else
                         "no field at all (every part would get the same serial)") +
                         f"; the fields are {', '.join(FIELDS)}, e.g. {DEFAULT_PATTERN!r}")
    if "part" not in names:
        raise ValueError(f"{where}: {pattern!r} has no {{part}}: the parts of a job would share a serial")
    try:
        s = _sample(pattern)
    except (ValueError, KeyError, IndexError) as e:
        raise ValueError(f"{where}: {pattern!r}: {e}; e.g. {DEFAULT_PATTERN!r}") from None
    if len(s) > MAX_SERIAL:
        raise ValueError(f"{where}: {pattern!r} gives serials of {len(s)} characters; at most {MAX_SERIAL}")
    return pattern


def format_serial(pattern: str, *, machine: str, created: float, job: int, part: int, build: str) -> str:
    d = datetime.datetime.fromtimestamp(float(created), tz=datetime.timezone.utc)
    return pattern.format(machine=machine, yyyymmdd=d.strftime("%Y%m%d"), yymmdd=d.strftime("%y%m%d"),
                          job=int(job), part=int(part), build=str(build).replace("-", "")[:8])


# ------------------------------------------------------------------------------------------ 3MF UUIDs
_NS_P = "http://schemas.microsoft.com/3dmanufacturing/production/2015/06"
_NS_CORE = "http://schemas.microsoft.com/3dmanufacturing/core/2015/02"


def uuids_3mf(path) -> dict:
    """``{"build": uuid | None, "items": [uuid, ...]}`` from a 3MF's root model (Production Extension
    ``p:UUID`` on ``<build>`` and its ``<item>``s); empty for a file that is not a readable 3MF."""
    out = {"build": None, "items": []}
    try:
        with zipfile.ZipFile(path) as z:
            name = next((n for n in z.namelist() if n.lower() == "3d/3dmodel.model"), None)
            if name is None:
                return out
            from lxml import etree
            root = etree.fromstring(z.read(name), parser=etree.XMLParser(resolve_entities=False, no_network=True))
    except (OSError, zipfile.BadZipFile, ValueError, KeyError):
        return out
    except Exception:                    # lxml's XMLSyntaxError and friends: no UUIDs from a broken file
        return out
    build = root.find(f"{{{_NS_CORE}}}build")
    if build is None:
        return out
    out["build"] = _uuid_or_none(build.get(f"{{{_NS_P}}}UUID"))
    out["items"] = [u for u in (_uuid_or_none(i.get(f"{{{_NS_P}}}UUID")) for i in build.findall(f"{{{_NS_CORE}}}item"))
                    if u]
    return out


def _uuid_or_none(s):
    try:
        return str(uuid.UUID(str(s))) if s else None
    except ValueError:
        return None


# ------------------------------------------------------------------------------------------ the store
class PartSerialRecords:
    """A mixin of :class:`helixhost.host.store.JobStore` (rows only): ``self._db`` / ``self._tx``."""

    def serials_put(self, job_id: int, build: dict, parts: list[dict]) -> None:
        """Store once: rows that exist already are kept (the first assignment wins)."""
        with self._tx() as c:
            c.execute("INSERT OR IGNORE INTO job_builds (job_id, uuid, uuid_source, serial_pattern, assigned) "
                      "VALUES (?,?,?,?,?)", (int(job_id), build["uuid"], build["uuid_source"],
                                             build["serial_pattern"], time.time()))
            for p in parts:
                c.execute("INSERT OR IGNORE INTO job_parts (job_id, part, label, uuid, uuid_source, serial, mark) "
                          "VALUES (?,?,?,?,?,?,?)", (int(job_id), int(p["part"]), p["label"], p["uuid"],
                                                     p["uuid_source"], p["serial"],
                                                     json.dumps(p["mark"]) if p.get("mark") else None))

    def serials_get(self, job_id: int) -> dict | None:
        """``{"build": {...}, "parts": [{part, label, uuid, uuid_source, serial, mark}]}`` or None."""
        b = self._db.execute("SELECT uuid, uuid_source, serial_pattern, assigned FROM job_builds WHERE job_id=?",
                             (int(job_id),)).fetchone()
        if b is None:
            return None
        rows = self._db.execute("SELECT part, label, uuid, uuid_source, serial, mark FROM job_parts "
                                "WHERE job_id=? ORDER BY part", (int(job_id),)).fetchall()
        parts = []
        for r in rows:
            d = dict(r)
            d["mark"] = json.loads(d["mark"]) if d["mark"] else None
            parts.append(d)
        return {"build": dict(b), "parts": parts}


def _parts_of(job: dict, store, machine) -> tuple[list, list, str | None]:
    """(placed parts, their meshes, the job's 3MF path or None) of a job's model."""
    from ..geometry.model import Job, Part, normalize_units, prepare
    f = job["file"]
    units = (job.get("options") or {}).get("units", "mm")
    if f.startswith("builtin:"):
        from ..geometry import builtin
        fn = getattr(builtin, f.split(":", 1)[1], None)
        if fn is None:
            raise ValueError(f"no built-in model {f!r} (there is builtin:propeller)")
        pm = prepare(fn(machine), machine)
        return pm.parts, list(pm.part_meshes or [pm.mesh]), None
    src = str(store.file_path(f))
    model = src
    if units != "mm" and Path(src).suffix.lower() not in (".yaml", ".yml"):
        model = Job(name=Path(src).stem, parts=[Part(Path(src), normalize_units(units, src))], source=src)
    pm = prepare(model, machine)
    return pm.parts, list(pm.part_meshes or [pm.mesh]), src if src.lower().endswith(".3mf") else None


def ensure(store, job: dict, pattern: str, machine, check_marks: bool = True) -> dict:
    """The job's build and part serials: read from the store, or assigned now (and stored) from the job's
    model. ``check_marks``: plan every mark (MarkError when one cannot be cut). Runs off the event loop."""
    have = store.serials_get(job["id"])
    if have is not None:
        return have
    parts, meshes, src3mf = _parts_of(job, store, machine)
    jid = int(job["id"])
    build_src = "random"
    build_uuid = str(uuid.uuid4())
    if src3mf:
        u = uuids_3mf(src3mf)
        if u["build"]:
            build_uuid, build_src = u["build"], "3mf"
    rows = []
    mname = getattr(machine, "name", None) or str(job.get("machine") or "machine")
    for p in parts:
        puuid, psrc = str(uuid.uuid4()), "random"
        source = str(getattr(p, "source", ""))
        if source.lower().endswith(".3mf"):
            items = uuids_3mf(source)["items"]
            if len(items) == 1:
                puuid, psrc = items[0], "3mf"
                if p.copy > 1:
                    puuid, psrc = str(uuid.uuid5(uuid.UUID(items[0]), f"copy {p.copy}")), "3mf+copy"
        serial = format_serial(pattern, machine=mname, created=job.get("created") or 0.0, job=jid,
                               part=p.index, build=build_uuid)
        mark = p.mark.to_dict() if getattr(p, "mark", None) is not None else None
        rows.append({"part": int(p.index), "label": str(p.label), "uuid": puuid, "uuid_source": psrc,
                     "serial": serial, "mark": mark})
    if check_marks and any(r["mark"] for r in rows):
        from ..geometry.marks import plan_marks
        plan_marks(parts, meshes, machine, {r["part"]: r["serial"] for r in rows})
    store.serials_put(jid, {"uuid": build_uuid, "uuid_source": build_src, "serial_pattern": pattern}, rows)
    return store.serials_get(jid)


def texts_of(serials: dict | None) -> dict:
    """{part index: serial} of an ``ensure``/``serials_get`` answer (what the marks carry)."""
    return {int(p["part"]): p["serial"] for p in (serials or {}).get("parts", [])}


async def mark_texts(store, job: dict, pattern: str | None, machine) -> dict | None:
    """At a print's start (the controller): the job's serials, assigned now if it has none yet, off the
    event loop; {part: serial} for the workers' marks.  A mark that cannot be cut raises PipelineError
    with the reason (the job fails before anything is fired); a store that cannot be written is logged and
    gives None (a job without marks prints as before; one with marks is refused by the workers)."""
    import asyncio
    import logging
    import sqlite3
    if not hasattr(store, "serials_get"):
        return None
    try:
        got = await asyncio.to_thread(ensure, store, job, pattern or DEFAULT_PATTERN, machine)
    except sqlite3.Error as e:
        logging.getLogger("helixhost.serials").warning("job %s: serials not stored (%s)", job.get("id"), e)
        return None
    except ValueError as e:          # MarkError, MeshError, PlacementError, ConfigError
        from .pipeline import PipelineError
        raise PipelineError(f"job {job.get('id')}: {e}") from e
    return texts_of(got)


DRIVER_EVENT = "driver"


def driver_event(writer, job_id, info: dict | None) -> None:
    """At each start/resume of a job's print: the driver's HELLO reply (firmware, protocol) as a ``driver``
    event of the job (the build record names the driver that fired it).  ``writer``: the controller's
    store writer (``.event(job_id, kind, message)``)."""
    if job_id is None or not info:
        return
    d = {"firmware": info.get("firmware"), "protocol": f"{info.get('version_major')}.{info.get('version_minor')}",
         "codecs": info.get("codecs"), "url": info.get("url")}
    try:
        writer.event(job_id, DRIVER_EVENT, json.dumps(d, sort_keys=True, default=str))
    except Exception:                # the record then says the driver is unknown; the print goes on
        pass


async def queued(ctx, job: dict) -> None:
    """At ``POST /api/jobs`` (``ctx``: the API): the new job's serials given and its marks planned, off the
    loop; a mark that cannot be cut removes the job again and answers 422 ``mark_refused`` with the reason."""
    import asyncio
    import logging
    from ..geometry.marks import MarkError
    from .http.errors import ApiError
    pattern = getattr(ctx.settings.print, "serial_pattern", None) or DEFAULT_PATTERN
    try:
        await asyncio.to_thread(ensure, ctx.store, job, pattern, ctx.machine_profile())
    except MarkError as e:
        await ctx.call(ctx.store.delete_job, job["id"])
        raise ApiError(422, "mark_refused", f"{job['file']}: {e}") from None
    except Exception as e:           # given at the print's start instead (serials.mark_texts)
        logging.getLogger("helixhost.serials").warning("job %s: serials not given at queue time: %s", job["id"], e)
