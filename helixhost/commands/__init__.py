"""One module per ``helixhost`` sub-command; each exposes ``register(subparsers)``.

The module's ``register`` adds its sub-parser and sets ``func=run`` where
``run(args) -> int`` is the command. Modules are imported lazily by
:mod:`helixhost.cli` so that ``helixhost --help`` stays fast.
"""
COMMANDS = ["slice", "preview", "demo", "serve", "job", "pack", "estimate", "keys", "audit", "calibrate", "materials", "maintenance",
            "check_driver", "check_drive", "record", "box"]
