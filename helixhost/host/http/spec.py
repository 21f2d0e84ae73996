"""Building blocks of the OpenAPI description, for every route component's ``openapi_paths``.

At the bottom with the rest of the HTTP core: :mod:`helixhost.host.openapi` assembles the document from
them, and a route component describes its own routes with them without importing the document.
"""
from __future__ import annotations

__all__ = ["err", "json_body", "png", "op", "AUTH_ERRORS", "JOB_ID"]


def err(desc: str) -> dict:
    return {"description": desc, "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}}


def json_body(desc: str, ref: str | None = None, schema: dict | None = None) -> dict:
    sch = {"$ref": f"#/components/schemas/{ref}"} if ref else (schema or {"type": "object"})
    return {"description": desc, "content": {"application/json": {"schema": sch}}}


def png(desc: str) -> dict:
    return {"description": desc, "content": {"image/png": {"schema": {"type": "string", "format": "binary"}}}}


AUTH_ERRORS = {"401": err("X-Api-Key header missing, or the key is wrong or revoked (WWW-Authenticate says how "
                          "to authenticate)"),
               "403": err("the key's role is too low (the error names the role needed)")}
JOB_ID = {"name": "id", "in": "path", "required": True, "schema": {"type": "integer", "minimum": 1},
          "description": "job number"}


def op(summary: str, responses: dict, *, tag: str, auth: bool = True, params=None, body=None,
       description: str | None = None) -> dict:
    o = {"summary": summary, "tags": [tag], "responses": dict(responses)}
    if description:
        o["description"] = description
    if auth:
        o["responses"].update(AUTH_ERRORS)
    else:
        o["security"] = []
    if params:
        o["parameters"] = params
    if body:
        o["requestBody"] = body
    return o
