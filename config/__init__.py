"""Shipped configuration: machine profiles, drive maps, daemon settings (the top-level config/ folder)."""
