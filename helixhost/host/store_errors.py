"""The job store's errors, below the store and its record mixins (:mod:`helixhost.host.store_access`), which
raise them; :mod:`helixhost.host.store` re-exports them (import them from there)."""
from __future__ import annotations

__all__ = ["StoreError", "NotFound", "Conflict", "IllegalTransition", "InvalidName"]


class StoreError(Exception):
    """A store operation was refused; the message says why and what to do."""
    code = "store_error"


class NotFound(StoreError, KeyError):
    code = "not_found"

    def __str__(self):          # KeyError would quote the message
        return str(self.args[0]) if self.args else "not found"


class Conflict(StoreError):
    """The request conflicts with the current state (another client, an active print)."""
    code = "conflict"


class IllegalTransition(Conflict):
    code = "illegal_transition"


class InvalidName(StoreError, ValueError):
    code = "invalid_name"
