"""The API's errors: one JSON shape for every error, ``{"error": {"code", "message"}}`` plus extras.

Route components raise :class:`ApiError`; the core's middleware turns it into the response.  Nothing here
imports the rest of the host, so every route module may import it.
"""
from __future__ import annotations

from aiohttp import web

__all__ = ["ApiError", "EngineUnavailable", "error_response", "HTTP_CODES"]


class ApiError(Exception):
    def __init__(self, status: int, code: str, message: str, extra: dict | None = None,
                 headers: dict | None = None):
        super().__init__(message)
        self.status, self.code, self.message, self.extra = status, code, message, extra or {}
        self.headers = dict(headers or {})       # e.g. WWW-Authenticate on a 401


class EngineUnavailable(ApiError):
    def __init__(self, message: str):
        super().__init__(503, "engine_unavailable", message)


def error_response(status: int, code: str, message: str, extra: dict | None = None) -> web.Response:
    body = {"error": {"code": code, "message": message}}
    body.update(extra or {})
    return web.json_response(body, status=status)


HTTP_CODES = {400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found",
               405: "method_not_allowed", 409: "conflict", 413: "payload_too_large", 422: "invalid_model",
               503: "engine_unavailable"}


