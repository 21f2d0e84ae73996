"""Moved to :mod:`helixhost.aiotasks` (one home for the whole package)."""
from ...aiotasks import stop_task, stop_tasks  # noqa: F401
