"""OpenAPI 3.1 description of the daemon's HTTP API (served at ``GET /api/openapi.json``).

Written as data; ``tests/test_api.py`` checks that every route registered in the aiohttp app is
described here and every path here is registered.
"""
from __future__ import annotations

import copy

from .. import __version__


from .http.spec import AUTH_ERRORS, JOB_ID, err as _err, json_body as _json, op as _op, png as _png  # noqa: F401


def _control(verb: str, extra: str = "") -> dict:
    return {"post": _op(f"{verb.capitalize()} the job{extra}", {
        "200": _json("done", "JobResult"),
        "202": _json("accepted; the print engine is still working on it (follow the WebSocket)", "JobResult"),
        "404": _err("no such job"),
        "409": _err("not allowed in the job's state, or another client got there first"),
        "503": _err("print engine unavailable or not answering")}, tag="jobs", params=[JOB_ID])}


SPEC: dict = {
    "openapi": "3.1.0",
    "info": {"title": "helixhost print host API", "version": __version__,
             "description": "HTTP + WebSocket API of the helix binder-jet print host (OctoPrint/Moonraker "
                            "conventions). Every /api route except /api/version needs the X-Api-Key header. "
                            "Errors are {\"error\": {\"code\", \"message\"}}."},
    "servers": [{"url": "/"}],
    "security": [{"ApiKey": []}],
    "tags": [{"name": n} for n in ("server", "printer", "files", "jobs", "dashboard")],
    "paths": {
        "/": {"get": _op("The operator's dashboard (HTML)", {"200": {"description": "HTML page",
                                                                     "content": {"text/html": {}}}},
                         tag="dashboard", auth=False)},
        "/{filename}": {"get": _op("A top-level dashboard file (style.css, app.js, ...)", {
            "200": {"description": "the file"}, "404": _err("no such file")}, tag="dashboard", auth=False,
            params=[{"name": "filename", "in": "path", "required": True, "schema": {"type": "string"}}])},
        "/static/{path}": {"get": _op("A dashboard file under helixhost/web/", {
            "200": {"description": "the file"}, "404": _err("no such file")}, tag="dashboard", auth=False,
            params=[{"name": "path", "in": "path", "required": True, "schema": {"type": "string"}}])},
        "/api/version": {"get": _op("Server and API version (no key needed)", {"200": _json("versions", "Version")},
                                    tag="server", auth=False)},
        "/api/openapi.json": {"get": _op("This description", {"200": _json("OpenAPI 3.1 document")}, tag="server")},
        "/api/logs": {"get": _op("Last log lines", {"200": _json("log lines", schema={
            "type": "object", "properties": {"lines": {"type": "array", "items": {"$ref": "#/components/schemas/LogLine"}}}}),
            "400": _err("bad lines parameter")}, tag="server",
            params=[{"name": "lines", "in": "query", "schema": {"type": "integer", "minimum": 1, "default": 200}}])},
        "/api/printer": {"get": _op("Machine status", {"200": _json("status", "PrinterStatus")}, tag="printer")},
        "/api/printer/emergency_stop": {"post": _op("Emergency stop: stop the arm and firing now", {
            "200": _json("stopped"), "503": _err("print engine unavailable")}, tag="printer")},
        "/api/printer/reset": {"post": _op("Leave emergency stop or error: reconnect, reset a drive fault", {
            "200": _json("reset"), "503": _err("print engine unavailable or the machine does not answer")},
            tag="printer")},
        "/api/printer/live/{kind}.png": {"get": _op("Live picture of the revolution being printed", {
            "200": _png("disk (projection with the arm) or strip (flattened revolution)"),
            "404": _err("unknown kind"), "503": _err("print engine unavailable")}, tag="printer",
            params=[{"name": "kind", "in": "path", "required": True, "schema": {"enum": ["disk", "strip"]}},
                    {"name": "marker", "in": "query", "required": False,
                     "description": "0 leaves out the arm / current-line marker (for clients that draw their own)",
                     "schema": {"type": "string", "enum": ["0", "1"], "default": "1"}}])},
        "/api/files": {
            "get": _op("Uploaded files", {"200": _json("files", schema={
                "type": "object", "properties": {"files": {"type": "array", "items": {"$ref": "#/components/schemas/File"}}}})},
                tag="files"),
            "post": _op("Upload a model (STL/OBJ/PLY/3MF/...) or job (.yaml) file; it is validated", {
                "201": _json("stored under the returned name (never overwrites: a clash gets a new name)", "Upload"),
                "400": _err("not a multipart upload with a 'file' field, or a bad file name"),
                "413": _err("larger than server.upload_limit_mb"),
                "422": _err("the model or job cannot be printed (the mesh or placement error)")},
                tag="files", body={"required": True, "content": {"multipart/form-data": {"schema": {
                    "type": "object", "required": ["file"], "properties": {
                        "file": {"type": "string", "format": "binary"},
                        "units": {"type": "string", "description": "units of a bare mesh file (mm, cm, m, inch)"}}}}}}),
        },
        "/api/files/{name}": {
            "get": _op("One file's record", {"200": _json("file", "File"), "404": _err("no such file")}, tag="files",
                       params=[{"name": "name", "in": "path", "required": True, "schema": {"type": "string"}}]),
            "delete": _op("Delete a file", {"200": _json("deleted"), "404": _err("no such file"),
                                            "409": _err("an unfinished job uses it")}, tag="files",
                          params=[{"name": "name", "in": "path", "required": True, "schema": {"type": "string"}}]),
        },
        "/api/jobs": {
            "get": _op("Jobs, newest first", {"200": _json("jobs", schema={
                "type": "object", "properties": {"jobs": {"type": "array", "items": {"$ref": "#/components/schemas/Job"}}}}),
                "400": _err("unknown state")}, tag="jobs",
                params=[{"name": "state", "in": "query", "schema": {"type": "string"},
                         "description": "comma-separated states to list"}]),
            "post": _op("Queue a job for an uploaded file (or builtin:propeller)", {
                "201": _json("queued", "JobResult"), "400": _err("bad request body"),
                "404": _err("no such file"), "422": _err("the model cannot be printed")}, tag="jobs",
                body={"required": True, "content": {"application/json": {"schema": {"$ref": "#/components/schemas/NewJob"}}}}),
        },
        "/api/jobs/{id}": {
            "get": _op("One job", {"200": _json("job", "JobResult"), "404": _err("no such job")}, tag="jobs",
                       params=[JOB_ID]),
            "delete": _op("Delete a job that is not printing", {"200": _json("deleted"), "404": _err("no such job"),
                                                                "409": _err("printing or paused")},
                          tag="jobs", params=[JOB_ID]),
        },
        "/api/jobs/pack": {"post": _op("Pack uploaded parts into the build volume and store the job file", {
            "201": _json("packed: file (the stored job file; queue it with POST /api/jobs), picture_png_base64, summary, placements"),
            "202": _json('"background": true: the packing task (GET /api/jobs/pack/{task} for progress, DELETE to cancel)'),
            "409": _err("background: a packing is running already"),
            "400": _err("bad request body"), "404": _err("no such file"),
            "422": _err("a model cannot be used, or the parts do not fit (unplaced lists them)")}, tag="jobs",
            body={"required": True, "content": {"application/json": {"schema": {
                "type": "object", "required": ["parts"], "properties": {
                    "parts": {"type": "array", "items": {"type": "object", "required": ["file"], "properties": {
                        "file": {"type": "string"}, "copies": {"type": "integer", "minimum": 1, "maximum": 1000},
                        "units": {"type": "string"}}}},
                    "gap_mm": {"type": "number", "minimum": 0, "maximum": 100},
                    "rotate": {"type": "string", "enum": ["none", "z", "free"]},
                    "name": {"type": "string"}, "partial": {"type": "boolean"},
                    "background": {"type": "boolean"}}}}}})},
        "/api/jobs/{id}/estimate": {"get": _op("Print time, binder and sand of the job, after a preflight of every "
                                               "revolution", {
            "200": _json("estimate (time_s, binder_ml, sand_*_l, parts[])"), "404": _err("no such job"),
            "422": _err("the model cannot be used, or a revolution fails the preflight (revolution, parts)")},
            tag="jobs", params=[JOB_ID, {"name": "preflight", "in": "query", "schema": {"type": "string",
                                          "enum": ["0", "1"]}, "description": "0: time and sand only"}])},
        "/api/jobs/{id}/preview.png": {"get": _op("Preview picture of the job's model on the machine", {
            "200": _png("preview"), "404": _err("no such job"), "422": _err("the model cannot be sliced"),
            "503": _err("slicer/preview module unavailable")}, tag="jobs", params=[JOB_ID])},
        "/api/jobs/{id}/start": _control("start", " (exactly one of several racing clients wins)"),
        "/api/jobs/{id}/pause": _control("pause", " (decelerate, stop at a recorded line)"),
        "/api/jobs/{id}/resume": _control("resume", " (re-sync from the recorded line)"),
        "/api/jobs/{id}/abort": _control("abort", " (quick stop; a queued job is just cancelled)"),
        "/api/jobs/{id}/exclude": {"post": _op("Stop printing one part of the printing or paused job; the others go "
                                               "on (from the first line not yet handed to the sender)", {
            "200": _json("exclusion: part, label, from_line; job (options.excluded lists them)"),
            "400": _err("no part named"), "404": _err("no such job"),
            "409": _err("not the print in progress, no such part, or the part is already excluded")}, tag="jobs",
            params=[JOB_ID], body={"required": True, "content": {"application/json": {"schema": {
                "type": "object", "required": ["part"], "properties": {
                    "part": {"oneOf": [{"type": "integer", "minimum": 1}, {"type": "string"}],
                             "description": "the part's index (1..) or its label"}}}}}})},
        "/api/history": {"get": _op("Finished jobs, most recent first", {"200": _json("history", schema={
            "type": "object", "properties": {"jobs": {"type": "array", "items": {"$ref": "#/components/schemas/Job"}},
                                             "events": {"type": "array", "items": {"$ref": "#/components/schemas/Event"}}}})},
            tag="jobs", params=[{"name": "limit", "in": "query", "schema": {"type": "integer", "minimum": 1, "default": 50}}])},
        "/websocket": {"get": _op("WebSocket stream", {"101": {"description": "switching protocols"}}, tag="server",
                                  params=[{"name": "api_key", "in": "query", "schema": {"type": "string"},
                                           "description": "the API key (or the X-Api-Key header)"}],
                                  description="Server -> client JSON messages: {type: hello}, {type: status, ...PrinterStatus} "
                                              "at server.status_hz (>= 2 Hz), {type: job, event, job}, {type: log, line, level, "
                                              "time}, and the print engine's events ({type: ...}). Client -> server: "
                                              "{op: ping} -> {type: pong}.")},
    },
    "components": {
        "securitySchemes": {"ApiKey": {"type": "apiKey", "in": "header", "name": "X-Api-Key"}},
        "schemas": {
            "Error": {"type": "object", "required": ["error"], "properties": {"error": {
                "type": "object", "required": ["code", "message"],
                "properties": {"code": {"type": "string"}, "message": {"type": "string"}}}}},
            "Version": {"type": "object", "properties": {"server": {"type": "string"}, "api": {"type": "string"},
                                                         "version": {"type": "string"}, "text": {"type": "string"},
                                                         "scheduling": {"type": "object", "description": "the event loop thread's scheduling (policy, priority, nice, asked, note)"}}},
            "File": {"type": "object", "properties": {"name": {"type": "string"}, "original": {"type": "string"},
                                                      "size": {"type": "integer"}, "sha256": {"type": "string"},
                                                      "uploaded": {"type": "number"}}},
            "Upload": {"type": "object", "properties": {"file": {"$ref": "#/components/schemas/File"},
                                                        "validated": {"type": "boolean"},
                                                        "report": {"type": ["object", "null"]}}},
            "NewJob": {"type": "object", "required": ["file"], "properties": {
                "file": {"type": "string"}, "name": {"type": "string"}, "units": {"type": "string"},
                "options": {"type": "object"}}},
            "Job": {"type": "object", "properties": {
                "id": {"type": "integer"}, "name": {"type": "string"}, "file": {"type": "string"},
                "machine": {"type": ["string", "null"]}, "options": {"type": "object"},
                "state": {"enum": ["queued", "printing", "paused", "completed", "aborted", "failed", "interrupted"]},
                "message": {"type": ["string", "null"]}, "created": {"type": "number"},
                "started": {"type": ["number", "null"]}, "finished": {"type": ["number", "null"]},
                "progress": {"type": "number"}, "last_line": {"type": ["integer", "null"]},
                "revolutions": {"type": ["integer", "null"]}, "owner": {"type": ["string", "null"]}}},
            "JobResult": {"type": "object", "properties": {"job": {"$ref": "#/components/schemas/Job"},
                                                           "message": {"type": "string"}}},
            "Event": {"type": "object", "properties": {"id": {"type": "integer"}, "job_id": {"type": ["integer", "null"]},
                                                       "time": {"type": "number"}, "kind": {"type": "string"},
                                                       "message": {"type": "string"}}},
            "LogLine": {"type": "object", "properties": {"time": {"type": "number"}, "level": {"type": "string"},
                                                         "logger": {"type": "string"}, "line": {"type": "string"}}},
            "PrinterStatus": {"type": "object", "description": "helixhost.printer.PrintController.status() plus "
                                                               "engine and job; state 'unavailable' without an engine",
                              "properties": {
                                  "state": {"type": "string"}, "job_id": {"type": ["integer", "null"]},
                                  "revolution": {"type": ["integer", "null"]}, "revolutions_total": {"type": ["integer", "null"]},
                                  "line": {"type": ["integer", "null"]}, "z_mm": {"type": ["number", "null"]},
                                  "angle_deg": {"type": ["number", "null"]}, "speed_rps": {"type": ["number", "null"]},
                                  "buffer_fill": {"type": ["number", "null"]}, "buffer_lines": {"type": ["integer", "null"]},
                                  "link": {"type": "object"}, "drive": {"type": "object"},
                                  "progress": {"type": ["number", "null"]}, "time_left_s": {"type": ["number", "null"]},
                                  "loop_lag_ms": {"type": ["number", "null"]}, "message": {"type": ["string", "null"]},
                                  "engine": {"type": "object", "properties": {
                                      "available": {"type": "boolean"}, "state": {"type": "string"},
                                      "error": {"type": ["string", "null"]}}},
                                  "job": {"oneOf": [{"$ref": "#/components/schemas/Job"}, {"type": "null"}]},
                                  "machine": {"type": "string"}, "scheduling": {"type": "object", "description": "the event loop thread's scheduling (policy, priority, nice, asked, note)"}}},
        },
    },
}


