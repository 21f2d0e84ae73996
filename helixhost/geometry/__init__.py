"""Stage 1 of the flow: a mesh becomes samples.

``machine`` (the geometry contract), ``model`` (load, repair, place), ``builtin`` (the demo propeller),
``slicer`` (the helical slicer: coverage of every (line, nozzle)), ``images`` (pictures of revolutions).
Imports nothing from later stages.
"""
