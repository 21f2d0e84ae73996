"""A serial device that vanishes and comes back: the inkjet link's reopen with backoff and its second HELLO.

A USB-serial driver board whose cable is pulled (or a pty whose master closes) makes every read and
write on the open port fail with EIO, and its device node goes away; plugged back in it appears
again, at the same path or, for ``/dev/ttyUSBn``, maybe another one, which is why the link should be
configured with a stable name (``/dev/serial/by-id/usb-...`` from udev; ``helixhost-sim --inkjet-link``).

:class:`ReopenMixin` is the part of :class:`helixhost.wire.link.InkjetLink` that deals with it:

* the reader thread reopens the configured URL with a bounded exponential backoff
  (``REOPEN_FIRST_S`` doubling to ``REOPEN_MAX_S``), counting attempts; the reason the port failed and
  the last reopen error are kept: :attr:`port_problem` says, while the port is down, which device failed,
  how, what to do, and when the next attempt is (the print controller puts it in its pause reason);
* once the port is open again and the driver was known before, the link says HELLO again before it sends
  anything sequenced: the reply proves a driver answers on the new device and gives its ``next_seq``.
  When that lies in our send window (a cable pull: the board kept its state) the unacked frames are
  retransmitted from there and the stream goes on; the ``reconnected`` event says which device answered
  and whether it is the same driver. A ``next_seq`` outside the window means another driver state (a
  reboot): the status that follows raises the link's ``desync``, as before.
"""
from __future__ import annotations

import asyncio
import logging
import os
import random
import time

from .. import wire as P

log = logging.getLogger("helixhost.link")


class ReopenMixin:
    """Reopen with backoff and re-handshake (see the module docstring); mixed into InkjetLink."""

    REOPEN_FIRST_S = 0.1
    REOPEN_MAX_S = 2.0
    REHELLO_TIMEOUT_S = 5.0

    _rehello_task = None
    _reopen_delay = None
    _reopen_attempts = 0
    _port_why: str | None = None
    _reopen_error: str | None = None
    _next_reopen_t: float | None = None
    _port_down_since: float | None = None

    # ------------------------------------------------------------------ reader thread side
    def _device_name(self) -> str:
        """The configured URL, with the device it resolves to when that differs (a symlink)."""
        url = self.url
        if "://" in url:
            return url
        try:
            real = os.path.realpath(url)
        except OSError:
            return url
        return url if real == url else f"{url} (-> {real})"

    def _port_failed_text(self, e) -> str:
        why = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        self._port_why = why
        self._port_down_since = time.monotonic()
        self._reopen_error = None
        return (f"inkjet serial device {self._device_name()} failed ({why}): the device vanished or errors "
                f"(cable, USB, the driver board's power?); reconnect it: the host reopens {self.url} by itself "
                f"(every {self.REOPEN_MAX_S:g} s at most) and shakes hands again")

    def _reopen_failed(self, e) -> None:
        """One failed reopen (reader thread): remember why, wait the next backoff step (or until closed)."""
        d = self.REOPEN_FIRST_S if self._reopen_delay is None else min(self.REOPEN_MAX_S, self._reopen_delay * 2)
        self._reopen_delay = d
        self._reopen_attempts += 1
        self._reopen_error = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        self._next_reopen_t = time.monotonic() + d
        self._closing.wait(d)

    def _reopen_reset(self) -> None:
        self._reopen_delay = None
        self._next_reopen_t = None
        self._port_down_since = None

    @property
    def port_problem(self) -> str | None:
        """While the port is down: which device failed, how, and what to do (None while it works)."""
        if self._port_ok or not self._opened:
            return None
        since = self._port_down_since
        out = [f"inkjet serial device {self._device_name()} failed"
               + (f" {time.monotonic() - since:.1f} s ago" if since is not None else "")
               + (f" ({self._port_why})" if self._port_why else "")]
        if self._reopen_error:
            out.append(f"reopening it fails: {self._reopen_error} (attempt {self._reopen_attempts})")
        if self._next_reopen_t is not None:
            out.append(f"next attempt in {max(0.0, self._next_reopen_t - time.monotonic()):.1f} s")
        out.append(f"reconnect the driver board's cable (and check its power); the host reopens {self.url} by "
                   f"itself, then resume the job")
        return "; ".join(out)

    def reopen_stats(self) -> dict:
        return {"reopen_attempts": self._reopen_attempts, "rehellos": self._stats.get("rehellos", 0),
                "port_problem": self.port_problem}

    # ------------------------------------------------------------------ loop side
    def _start_rehello(self) -> None:
        if self._rehello_task is None or self._rehello_task.done():
            self._rehello_task = self._loop.create_task(self._rehello(), name="inkjet-rehello")

    async def _rehello(self) -> None:
        """HELLO on the reopened port; then retransmit what is unacked and go on (see the module docstring)."""
        nonce = random.getrandbits(32)
        fut = self._loop.create_future()
        self._hello_waiter = (nonce, fut)
        t0 = time.monotonic()
        rep = None
        try:
            while not self._closing.is_set() and time.monotonic() - t0 < self.REHELLO_TIMEOUT_S:
                if not self._port_ok:
                    return                   # failed again: the next reopen starts another one
                self._send_raw(P.encode(P.Hello(max_payload=self.max_payload, nonce=nonce)))
                try:
                    rep = await asyncio.wait_for(asyncio.shield(fut), 0.25)
                    break
                except asyncio.TimeoutError:
                    continue
        except asyncio.CancelledError:
            raise
        finally:
            if self._hello_waiter is not None and self._hello_waiter[1] is fut:
                self._hello_waiter = None
            self._rehello_task = None if self._rehello_task is asyncio.current_task() else self._rehello_task
        self._stats["rehellos"] = self._stats.get("rehellos", 0) + 1
        lo = next(iter(self._unacked)) if self._unacked else self._seq
        if rep is None:
            same, what = None, f"no HELLO_REPLY within {self.REHELLO_TIMEOUT_S:g} s"
        else:
            # a desync before this HELLO already moved our seq to the rebooted driver's 0, so its next_seq 0
            # falls in our window: restarted all the same (it said so first; finding A's "state kept")
            same = (rep.next_seq - lo) % (1 << 16) <= (self._seq - lo) % (1 << 16) and \
                not getattr(self, "_seq_reset", False)
            what = (f"the driver answers HELLO ({rep.firmware or 'firmware ?'}, next seq {rep.next_seq}"
                    f"{', its state kept: the stream goes on' if same else ', outside our window: it restarted'})")
            self._seq_reset = False          # reported once; from here the stream is this boot's
        msg = f"inkjet port {self._device_name()} reopened: {what}"
        (log.info if same else log.warning)(msg)
        self._emit({"type": "reconnected", "message": msg, "same_driver": same,
                    "next_seq": None if rep is None else rep.next_seq})
        if self._unacked and self._port_ok:
            self._retransmit("port reopened")
        self._pump()
