"""Tile management (codec 2) and the codec choice: the driver must hold this machine's drop tile before a codec-2 job.

The tile (the firing planner's periodic drop levels, ``FiringPlanner.tile``) is computed once per machine,
in a thread. :meth:`TileManager.ensure` uploads it unless the driver reports holding it, publishing
``tile`` events with progress; ``status`` is what ``PrintController.status()["tile"]`` shows.
"""
from __future__ import annotations

import asyncio
import logging
import time
from typing import Callable

import numpy as np

from .base import PrintError, as_dict
from .bounded import StepTimeout, tile_budget_s

log = logging.getLogger("helixhost.printer")


class TileManager:
    """``publish(type, **fields)`` sends controller events; ``set_state(state, message)`` / ``get_state()``
    show the upload as the printer's state (it can take seconds); ``stop_reason()`` returns the exception
    that ends the upload early (a stop request), or None."""

    def __init__(self, machine, baudrate: int, publish: Callable, set_state: Callable, get_state: Callable,
                 stop_reason: Callable):
        self.machine = machine
        self.baudrate = int(baudrate)
        self._publish, self._set_state, self._get_state, self._stop_reason = publish, set_state, get_state, stop_reason
        self.tile_of: tuple | None = None    # (tile_id, tile uint8 (P, N)) of this machine, computed once
        self.status = {"state": "none", "tile_id": None, "bytes": 0, "sent_bytes": 0, "uploads": 0,
                       "skipped": 0, "upload_s": 0.0, "message": "", "preloads": 0}
        self._preload: asyncio.Task | None = None     # the upload started at connect (see preload)
        self._preload_link = None

    def machine_tile(self) -> tuple[int, np.ndarray]:
        """(tile_id, tile) of this machine's drop schedule (FiringPlanner.tile; runs in a thread, once)."""
        from ...datapath import FiringPlanner
        from ...wire import tile_id_of
        tile = FiringPlanner(self.machine).tile
        return tile_id_of(tile, self.machine.bits_per_pixel), tile

    async def ensure(self, link, job_id, background: bool = False) -> tuple[int, float | None]:
        """Make the driver on ``link`` hold the tile. Returns (tile id for CONFIGURE, seconds the upload
        took, or None when nothing was uploaded). ``background`` (the upload at connect, no job in hand):
        the printer's state is left alone and no stop request ends it."""
        from ...wire import line_bytes
        loop = asyncio.get_running_loop()
        if not background:
            await self._join_preload(link)
        if self.tile_of is None:
            self.tile_of = await loop.run_in_executor(None, self.machine_tile)
        tid, tile = self.tile_of
        m, ts = self.machine, self.status
        total = tile.shape[0] * line_bytes(m.num_nozzles, m.bits_per_pixel)
        ts.update(tile_id=tid, bytes=total)
        held = link.tile or {}
        if held.get("tile_state") == "READY" and held.get("tile_id") == tid:
            await link.upload_tile(tid, tile, m.bits_per_pixel)       # returns at once: skipped
            ts.update(state="held", sent_bytes=0, skipped=ts["skipped"] + 1,
                      message=f"the driver holds drop tile {tid:#010x}")
            return tid, None
        if as_dict(link.status).get("state") in ("ACTIVE", "STOPPED"):
            await link.abort()          # the driver refuses a new tile under a codec-2 job
        est = total / (self.baudrate / 10.0)
        msg = f"uploading drop tile, {total / 1e6:.1f} MB, ~{est:.0f} s"
        ts.update(state="uploading", sent_bytes=0, message=msg)
        prev_state = self._get_state()
        if not background:
            self._set_state("starting", msg)
        self._publish("tile", state="uploading", tile_id=tid, bytes=total, sent_bytes=0, progress=0.0,
                      estimate_s=round(est, 1), message=msg)

        def bytes_tx() -> int:
            return int(as_dict(getattr(link, "stats", None)).get("bytes_tx", 0) or 0)
        tx0 = bytes_tx()
        t0 = time.monotonic()
        task = loop.create_task(link.upload_tile(tid, tile, m.bits_per_pixel), name="tile-upload")
        budget = tile_budget_s(total, self.baudrate)     # a frame nobody acknowledges must not hang it (.bounded)
        try:
            while not task.done():
                await asyncio.wait({task}, timeout=0.5)
                if not task.done() and time.monotonic() - t0 > budget:
                    raise StepTimeout(f"the drop tile upload ({total / 1e6:.1f} MB, "
                                      f"{min(total, bytes_tx() - tx0) / max(1, total):.0%} sent)", budget)
                stop = None if background else self._stop_reason()
                if stop is not None:
                    raise stop
                sent = min(total, bytes_tx() - tx0)
                ts["sent_bytes"] = sent
                if not task.done():
                    self._publish("tile", state="uploading", tile_id=tid, bytes=total, sent_bytes=sent,
                                  progress=round(sent / total, 4), elapsed_s=round(time.monotonic() - t0, 2),
                                  message=msg)
            res = task.result()
        except BaseException as e:
            if not task.done():
                task.cancel()
            ts.update(state="none", message=f"drop tile upload failed: {e}")
            self._publish("tile", state="failed", tile_id=tid, bytes=total, message=ts["message"])
            raise
        dt = time.monotonic() - t0
        ts.update(state="held", sent_bytes=total, uploads=ts["uploads"] + int(bool(res.get("uploaded"))),
                  upload_s=round(ts["upload_s"] + dt, 3),
                  message=f"drop tile {tid:#010x} uploaded: {total / 1e6:.1f} MB in {dt:.1f} s")
        self._publish("tile", state="held", tile_id=tid, bytes=total, sent_bytes=total, progress=1.0,
                      elapsed_s=round(dt, 2), message=ts["message"])
        log.info("%s", ts["message"])
        if not background:
            self._set_state(prev_state, f"{ts['message']}; preparing job {job_id}")
        return tid, (dt if res.get("uploaded") else None)


    # ------------------------------------------------------------ upload at connect
    def preload(self, link, want_codec, inkjet_url: str = "") -> asyncio.Task | None:
        """Upload the tile now, in the background, to an idle driver that was just connected (so the first job
        does not wait ~21 s for it on helix-ref). Nothing when the job would not use codec 2, when the driver
        runs a job, or when it already holds this tile (a job's :meth:`ensure` checks the tile again and
        uploads on a mismatch). The printer's state is left alone (it stays idle; the tile's own status and
        ``tile`` events show the progress). Returns the task, or None."""
        if self._preload is not None and not self._preload.done():
            if self._preload_link is link:
                return self._preload
            self._preload.cancel()        # started on a link that is gone since
        try:
            if choose_codec(want_codec, getattr(link, "info", None), inkjet_url) != 2:
                return None
        except PrintError:
            return None                   # print.codec 2 on a 1.0 driver: the job says so when it starts
        if as_dict(link.status).get("state") in ("ACTIVE", "STOPPED"):
            return None                   # a job the daemon left behind: recovery owns the driver
        self._preload_link = link
        self._preload = asyncio.get_running_loop().create_task(self._preload_run(link), name="tile-preload")
        return self._preload

    async def _preload_run(self, link) -> None:
        try:
            tid, dt = await self.ensure(link, None, background=True)
            if dt is not None:
                self.status["preloads"] += 1
                log.info("drop tile %#010x uploaded at connect in %.1f s: the next job need not wait for it", tid, dt)
        except asyncio.CancelledError:
            raise
        except Exception as e:            # the job's ensure() tries again and says what went wrong
            log.warning("drop tile upload at connect failed (the next job uploads it): %s", e)

    async def _join_preload(self, link) -> None:
        """A job's ensure(): let an upload started at connect finish (on this link) instead of starting over."""
        task = self._preload
        if task is None or task.done() or asyncio.current_task() is task:
            return
        if self._preload_link is not link:
            task.cancel()
            return
        t_up = None                              # the clock starts once the preload is sending
        while not task.done():
            if t_up is None and self.status.get("state") == "uploading":
                t_up = time.monotonic()
            if t_up is not None and time.monotonic() - t_up > tile_budget_s(self.status["bytes"], self.baudrate):
                # the preload hangs (a frame nobody acknowledges): cancelled, the job uploads it itself
                task.cancel()
                log.warning("the drop tile upload started at connect did not finish in time: cancelled")
                return
            ts = self.status
            self._set_state(self._get_state(), f"finishing the drop tile upload started at connect "
                                               f"({ts['sent_bytes'] / max(1, ts['bytes']):.0%} of "
                                               f"{ts['bytes'] / 1e6:.1f} MB)")
            await asyncio.wait({task}, timeout=0.5)
            stop = self._stop_reason()
            if stop is not None:
                raise stop

    def cancel_preload(self) -> None:
        if self._preload is not None and not self._preload.done():
            self._preload.cancel()


def choose_codec(want, info: dict | None, inkjet_url: str) -> int:
    """The line codec for a job from ``print.codec`` (``want``) and the driver's hello (``info``): auto = 2 when the driver
    decodes it, else 1; 2 on a driver without it is refused (PrintError saying what to do)."""
    info = info or {}
    codecs = set(info.get("codecs") or [1])
    if want in ("auto", None):
        return 2 if 2 in codecs else 1
    want = int(want)
    if want == 2 and 2 not in codecs:
        raise PrintError(f"print.codec is 2, but the inkjet driver at {info.get('url', inkjet_url)} "
                         f"({info.get('firmware') or 'firmware ?'}, protocol {info.get('version_major')}."
                         f"{info.get('version_minor')}) decodes only codec {', '.join(map(str, sorted(codecs)))}: "
                         f"update the driver firmware to protocol 1.1, or set print.codec to auto or 1")
    if want not in (1, 2):
        raise PrintError(f"print.codec {want!r} is not auto, 1 or 2: fix the settings file")
    return want
