"""Kept for compatibility: the code now lives in :mod:`helixhost.host.report`; import it from there.

This module IS that module (same object in sys.modules), so every name, and monkeypatching, still work.
"""
import importlib as _importlib
import sys as _sys
import warnings as _warnings

_warnings.warn("helixhost.report is an old module path kept for compatibility: import helixhost.host.report instead",
               DeprecationWarning, stacklevel=2)

_sys.modules[__name__] = _importlib.import_module("helixhost.host.report")
