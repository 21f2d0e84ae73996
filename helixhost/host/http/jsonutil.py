"""JSON helpers shared by the route components."""
from __future__ import annotations

from typing import Any

__all__ = ["jsonable"]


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
