"""The mesh warning class alone, without the mesh libraries: the CLI silences it at start-up (each warning
reaches the operator through logging and the repair report) without importing trimesh and scipy for every
``helixhost job ...`` call. :mod:`helixhost.geometry.model` re-exports it; it is the same class."""
from __future__ import annotations


class MeshWarning(UserWarning):
    """A mesh loaded but looks suspicious (e.g. probably in the wrong units)."""
