"""helixhost: print host for a continuous helix binder-jet 3D printer.

The packages follow the data flow, mesh -> samples -> drops -> frames -> device:
``geometry`` (machine, model, slicer, images), ``datapath`` (the firing planner), ``wire`` (the driver
wire format and link), ``motion`` (the lead-screw drive), ``host`` (print controller, pipeline, store,
API, daemon), ``commands`` (the CLI). ``config`` is the foundation every layer reads.

The module paths of the first, flat layout (``helixhost.machine``, ``helixhost.protocol``,
``helixhost.printer``...) keep importing: they are thin re-export modules in ``helixhost/_compat/``,
found through this package's ``__path__`` so that the old file names are free (git follows each moved
file by rename) and nothing new is written there.
"""
import os as _os

__version__ = "0.1.0"
__path__.append(_os.path.join(_os.path.dirname(__file__), "_compat"))
