"""``helixhost maintenance list|done ITEM [--note]``: the service plan of the machine profile (issue 23).

``list`` shows each item's use since it was last done against its interval (drops, hours, revolutions, jobs,
days), ``due`` at 90 %, ``OVERDUE`` at 100 % (``blocking`` items refuse a job start then); ``done`` starts the
item's counters again and keeps who, when and the note (the maintenance log and the audit trail).
"""
from __future__ import annotations

import getpass
import json
import time

from .materials import audit, common, open_store


def register(sub) -> None:
    p = sub.add_parser("maintenance", help="the service plan: due and overdue items, mark one done",
                       description="The machine profile's maintenance: items, due by use; mark one done.")
    s = p.add_subparsers(dest="action", required=True)
    ls = s.add_parser("list", help="each item's state")
    common(ls)
    ls.add_argument("--json", action="store_true")
    d = s.add_parser("done", help="mark an item done (its counters start again)")
    common(d)
    d.add_argument("item")
    d.add_argument("--note", help="what was done (kept in the log)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..geometry.machine import Machine
    from ..host import maintenance
    settings, store = open_store(args)
    try:
        machine = Machine.load(settings.machine.profile)
        if args.action == "done":
            try:
                it = maintenance.done(store, machine, args.item, f"cli:{getpass.getuser()}", args.note)
            except maintenance.MaintenanceError as e:
                print(f"helixhost maintenance done: {e}")
                return 2
            audit(store, f"maintenance done {args.item}", {"note": args.note})
            print(f"{it['item']}: done, counted again from now")
            return 0
        plan = maintenance.plan(store, machine)
        if args.json:
            print(json.dumps(plan))
            return 0
        if not plan:
            print(f"{machine.name}: no maintenance items (add a maintenance: section to the profile)")
        for p in plan:
            state = {"overdue": "OVERDUE", "due": "due", "ok": "ok"}[p["state"]]
            last = time.strftime("%Y-%m-%d", time.localtime(p["last_done"])) if p["last_done"] else "never"
            lim = ", ".join(f"{x['used']:.4g}/{x['every']:.4g} {x['by']}" for x in p["limits"])
            print(f"{p['item']:<18} {state:<8} {'blocking ' if p['blocking'] else ''}{lim}  (last done {last})")
        return 0
    finally:
        store.close()
