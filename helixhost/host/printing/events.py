"""The controller's events and its word on the driver: subscribers, state changes, the job's state in the store,
faults, the link's and the drive's events turned into stop requests, and the driver's last fired line and the
journal of it. A mixin of :class:`.controller.PrintController` (``self`` is the controller).
"""
from __future__ import annotations

import asyncio
import json
import logging
import time

import numpy as np

from . import drivestop
from .base import StopPrint as _Stop, as_dict as _as_dict

log = logging.getLogger("helixhost.printer")


class ControllerEvents:
    """Events, states and the driver's reports of :class:`.controller.PrintController`."""

    #: inkjet link events that interrupt a print recoverably (the job pauses; resume() continues it)
    LINK_PAUSE_EVENTS = ("underrun", "host_lost", "driver_lost", "desync")

    #: inkjet link events that end a print
    LINK_FAIL_EVENTS = ("fault", "driver_error")

    def subscribe(self) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue(maxsize=1000)
        self._subs.append(q)
        return q

    def unsubscribe(self, q: asyncio.Queue) -> None:
        if q in self._subs:
            self._subs.remove(q)

    def _publish(self, type_: str, **kw) -> None:
        ev = {"type": type_, "time": time.time(), "job_id": self.job_id, **kw}
        for q in list(self._subs):
            try:
                q.put_nowait(ev)
            except asyncio.QueueFull:       # a slow subscriber loses its oldest events, never blocks us
                try:
                    q.get_nowait()
                    q.put_nowait(ev)
                except (asyncio.QueueEmpty, asyncio.QueueFull):
                    pass

    def _set_state(self, state: str, message: str = "") -> None:
        self.state = state
        self._lag.active = state not in ("disconnected", "idle", "error", "estop")    # fast probe only with a job
        if self.drive is not None:       # idle: a slow drive poll, well inside its 1 s comm watchdog
            self.drive.poll_hz = self.cfg.poll_hz if self._lag.active else min(self.cfg.poll_hz, self.IDLE_POLL_HZ)
            self.drive.disabled_poll_hz = None if self._lag.active else self.IDLE_DISABLED_POLL_HZ
            if self._lag.active and hasattr(self.drive, "wake_poll"):
                self.drive.wake_poll()
        self.message = message
        (log.warning if state in ("error", "estop") else log.info)("printer %s%s", state,
                                                                   f": {message}" if message else "")
        self._publish("state", state=state, message=message)

    def _job_state(self, state: str, message: str | None = None, report: dict | None = None, **fields) -> None:
        """Move the job to ``state`` in the store (fields: progress, last_line, ... see store.JOB_FIELDS);
        a report is kept as a ``report`` event (JSON)."""
        if self.job_id is None:
            return
        events = () if report is None else (("report", json.dumps(report, sort_keys=True)),)
        try:     # a store that cannot take it (full, locked): kept in memory, written later (.storeguard)
            # the report goes in the state's own transaction: whoever sees the job ended sees its report
            if not self.storeguard.job_state(self.job_id, state, message, fields, events):
                log.error("job %s: cannot record state %s now (kept, written when the store works): %s",
                          self.job_id, state, self.storeguard.problem)
        except Exception as e:
            log.error("job %s: cannot record state %s: %s", self.job_id, state, e)
        self._publish("job", state=state, message=message or "", **({"report": report} if report else {}))

    def _fault(self, source: str, message: str) -> None:
        log.warning("fault (%s): %s", source, message)
        self._publish("fault", source=source, message=message)
        try:        # with no job too: every fault is an event with an id, delivered by the outbox (issue 24)
            self.storeguard.event(self.job_id, "fault", f"{source}: {message}")
        except Exception:
            pass

    def _on_link_event(self, ev) -> None:
        ev = ev if isinstance(ev, dict) else {"type": str(getattr(ev, "type", ev)), "message": str(ev)}
        kind = str(ev.get("type", ""))
        msg = str(ev.get("message", kind))
        self._publish("link", event=kind, message=msg)
        self.healer.on_link_event(kind)      # keeps the driver's last report of the job (a reboot loses it)
        if self.state not in ("printing", "pausing", "starting"):
            return
        said = msg if msg.startswith("inkjet driver") else f"inkjet driver: {msg}"    # the link's say it once
        if kind in self.LINK_PAUSE_EVENTS:
            self._fault("inkjet", msg)
            self._request_stop(_Stop(said, state="paused", cause=kind))
        elif kind in self.LINK_FAIL_EVENTS and kind == "driver_error" and self.healer.reboot_seen:
            self._publish("warning", source="inkjet", message=f"after the driver's reboot: {msg}")   # a consequence
        elif kind in self.LINK_FAIL_EVENTS:
            self._fault("inkjet", msg)
            self._request_stop(_Stop(said))

    def _on_drive_event(self, ev: dict) -> None:
        kind = ev.get("type", "")
        msg = ev.get("message", kind)
        self._publish("drive", event=kind, message=msg)
        if kind == "position_jump":
            # a warning only: the sync check (driver's fired line vs drive position) decides
            self._publish("warning", source="drive", message=msg)
            return
        if kind == "quick_stop" and "commanded by the host" in str(msg):
            return                       # our own quick stop
        if kind in ("link_lost", "drive_fault", "quick_stop") and \
                self.state in ("printing", "pausing", "starting"):
            self._fault("drive", msg)
            # paused, not failed: the part survives; a resume after the fault reset checks the position
            self._request_stop(_Stop(f"drive: {msg}", state="paused", cause=drivestop.CAUSES[kind]))

    def _request_stop(self, stop: _Stop) -> None:
        if self._stop_reason is None:
            self._stop_reason = stop
        if self._wake is not None:
            self._wake.set()

    def _read_last_fired(self) -> int | None:
        st = self._link_status()
        v = st.get("last_fired")
        return int(v) if isinstance(v, (int, np.integer)) and v >= 0 else None

    def _link_status(self) -> dict:
        return _as_dict(self.link.status) if self.link is not None else {}

    def _link_stats(self) -> dict:
        return _as_dict(getattr(self.link, "stats", None)) if self.link is not None else {}

    def _journal(self, line: int, force: bool = False) -> None:
        now = time.monotonic()
        if self._last_journal is not None and not force:
            t, l0 = self._last_journal
            if l0 == line or now - t < self.JOURNAL_PERIOD_S:
                return
        self.storeguard.journal(self.job_id, int(line), force)    # never raises: kept if the store fails
        self._last_journal = (now, int(line))

    @staticmethod
    def _new_totals() -> dict:
        return {"lines_sent": 0, "blocks_sent": 0, "bytes_sent": 0, "segments": 0, "speed_changes": 0, "streaming_s": 0.0,
                "min_speed_factor": 1.0, "duration_s": 0.0, "underruns_at_start": None,
                "retransmits_at_start": None, "first_fired": None, "tile_upload_s": 0.0, "tile_uploaded": False}

    def _progress_of(self, last: int | None) -> float:
        info = self.info
        if info is None or last is None:
            return 0.0
        return min(1.0, max(0.0, (last + 1 - info.first_line) / max(1, info.total_lines)))
