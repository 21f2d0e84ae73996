"""What several route components need of a model file: its check on upload/queue (in a worker thread), and
the rule that a job file which came over the API names its parts only inside the daemon's files directory.

The rule (issue 24): a part named by an absolute path, by a path with ``..``, or by a name that leads out of
the files directory (a symlink) is refused, and the error shows no path outside that directory. Local tools
on the controller PC (``helixhost slice``, ``estimate``, ``pack``...) load job files with
:func:`helixhost.geometry.model.prepare` directly and keep naming local files as they like.
"""
from __future__ import annotations

import asyncio
import logging
import os
import traceback
from pathlib import Path, PurePosixPath, PureWindowsPath

from ...config import ConfigError, load_yaml
from ..http.errors import ApiError
from ..http.jsonutil import jsonable
from ..store import StoreError
from ..store_calls import api_error

log = logging.getLogger("helixhost.api")

JOB_SUFFIXES = (".yaml", ".yml")


def _refuse(display: str, i: int, why: str) -> ApiError:
    return ApiError(422, "part_outside_files", f"{display}: parts[{i}] {why}; a job file sent to the daemon names "
                                               f"its parts by the names of files uploaded to it (GET /api/files), "
                                               f"e.g. 'file: bracket.stl': upload the parts first")


def check_job_parts(path: Path, files_dir: Path, display: str) -> None:
    """Refuse (ApiError 422 ``part_outside_files``) a job file whose parts are not files inside ``files_dir``.
    Anything that is not a job file (a mesh, a print-grid pattern) passes. Reads the file (a worker thread)."""
    if Path(path).suffix.lower() not in JOB_SUFFIXES:
        return
    try:
        data = load_yaml(Path(path))
    except ConfigError as e:
        raise ApiError(422, "invalid_model", str(e).replace(str(path), display)) from None
    if not isinstance(data, dict) or "pattern" in data or not isinstance(data.get("parts"), list):
        return                                      # a pattern file, or not a job: the model check says what
    base = Path(files_dir).resolve()
    for i, part in enumerate(data["parts"]):
        f = part.get("file") if isinstance(part, dict) else None
        if not isinstance(f, str) or f.startswith("builtin:"):
            continue                                # a missing file key: the model check names it
        if PurePosixPath(f).is_absolute() or PureWindowsPath(f).is_absolute() or f.startswith("~"):
            raise _refuse(display, i, f"names an absolute path ({PurePosixPath(f).name!r} elsewhere on the PC)")
        if ".." in PurePosixPath(f.replace("\\", "/")).parts:
            raise _refuse(display, i, f"names a path with '..' ({PurePosixPath(f).name!r} outside the daemon's files)")
        try:
            target = (base / f).resolve()
        except (OSError, RuntimeError, ValueError):
            raise _refuse(display, i, f"names {f!r}, which cannot be resolved") from None
        if base not in target.parents:
            raise _refuse(display, i, f"names {f!r}, which leads out of the daemon's files (a symlink)")
        if not target.is_file():
            raise ApiError(422, "invalid_model", f"{display}: parts[{i}] names {f!r}, which is not uploaded to the "
                                                 f"daemon; upload it first (POST /api/files), then this job file")


def validate_model(ctx, path: Path, display: str, units: str = "mm", files_dir: Path | None = None) -> dict | None:
    """Check a model file with helixhost.geometry.model.prepare (call it in a worker thread). The report
    dict, or None when the model module is unavailable. ApiError 422 with the model's error text, the
    file's own path shown as ``display`` and the files directory left out of every path."""
    files_dir = Path(files_dir if files_dir is not None else ctx.store.files_dir)
    if not str(path).startswith("builtin:"):
        check_job_parts(Path(path), files_dir, display)

    def shown(e) -> str:
        return str(e).replace(str(path), display).replace(str(files_dir) + os.sep, "").replace(
            str(files_dir.resolve()) + os.sep, "")
    try:
        from ...geometry import model as model_mod
    except Exception as e:
        log.warning("helixhost.model unavailable (%s); %s stored without validation", e, display)
        return None
    try:
        pm = model_mod.prepare(str(path), ctx.machine_profile(), units=units)
    except (model_mod.MeshError, model_mod.PlacementError, ConfigError, ValueError) as e:
        raise ApiError(422, "invalid_model", shown(e)) from None
    except Exception as e:           # malformed files can make parsers fail in odd ways
        log.warning("model check of %s failed: %s\n%s", display, e, traceback.format_exc())
        raise ApiError(422, "invalid_model", f"{display}: cannot read this model: {type(e).__name__}: "
                                             f"{shown(e)}") from None
    rep = getattr(pm, "report", None)
    out = {}
    try:
        out = rep.to_dict() if rep is not None and hasattr(rep, "to_dict") else {}
    except Exception:
        out = {}
    parts = getattr(pm, "parts", None)
    if parts is not None:
        out["parts"] = len(parts)
    return jsonable(out)


def engine_error(ctx, op: str, jid: int, e: BaseException) -> ApiError:
    """The API's answer when the print engine failed to ``op`` job ``jid``: 503 for a timeout or an
    unreachable machine (naming the settings to check), 409 for a refusal, store errors mapped."""
    if isinstance(e, ApiError):
        return e
    if isinstance(e, StoreError):
        return api_error(e)
    if isinstance(e, asyncio.TimeoutError):
        return ApiError(503, "engine_timeout", f"the print engine did not confirm '{op}' of job {jid} within "
                                               f"{ctx.timeout:g} s; check the machine (GET /api/printer)")
    if isinstance(e, (ConnectionError, OSError)):
        return ApiError(503, "machine_unreachable", f"cannot {op} job {jid}: the machine is not reachable: "
                                                    f"{type(e).__name__}: {e}; check inkjet.url and drive.url "
                                                    f"in the settings and that the machine is powered")
    msg = str(e) or type(e).__name__
    try:
        st = ctx.engine.status() or {}
    except Exception:
        st = {}
    if (st.get("link") or {}).get("connected") is False or (st.get("drive") or {}).get("connected") is False:
        s = ctx.settings
        return ApiError(503, "machine_unreachable", f"cannot {op} job {jid}: {msg} (inkjet.url {s.inkjet.url}, "
                                                    f"drive.url {s.drive.url}; POST /api/printer/reset reconnects)")
    return ApiError(409, "refused", f"the print engine refused to {op} job {jid}: {msg}")
