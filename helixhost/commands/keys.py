"""``helixhost keys add NAME --role ROLE | list | revoke NAME``: the daemon's API keys (issue 15).

Works on the daemon's data folder directly (``--config`` / ``--data-dir``), so only someone who may
read that folder manages keys; a running daemon sees changes at once (it reads the key rows on every
request).  A new key is printed ONCE: the store keeps only its scrypt hash.
"""
from __future__ import annotations

import json
import sys
import time


def _store(args):
    from ..host.access import import_legacy_key
    from ..host.settings import Settings
    from ..host.store import JobStore
    settings = Settings.load(args.config, overrides={"data_dir": args.data_dir})
    store = JobStore(settings.data_dir / "helixhost.db")
    try:
        import_legacy_key(store, settings.read_api_key())     # the key of earlier versions, as the daemon does
    except Exception as e:
        print(f"helixhost: note: the settings key (server.api_key or data_dir/api_key) was not imported: {e}",
              file=sys.stderr)
    return store


def _when(t) -> str:
    return time.strftime("%Y-%m-%d %H:%M", time.localtime(t)) if t else "-"


#: the access layer's roles (``helixhost.host.access.ROLES``, tests/test_cli_startup.py keeps them equal): named here
#: so that building the parser, which every ``helixhost --help`` does, does not import the daemon's HTTP stack
ROLES = ("viewer", "operator", "admin")


def register(sub) -> None:
    p = sub.add_parser("keys", help="manage the daemon's API keys (roles viewer, operator, admin)",
                       description="Add, list and revoke API keys. Roles: viewer (watch), operator (also "
                                   "upload, queue, start, pause, resume, abort), admin (also audit, keys). "
                                   "The emergency stop works with every key.")
    p.add_argument("--config", metavar="FILE", help="daemon settings file (default: the shipped one)")
    p.add_argument("--data-dir", metavar="DIR", help="daemon data folder (overrides server.data_dir)")
    ks = p.add_subparsers(dest="keys_cmd", metavar="add|list|revoke", required=True)
    a = ks.add_parser("add", help="create a key; it is shown once")
    a.add_argument("name", help="who or what uses it: a person or station ('anna', 'floor-screen')")
    a.add_argument("--role", required=True, choices=ROLES)
    a.add_argument("--json", action="store_true", help="print the key and its record as JSON")
    li = ks.add_parser("list", help="list the keys (never the keys themselves)")
    li.add_argument("--json", action="store_true")
    r = ks.add_parser("revoke", help="revoke a key (it stops working at once, its name stays in the audit)")
    r.add_argument("name")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..host.access import AccessError, add_key, public_key
    from ..host.store import StoreError
    store = _store(args)
    try:
        if args.keys_cmd == "add":
            secret, row = add_key(store, args.name, args.role)
            if args.json:
                print(json.dumps({"key": secret, **public_key(row)}))
            else:
                print(f"key {row['name']!r} ({row['role']}) created; it is shown this once, store it now:")
                print(secret)
            return 0
        if args.keys_cmd == "list":
            rows = [public_key(k) for k in store.key_list()]
            if args.json:
                print(json.dumps(rows))
                return 0
            print(f"{'name':<24} {'role':<9} {'created':<16} {'last used':<16} state")
            for k in rows:
                state = f"revoked {_when(k['revoked'])}" if k["revoked"] else "active"
                print(f"{k['name']:<24} {k['role']:<9} {_when(k['created']):<16} {_when(k['last_used']):<16} "
                      f"{state}{' (the settings key: server.api_key or data_dir/api_key)' if k['legacy'] else ''}")
            return 0
        if args.keys_cmd == "revoke":
            row = store.key_revoke(args.name)
            print(f"key {row['name']!r} ({row['role']}) revoked; it is refused from now on")
            return 0
    except (AccessError, StoreError) as e:
        print(f"helixhost: {e}", file=sys.stderr)
        return 1
    finally:
        store.close()
    return 2
