"""helixhost: print host for a continuous helix binder-jet 3D printer."""
__version__ = "0.1.0"
