"""The inkjet driver's serial cable: unplug and replug of its pseudo-terminal (a USB cable pull).

``PtyCable(inkjet, link=None)`` works on an :class:`helixsim.inkjet.InkjetSim` that serves a pty
(``open_pty``). ``await unplug(seconds, new_path=False)`` closes the pty pair: the slave path vanishes
from ``/dev/pts`` and a host holding it open gets EIO on every read and write, as when the cable of a
USB-serial board is pulled (EOF or EIO on reads, EIO on writes). The driver board keeps its power and so its state: line buffer, job,
tile, expected sequence number, record (a cable pull, not a reboot). It goes on firing buffered lines
as the encoder crosses them until its host-quiet watchdog says HOST_LOST. After ``seconds`` (wall) a
new pty pair is opened: with ``new_path`` it gets another ``/dev/pts`` number (ptys that come out with the
old one are held and skipped), else the lowest free one, normally the old number again.

``link``: a path the cable keeps as a symlink to the current slave (``helixhost-sim --inkjet-link
PATH``), what a udev rule gives on real hardware (``/dev/serial/by-id/usb-...``): it is removed while
unplugged (udev removes it when the device goes) and points at the new slave after the replug, so a
host configured with it finds the device again whatever its number.
"""
from __future__ import annotations

import asyncio
import logging
import os
import termios
import time
import tty

log = logging.getLogger("helixsim.cable")


def _close(fds) -> None:
    for fd in fds:
        try:
            os.close(fd)
        except OSError:
            pass


class PtyCable:
    """Unplug/replug of the inkjet driver's pty (see the module docstring)."""

    MAX_SECONDS = 600.0

    def __init__(self, inkjet, link: str | None = None):
        self.inkjet = inkjet
        self.link = os.path.abspath(link) if link else None
        self.unplugs = 0
        self.replugs = 0
        self.unplugged = False
        self.history: list[dict] = []
        self._task: asyncio.Task | None = None
        self._publish()

    @property
    def path(self) -> str | None:
        pty = self.inkjet._pty
        if pty is None:
            return None
        try:
            return os.ttyname(pty[1])
        except OSError:
            return None

    def _publish(self) -> None:
        """Point the link at the current slave (atomically), or remove it while unplugged."""
        if self.link is None:
            return
        path = self.path
        try:
            if path is None:
                if os.path.islink(self.link):
                    os.unlink(self.link)
                return
            tmp = f"{self.link}.tmp{os.getpid()}"
            if os.path.lexists(tmp):
                os.unlink(tmp)
            os.symlink(path, tmp)
            os.replace(tmp, self.link)
        except OSError as e:
            log.error("cannot maintain the inkjet link %s -> %s: %s", self.link, path, e)

    def status(self) -> dict:
        return {"path": self.path, "link": self.link, "unplugged": self.unplugged, "unplugs": self.unplugs,
                "replugs": self.replugs, "history": self.history[-5:]}

    async def unplug(self, seconds: float = 1.0, new_path: bool = False, wait: bool = False) -> dict:
        """Pull the cable now and plug it back in after ``seconds`` (wall). ``wait``: answer after the
        replug (with the new path), else at once. Returns {old_path, seconds, new_path, [path]}."""
        try:
            seconds = float(seconds)
        except (TypeError, ValueError):
            raise ValueError(f"seconds must be a number of seconds, got {seconds!r}") from None
        if not 0 <= seconds <= self.MAX_SECONDS:
            raise ValueError(f"seconds must be 0..{self.MAX_SECONDS:g}, got {seconds:g}")
        if not isinstance(new_path, bool):
            raise ValueError(f"new_path must be true or false, got {new_path!r}")
        if self.unplugged:
            raise ValueError("the cable is already out; wait for the replug (status: inkjet_cable)")
        ink = self.inkjet
        if ink._pty is None:
            raise ValueError("the inkjet driver is not on a pty (start the simulator with --inkjet-pty)")
        old = self.path
        conn = ink._conn
        if conn is not None:
            conn.pause()               # no reader on the fd any more
            conn.close()               # bytes on their way to the host are lost with the cable
        ink._conn = None
        _close(ink._pty)               # the slave node vanishes; the host's fd gives EIO
        ink._pty = None
        self.unplugged = True
        self.unplugs += 1
        self._publish()
        rec = {"old_path": old, "seconds": seconds, "new_path": new_path, "t_unplug": time.time()}
        self.history.append(rec)
        log.warning("inkjet cable pulled (%s); back in %.2f s", old, seconds)
        self._task = asyncio.get_running_loop().create_task(self._replug_after(seconds, rec), name="inkjet-replug")
        if wait:
            await asyncio.shield(self._task)
        return dict(rec)

    async def _replug_after(self, seconds: float, rec: dict) -> None:
        await asyncio.sleep(seconds)
        self.replug(rec)

    @staticmethod
    def _openpty(avoid: str | None) -> tuple[int, int]:
        """A new pty pair; with ``avoid``, one whose slave is not that path (the ptys skipped are closed)."""
        held = []
        try:
            for _ in range(16):
                master, slave = os.openpty()
                if avoid is None or os.ttyname(slave) != avoid:
                    return master, slave
                held.append((master, slave))          # the old number came free: hold it, take the next
            log.warning("replug: could not get a pty other than %s", avoid)
            return held.pop()
        finally:
            for pair in held:
                _close(pair)

    def replug(self, rec: dict | None = None) -> str:
        """Open the new pty pair and attach it to the driver (keeping all its state)."""
        from .inkjet import _PtyConn
        ink = self.inkjet
        master, slave = self._openpty(rec["old_path"] if rec is not None and rec.get("new_path") else None)
        tty.setraw(slave, termios.TCSANOW)
        os.set_blocking(master, False)
        ink._pty = (master, slave)
        ink._pty_baud_at = 0.0                     # read the new line's speed at once
        ink._conn = _PtyConn(ink, master, asyncio.get_running_loop())
        ink.connections += 1
        self.unplugged = False
        self.replugs += 1
        path = self.path
        self._publish()
        if rec is not None:
            rec.update(path=path, t_replug=time.time())
        log.warning("inkjet cable back in: %s", path)
        return path

    async def close(self) -> None:
        if self._task is not None and not self._task.done():
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):
                pass
        if self.link is not None and os.path.islink(self.link):
            try:
                os.unlink(self.link)
            except OSError:
                pass
