"""The inkjet link's errors (``from helixhost.wire.link import LinkError`` keeps working): each message says
what happened and what to do."""
from __future__ import annotations


class LinkError(RuntimeError):
    """The inkjet link failed; the message says what happened and what to do."""


class LinkTimeout(LinkError):
    """No answer from the driver in time."""


class DriverLostError(LinkError):
    """The driver went quiet (no frame for driver_timeout_s) or the port failed."""


class DriverRefusedError(LinkError):
    """The driver answered a frame with an Error message."""


class LinkAbortedError(LinkError):
    """The operation was cancelled by abort()."""


class LinkClosedError(LinkError):
    """The link is closed (or was never opened)."""


class VersionError(LinkError):
    """The driver speaks another protocol major version."""
