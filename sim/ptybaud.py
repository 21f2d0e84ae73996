"""The baud rate set on a tty by whoever opened it (pyserial sets it with tcsetattr; a pty keeps it)."""
from __future__ import annotations

import termios

#: termios speed constant -> bits per second (the B* constants this platform has)
SPEEDS = {getattr(termios, n): int(n[1:]) for n in dir(termios) if n[:1] == "B" and n[1:].isdigit()}


def termios_baud(fd: int) -> int | None:
    """Output speed of the tty ``fd`` in baud; None when unset (B0), custom (BOTHER) or unreadable."""
    try:
        ospeed = termios.tcgetattr(fd)[5]
    except (termios.error, OSError):
        return None
    v = SPEEDS.get(ospeed)
    return v or None
