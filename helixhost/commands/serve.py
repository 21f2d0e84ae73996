"""``helixhost serve [--config FILE] [--port P] [--data-dir DIR] [--host H]``: run the print host daemon."""
from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("serve", help="run the print host daemon (HTTP + WebSocket API, dashboard, print loop)",
                       description="Run the print host daemon. Settings: --config FILE (default: the shipped "
                                   "config/helixhost.yaml). Prints 'helixhost: listening on http://HOST:PORT' "
                                   "when ready; SIGTERM or Ctrl-C stops it safely.")
    p.add_argument("--config", metavar="FILE", help="settings file (YAML); default: shipped config/helixhost.yaml")
    p.add_argument("--port", type=int, metavar="P", help="TCP port (overrides server.port; 0 = any free port)")
    p.add_argument("--host", metavar="H", help="interface to listen on (overrides server.host)")
    p.add_argument("--data-dir", metavar="DIR", help="data folder (overrides server.data_dir)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..host.daemon import serve
    from ..host.settings import Settings
    settings = Settings.load(args.config, overrides={"port": args.port, "data_dir": args.data_dir,
                                                     "host": args.host})
    return serve(settings, verbose=getattr(args, "verbose", 0))
