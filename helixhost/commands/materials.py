"""``helixhost materials list|load|set``: binder, sand and activator on the machine (issue 23).

    helixhost materials list [--json]
    helixhost materials load binder 2000 --lot B-2026-11 [--low 300] [--note "new tank"]
    helixhost materials set sand 41.5 [--lot S-17]        # what is on hand after weighing

Works on the daemon's store (``--config`` / ``--data-dir``) as ``helixhost audit`` does; every change is kept in
the audit trail as the CLI user.  Units: binder and activator in ml, sand in kg.
"""
from __future__ import annotations

import getpass
import json


def common(p) -> None:
    p.add_argument("--config", metavar="FILE", help="daemon settings file (default: the shipped one)")
    p.add_argument("--data-dir", metavar="DIR", help="daemon data folder (overrides server.data_dir)")


def open_store(args):
    """(settings, store) of the daemon's data dir; SystemExit with a message when there is none."""
    from ..host.settings import Settings
    from ..host.store import JobStore
    settings = Settings.load(args.config, overrides={"data_dir": args.data_dir})
    db = settings.data_dir / "helixhost.db"
    if not db.exists():
        raise SystemExit(f"helixhost: no daemon database at {db} (give --data-dir or --config)")
    return settings, JobStore(db)


def audit(store, what: str, detail: dict) -> None:
    store.audit_add(f"cli:{getpass.getuser()}", "admin", "local", "CLI", what, 200, json.dumps(detail))


def register(sub) -> None:
    p = sub.add_parser("materials", help="binder, sand and activator on the machine (list, load, set)",
                       description="Materials on the machine: what is on hand, loads with a lot, corrections.")
    s = p.add_subparsers(dest="action", required=True)
    ls = s.add_parser("list", help="what is on hand")
    common(ls)
    ls.add_argument("--json", action="store_true")
    for name, hlp in (("load", "add an amount from a lot"), ("set", "set what is on hand (after measuring)")):
        q = s.add_parser(name, help=hlp)
        common(q)
        q.add_argument("kind", choices=["binder", "sand", "activator"])
        q.add_argument("amount", type=float, help="binder/activator in ml, sand in kg")
        q.add_argument("--lot", help="the lot (batch) number")
        q.add_argument("--low", type=float, help="warn at or below this amount (default 10 %% of the load)")
        q.add_argument("--note")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..host import materials
    _, store = open_store(args)
    try:
        if args.action == "list":
            rows = materials.listing(store)
            if args.json:
                print(json.dumps(rows))
                return 0
            for m in rows:
                if not m["loaded_ever"]:
                    print(f"{m['kind']:<10} not loaded (not tracked: `helixhost materials load {m['kind']} AMOUNT "
                          f"--lot LOT`)")
                    continue
                flag = "  EMPTY" if m["empty"] else "  LOW" if m["low"] else ""
                print(f"{m['kind']:<10} {m['on_hand']:>10.2f} {m['unit']:<3} on hand  (lot {m['lot'] or '-'}, "
                      f"{m['used']:.2f} used of {m['loaded']:.2f}, low at {m['low_at']:.2f}){flag}")
            return 0
        fn = materials.load if args.action == "load" else materials.set_on_hand
        user = f"cli:{getpass.getuser()}"
        try:
            m = fn(store, args.kind, args.amount, args.lot, args.low, user, args.note)
        except materials.MaterialError as e:
            print(f"helixhost materials {args.action}: {e}")
            return 2
        audit(store, f"materials {args.action} {args.kind}", {"amount": args.amount, "lot": args.lot,
                                                               "note": args.note})
        print(f"{m['kind']}: {m['on_hand']:.2f} {m['unit']} on hand (lot {m['lot'] or '-'})")
        return 0
    finally:
        store.close()
