"""Stage 3 of the flow: drops become frames (the driver wire format, spec ``firmware_protocol/PROTOCOL.md``).

This package is the protocol's namespace, as the one module ``helixhost.protocol`` was (``from helixhost
import wire as P``): :mod:`.messages` (constants, states, messages), :mod:`.frames` (framing, CRC,
:class:`FrameDecoder`, :func:`encode`), :mod:`.codec1` (packed levels, DRLE), :mod:`.tile` (the drop tile),
:mod:`.codec2` (coverage runs on the tile). The link is apart, by concern (not imported here: the simulator
and the workers need only the format): :mod:`.transport` (the port), :mod:`.reliable` (window, credits, acks,
RTO), :mod:`.keepalive` (the ticker), and :mod:`helixhost.wire.link` (the session, ``InkjetLink``).
"""
from .messages import *  # noqa: F401,F403
from .frames import *  # noqa: F401,F403
from .codec1 import *  # noqa: F401,F403
from .tile import *  # noqa: F401,F403
from .codec2 import *  # noqa: F401,F403
from .tile import _check_tile  # noqa: F401  (the link validates a tile before upload)
