"""Stage 2 of the flow: coverage samples -> drop levels (the firing planner, :mod:`.planner`).

``helixhost.datapath`` was one module; every public name it had imports from here.
"""
from .planner import *  # noqa: F401,F403
from .planner import __all__, hashed_uniform, planner_for  # noqa: F401
