"""The print controller's status (``PrintController.status()``, shown by the API and the dashboard) and the
job report (what a print made), read from the controller's state; nothing here changes it."""
from __future__ import annotations

import math

import numpy as np


def status_of(self) -> dict:
    """``PrintController.status()``: the keys of docs/CONTRACTS.md (``self``: the controller)."""
    m, L = self.machine, self.machine.lines_per_rev
    st = self.drive.state if self.drive is not None else None
    ls = self._link_status()
    stats = self._link_stats()
    turns = st.turns if st is not None else 0.0
    n, k, ang, z = m.turns_to_position(turns)
    seg, info = self._seg, self.info
    last = ls.get("last_fired")
    last = int(last) if isinstance(last, (int, np.integer)) else None
    progress = 0.0
    time_left = None
    rev_total = len(info.revolutions) if info is not None else 0
    if info is not None and last is not None and self.job_id is not None:
        progress = min(1.0, max(0.0, (last + 1 - info.first_line) / info.total_lines))
        rate = self.rate.value if self.state == "printing" and self.rate.value > 1 else \
            m.line_rate_hz * self.speed_factor
        time_left = round((info.last_line - last) / rate, 2)
    buffered = int(ls.get("buffered", 0) or 0)
    free = ls.get("free")
    cap = buffered + int(free) if isinstance(free, (int, np.integer)) else None
    return {
        "state": self.state, "job_id": self.job_id,
        "revolution": n - (info.revolutions.start if info is not None else 0), "revolution_abs": n,
        "revolutions_total": rev_total, "line": k, "abs_line": math.floor(turns * L),
        "last_fired": last, "z_mm": round(z, 4), "angle_deg": round(math.degrees(ang), 3),
        "speed_rps": round(st.velocity_rps, 5) if st is not None else 0.0,
        "speed_factor": round(self.speed_factor, 3),
        "buffer_fill": round(buffered / cap, 4) if cap else 0.0, "buffer_lines": buffered,
        "lookahead_lines": self._lookahead(seg, last if last is not None else -1) if seg else 0,
        "link": {"retransmits": int(stats.get("retransmits", 0) or 0),
                 "crc_errors": int(stats.get("crc_errors", 0) or 0),
                 "bytes_tx": int(stats.get("bytes_tx", 0) or 0), "bytes_rx": int(stats.get("bytes_rx", 0) or 0),
                 "connected": bool(self.link is not None and getattr(self.link, "connected", True)),
                 "underruns": int(ls.get("underruns", 0) or 0), "driver_state": ls.get("state")},
        "drive": {"state": st.state if st is not None else None, "fault": bool(st.fault) if st else False,
                  "connected": bool(self.drive is not None and self.drive.connected),
                  "turns": round(turns, 6),
                  "poll_fit": getattr(self.drive, "poll_fit", None)},     # rtu: does poll_hz fit the line
        "progress": round(progress, 5), "time_left_s": time_left,
        "workers": self.workers.status() if getattr(self, "workers", None) is not None else None,
        "loop_lag_ms": self._lag.snapshot(), "message": self.message,
        "codec": self.codec, "tile": dict(self.tile_status),
        "parts": parts_of(self),
        "connection": self.keeper.status() if getattr(self, "keeper", None) is not None else None,
        "auto_resume": self.healer.status() if getattr(self, "healer", None) is not None else None,
    }


def parts_of(self) -> list:
    """The current job's placed parts for the dashboard: index, label, excluded_from (line, or None)."""
    info, pipe = self.info, self._pipe
    if info is None or self.job_id is None:
        return []
    out = dict((int(p), int(a)) for p, a in (pipe.exclusions if pipe is not None else []))
    return [{"index": int(i), "label": str(lb), "excluded_from": out.get(int(i))} for i, lb in (info.parts or [])]

def report_of(self) -> dict:
    """The job's report (``self``: the controller): lines sent and fired, underruns, speed changes, timing."""
    info, t = self.info, self._totals
    ls, stats = self._link_status(), self._link_stats()
    last = self._read_last_fired()
    first = info.first_line if info is not None else 0
    fired = 0 if last is None or info is None else max(0, min(last, info.last_line) + 1 - first)
    under = int(ls.get("underruns", 0) or 0) - int(t["underruns_at_start"] or 0)
    retx = int(stats.get("retransmits", 0) or 0) - int(t["retransmits_at_start"] or 0)
    pipe = self._pipe
    return {"job_id": self.job_id, "revolutions": len(info.revolutions) if info else 0,
            "first_line": first, "last_line": info.last_line if info else None,
            "lines_total": info.total_lines if info else 0, "lines_sent": t["lines_sent"],
            "lines_fired": fired, "last_fired": last, "underruns": max(0, under),
            "retransmits": max(0, retx), "crc_errors": int(stats.get("crc_errors", 0) or 0),
            "blocks_sent": t["blocks_sent"], "bytes_sent": t["bytes_sent"], "segments": t["segments"],
            "speed_changes": t["speed_changes"], "min_speed_factor": round(t["min_speed_factor"], 3),
            "duration_s": round(t["duration_s"], 3), "streaming_s": round(t["streaming_s"], 3),
            "loop_lag_ms": self._lag.job_snapshot(), "codec": self.codec,
            "tile_upload_s": t["tile_upload_s"], "tile_uploaded": t["tile_uploaded"],
            "worker_cpu_s": round(pipe.worker_cpu_s, 3) if pipe else None}
