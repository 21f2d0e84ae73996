"""``helixhost audit [--limit N] [--json]``: the audit trail of state-changing API requests (issue 15).

Reads the daemon's store directly (``--config`` / ``--data-dir``): who (key name and role), what
(method, path, answer), when and from which address; newest first.
"""
from __future__ import annotations

import json
import time


def register(sub) -> None:
    p = sub.add_parser("audit", help="show the audit trail (who changed what, when, from where)",
                       description="Show the daemon's audit trail of state-changing API requests, newest first.")
    p.add_argument("--config", metavar="FILE", help="daemon settings file (default: the shipped one)")
    p.add_argument("--data-dir", metavar="DIR", help="daemon data folder (overrides server.data_dir)")
    p.add_argument("--limit", type=int, default=50, metavar="N", help="how many records (default 50)")
    p.add_argument("--json", action="store_true", help="one JSON array")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..host.settings import Settings
    from ..host.store import JobStore
    settings = Settings.load(args.config, overrides={"data_dir": args.data_dir})
    db = settings.data_dir / "helixhost.db"
    if not db.exists():
        print(f"helixhost: no daemon database at {db} (give --data-dir or --config)")
        return 1
    store = JobStore(db)
    try:
        rows = store.audit_list(max(1, args.limit))
    finally:
        store.close()
    if args.json:
        print(json.dumps(rows))
        return 0
    for r in rows:
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(r["time"]))
        who = f"{r['who']} ({r['role']})" if r["who"] else "(wrong key)"
        print(f"{when}  {who:<28} {r['remote'] or '-':<16} {r['method']:<6} {r['path']:<32} {r['status']}"
              f"{'  ' + r['detail'] if r['detail'] else ''}")
    if not rows:
        print("the audit trail is empty")
    return 0
