"""JSON helpers shared by the route components."""
from __future__ import annotations

from typing import Any

__all__ = ["jsonable", "query_int", "cancel_and_wait"]


def jsonable(x: Any):
    """Make controller output JSON-safe (numpy scalars, paths, tuples, NaN)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, float):
        return x if x == x and x not in (float("inf"), float("-inf")) else None
    if x is None or isinstance(x, (str, int, bool)):
        return x
    if hasattr(x, "item"):
        try:
            return jsonable(x.item())
        except Exception:
            pass
    return str(x)


def query_int(request, name: str, default: int, example: str = "") -> int:
    """The query parameter ``name`` as a whole number >= 1 (``default`` when absent); 400 naming it otherwise."""
    from .errors import ApiError
    raw = request.query.get(name, str(default))
    try:
        n = int(raw)
        if n < 1:
            raise ValueError
    except ValueError:
        raise ApiError(400, "bad_request", f"{name}={raw!r}: give a whole number >= 1"
                                           f"{', e.g. ' + example if example else ''}") from None
    return n


from ...aiotasks import stop_task as cancel_and_wait  # noqa: E402  (one home: helixhost.aiotasks)
