"""Old (flat layout) module paths, kept for compatibility. Nothing to import from here directly.

Each module here is found as ``helixhost.<name>`` (this folder is on ``helixhost.__path__``) and re-exports
where the code now lives. New code imports the new paths; ``tests/test_layout.py`` checks both.
"""
