"""Every await on the way from a resume to streaming has a deadline (chaos finding 7, issue 12).

A resume used to hang for good when one step of the segment start never answered: the inkjet driver's
acknowledgement of CONFIGURE (a reliable frame the link retransmits for ever while the driver keeps reporting),
a frame of the drop tile upload, or the tile upload started at connect that a job's upload waits for. The API
answered 503 after its ``server.control_timeout_s`` and every later resume 409 "nothing to resume: the printer
is paused", with nothing logged: the print task sat on the await.

:func:`step` runs one such await with a deadline; when it passes, :class:`StepTimeout` names the step and the
time, so the resume comes back to ``paused`` with that reason (``drivestop.not_started``) and the next resume
starts afresh. The deadlines are well inside the API's 30 s and far above what the step takes on a loaded
machine (a CONFIGURE is acked within a round trip, milliseconds; the tile within twice its link time).
"""
from __future__ import annotations

import asyncio

#: the inkjet driver's acknowledgement of CONFIGURE (a round trip; retransmitted on loss by the link)
CONFIGURE_S = 10.0
#: the tile upload beyond its own link time estimate (the link's own confirmation wait is 2x + 5 s)
TILE_EXTRA_S = 15.0
#: a pause, an abort and a stop have deadlines too (issue 20: a chaos run left the printer "pausing" for good,
#: the STOP_AT frame retransmitted with no acknowledgement while the monitor sat on it): the driver's
#: acknowledgement of STOP_AT (a round trip, as CONFIGURE)
STOP_AT_S = 10.0
#: a whole pause, from its request to the arm standing still (the deceleration at the slowest ramp is seconds)
PAUSE_S = 45.0
#: the print task winding down after an abort or an emergency stop (then it is cancelled: the job is aborted
#: with the await it hung on in the message)
WIND_DOWN_S = 15.0


def standstill_s(velocity_rps: float, decel_rps2: float) -> float:
    """Deadline of a controlled stop from ``velocity_rps`` at ``decel_rps2`` (the drive's own wait is 1.2x + 1 s)."""
    return 2.0 * abs(velocity_rps) / max(decel_rps2, 1e-6) + 10.0


def where(task) -> str:
    """The innermost await a task sits on (``file:line in function``), for a message naming the step that hung."""
    try:
        frames = task.get_stack()
    except Exception:
        return "an unknown step"
    if not frames:
        return "an unknown step"
    f = frames[-1]
    return f"{f.f_code.co_name} ({f.f_code.co_filename.rsplit('/', 1)[-1]}:{f.f_lineno})"


class StepTimeout(Exception):
    """One step of the segment start did not answer in time: ``what`` (for the operator) and ``seconds``."""

    def __init__(self, what: str, seconds: float):
        super().__init__(f"{what} did not answer within {seconds:g} s")
        self.what, self.seconds = what, float(seconds)


async def step(aw, seconds: float, what: str):
    """``await aw`` with a deadline; :class:`StepTimeout` naming ``what`` when it passes (the await is cancelled)."""
    try:
        return await asyncio.wait_for(aw, seconds)
    except asyncio.TimeoutError:
        raise StepTimeout(what, seconds) from None


def tile_budget_s(tile_bytes: int, baudrate: int) -> float:
    """Deadline of a whole tile upload of ``tile_bytes`` at ``baudrate`` (10 bits a byte on the wire)."""
    return 2.0 * tile_bytes / (max(1, int(baudrate)) / 10.0) + TILE_EXTRA_S


async def settle_link(link) -> None:
    """After a step on the inkjet link timed out: drop what the link still queues for the driver (its abort,
    bounded), so the next resume's frames are not stuck behind a frame nobody acknowledges."""
    if link is None:
        return
    try:
        await asyncio.wait_for(link.abort(), 3.0)
    except Exception:
        pass


async def drop_stale_frames(link) -> bool:
    """Before a resume's CONFIGURE: frames the last segment's sender left queued in the link (a line block that
    was waiting for the driver's credit when the pause cancelled the sender) go first and, with no credit coming
    from a paused driver, hold the CONFIGURE behind them for good: the resume hang of chaos finding 7
    (``link_frames_dup@pause+link_drop@prefill``, the await chain ending in ``_reliable``). They belong to the
    old segment (CONFIGURE flushes the driver anyway): the link's abort drops them. True when there were any."""
    if link is None:
        return False
    try:
        pending = int((link.stats or {}).get("pending", 0) or 0)
    except Exception:
        return False
    if pending:
        await settle_link(link)
    return bool(pending)
