"""Errors of the drive client (and of drive maps' limits)."""
from __future__ import annotations

# ----------------------------------------------------------------------------------------------
# Errors
# ----------------------------------------------------------------------------------------------

class DriveError(RuntimeError):
    """Anything that went wrong talking to or commanding the drive; the message says what to do."""


class DriveCommError(DriveError):
    """The link to the drive is down or the drive does not answer."""


class DriveStateError(DriveError):
    """The CiA 402 state machine did not reach the expected state (or the drive is in the wrong state)."""


class DriveLimitError(DriveError, ValueError):
    """A command beyond the drive map's limits (speed, acceleration)."""


MODBUS_EXCEPTIONS = {
    0x01: ("illegal function", "the drive does not support this function code for that register"),
    0x02: ("illegal data address", "the drive has no such register"),
    0x03: ("illegal data value", "the drive refused the value (out of its range or not allowed in this state)"),
    0x04: ("server device failure", "the drive failed while handling the request"),
    0x05: ("acknowledge", "the drive accepted a long-running request; poll for completion"),
    0x06: ("server device busy", "the drive is busy; retry later"),
    0x08: ("memory parity error", "the drive reported a memory parity error"),
    0x0A: ("gateway path unavailable", "the Modbus gateway has no path to the drive"),
    0x0B: ("gateway target device failed to respond", "the drive behind the gateway did not answer"),
}


class ModbusExceptionError(DriveError):
    """The drive answered with a Modbus exception response; names the register and the exception."""

    def __init__(self, message: str, code: int, register: str):
        super().__init__(message)
        self.code = code
        self.register = register
