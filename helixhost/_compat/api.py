"""Kept for compatibility: the HTTP API now lives in :mod:`helixhost.host.api`, and the print engine
(``Engine``, the composition root's) in :mod:`helixhost.host.daemon`; import them from there."""
from helixhost.host.api import *  # noqa: F401,F403
from helixhost.host.daemon import Engine  # noqa: F401
