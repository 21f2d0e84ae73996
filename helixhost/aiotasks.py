"""Stopping a background task: the one idiom of every helper that runs one (the printer's idle guard, keeper and
heal, the API's loop monitor and key watch, the notifier's dispatchers, the build box).

``await stop_task(t)`` cancels ``t`` (unless it is done, None, or the task calling: a helper stopping itself
from inside would wait on itself) and waits until it has ended; its CancelledError and its own errors are
swallowed (each helper logs its own failures where they happen).
"""
from __future__ import annotations

import asyncio


async def stop_task(task: asyncio.Task | None) -> None:
    """Cancel ``task`` and wait for it to end (see the module docstring)."""
    if task is None or task is asyncio.current_task():
        return
    if not task.done():
        task.cancel()
    try:
        await task
    except (asyncio.CancelledError, Exception):
        pass


async def stop_tasks(*tasks: asyncio.Task | None) -> None:
    """:func:`stop_task` for each, in order."""
    for t in tasks:
        await stop_task(t)
