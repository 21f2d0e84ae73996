"""The lead-screw drive: CiA 402 over Modbus TCP/RTU (spec ``firmware_protocol/DRIVES.md``).

:mod:`.cia402` (controlword, statusword, states), :mod:`.maps` (drive maps ``config/drives/*.yaml``),
:mod:`.errors`, :mod:`.drive` (:class:`DriveClient`, the client the host runs). ``helixhost.motion``
was one module; every public name it had imports from here.
"""
from .cia402 import *  # noqa: F401,F403
from .errors import *  # noqa: F401,F403
from .maps import *  # noqa: F401,F403
from .drive import *  # noqa: F401,F403
from .drive import log  # noqa: F401
