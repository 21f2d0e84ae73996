"""Kept for compatibility: the HTTP API now lives in :mod:`helixhost.host.api`, and the print engine
(``Engine``, the composition root's) in :mod:`helixhost.host.daemon`; import them from there."""
import warnings as _warnings

from helixhost.host.api import *  # noqa: F401,F403
from helixhost.host.daemon import Engine  # noqa: F401

_warnings.warn("helixhost.api is an old module path kept for compatibility: import helixhost.host.api "
               "(and Engine from helixhost.host.daemon) instead", DeprecationWarning, stacklevel=2)
