"""The optional extras (``pip install 'helixhost[EXTRA]'``) and the import of their modules where a feature
needs them.

A plain ``pip install helixhost`` brings what the slicer, the daemon, the API and ``helixhost demo`` need.
A feature that is off by default and needs a heavy or system-bound package imports it through :func:`need`
at its point of use, never at a module's top: without the extra, everything else imports and runs, and
the feature answers with :class:`MissingExtra` (an ImportError) naming the feature, the package and the
command that installs it. ``tests/test_dependencies.py`` checks every such import against its extra.
"""
from __future__ import annotations

import importlib

__all__ = ["EXTRAS", "MissingExtra", "need"]

#: extra -> the distributions it adds (pyproject.toml [project.optional-dependencies] says the versions)
EXTRAS = {
    "record": ("reportlab", "zxing-cpp", "pylibdmtx"),   # the build record's PDF, the parts' Data Matrix marks
    "plant": ("paho-mqtt",),                              # events to the plant's MQTT broker
    "opcua": ("asyncua", "cryptography"),                 # the read-only OPC UA server
}


class MissingExtra(ImportError):
    """A feature's optional package is not installed; the message says which extra brings it."""

    def __init__(self, message: str, extra: str):
        super().__init__(message)
        self.extra = extra


def need(module: str, extra: str, feature: str, dist: str | None = None, hint: str = ""):
    """Import ``module`` for ``feature`` (words that end "... needs DIST"), or raise :class:`MissingExtra`:
    "``feature`` needs ``dist``: pip install 'helixhost[extra]'" (``hint``: what else it needs, e.g. a
    system library; the import's own error follows in brackets)."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        dist = dist or module.split(".")[0]
        raise MissingExtra(f"{feature} needs {dist}: pip install 'helixhost[{extra}]'{hint} ({e})",
                           extra) from None