from .calibration_api import openapi_paths as _calibration_paths   # noqa: E402  (issue 14)
SPEC["paths"].update(_calibration_paths(_op, _json, _err, _png))
from .partmap_api import openapi_paths as _partmap_paths   # noqa: E402  (issue 13)
SPEC["paths"].update(_partmap_paths(_op, _err, _png, JOB_ID))
from .routes.record import openapi_paths as _record_paths   # noqa: E402  (issue 22)
SPEC["paths"].update(_record_paths(_op, _json, _err, JOB_ID))
from .pack_tasks import openapi_paths as _pack_task_paths   # noqa: E402  (issue 13)
SPEC["paths"].update(_pack_task_paths(_op, _json, _err))
from .routes.consumables import openapi_paths as _consumables_paths   # noqa: E402  (issue 23)
SPEC["paths"].update(_consumables_paths(_op, _json, _err))
from .notify.routes import openapi_paths as _notify_paths   # noqa: E402  (issue 24)
SPEC["paths"].update(_notify_paths(_op, _json))
from .buildbox_api import openapi_paths as _buildbox_paths   # noqa: E402  (issue 24)
SPEC["paths"].update(_buildbox_paths(_op, _json, _err))


def spec() -> dict:
    """A fresh copy of the OpenAPI document (with the access routes and every operation's role)."""
    from .access import annotate_spec
    return annotate_spec(copy.deepcopy(SPEC))
