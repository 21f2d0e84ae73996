"""A serial device that vanishes and comes back: the inkjet link's reopen with backoff and its second HELLO.

A USB-serial driver board whose cable is pulled (or a pty whose master closes) makes every read and
write on the open port fail with EIO, and its device node goes away; plugged back in it appears
again, at the same path or, for ``/dev/ttyUSBn``, maybe another one, which is why the link should be
configured with a stable name (``/dev/serial/by-id/usb-...`` from udev; ``helixhost-sim --inkjet-link``).

:class:`ReopenMixin` is the session's part of :class:`helixhost.wire.link.InkjetLink` that deals with it:

* the transport (:class:`helixhost.wire.transport.SerialTransport`, its reader thread) reopens the configured
  URL with a bounded exponential backoff (``REOPEN_FIRST_S`` doubling to ``REOPEN_MAX_S``), counting attempts;
  the reason the port failed and the last reopen error are kept: :attr:`port_problem` says, while the port is
  down, which device failed, how, what to do, and when the next attempt is (the print controller puts it in
  its pause reason);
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
import random
import time

from .. import wire as P

log = logging.getLogger("helixhost.link")


class ReopenMixin:
    """Reopen with backoff and re-handshake (see the module docstring); mixed into InkjetLink."""

    REHELLO_TIMEOUT_S = 5.0

    _rehello_task = None

    @property
    def port_problem(self) -> str | None:
        """While the port is down: which device failed, how, and what to do (None while it works)."""
        if not self._opened:
            return None
        return self.port.problem()

    def _device_name(self) -> str:
        return self.port.device_name()

    def reopen_stats(self) -> dict:
        return {"reopen_attempts": self.port.reopen_attempts, "rehellos": self._stats.get("rehellos", 0),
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
            while not self.port.closing and time.monotonic() - t0 < self.REHELLO_TIMEOUT_S:
                if not self.port.ok:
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
        w = self.window
        lo = next(iter(w.unacked)) if w.unacked else w.seq
        if rep is None:
            same, what = None, f"no HELLO_REPLY within {self.REHELLO_TIMEOUT_S:g} s"
        else:
            # a desync before this HELLO already moved our seq to the rebooted driver's 0, so its next_seq 0
            # falls in our window: restarted all the same (it said so first; finding A's "state kept")
            # (or its reset notice came before it: a second reboot before the new boot acked a frame of ours)
            in_window = (rep.next_seq - lo) % (1 << 16) <= (w.seq - lo) % (1 << 16)
            same = in_window and not getattr(self, "_seq_reset", False)
            verdict = ("its state kept: the stream goes on" if same else "it restarted (it said so first)" if in_window
                       else "outside our window: it restarted")
            what = f"the driver answers HELLO ({rep.firmware or 'firmware ?'}, next seq {rep.next_seq}, {verdict})"
            self._seq_reset = False          # reported once; from here the stream is this boot's
        msg = f"inkjet port {self._device_name()} reopened: {what}"
        (log.info if same else log.warning)(msg)
        self._emit({"type": "reconnected", "message": msg, "same_driver": same,
                    "next_seq": None if rep is None else rep.next_seq})
        if self.window.unacked and self.port.ok:
            self.window.retransmit("port reopened")
        self._pump()
