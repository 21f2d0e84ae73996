"""``helixhost box [status|open|emptied|exchanged] [--note TEXT]``: the build box interlock (issue 24).

After a job has printed, the box is full and the next job waits: ``open`` switches the drive off (no torque)
before anyone reaches in, ``emptied`` or ``exchanged`` confirms the box is ready for the next build (the
daemon keeps who and when, and the audit trail has the request).
"""
from __future__ import annotations

import time


def register(sub) -> None:
    from .job import register_client_options
    p = sub.add_parser("box", help="the build box: its state; open it safely; confirm it emptied or exchanged",
                       description="The build-box interlock of the running daemon.")
    p.add_argument("action", nargs="?", default="status", choices=("status", "open", "emptied", "exchanged"))
    p.add_argument("--note", help="a note kept with the confirmation (e.g. the cake's bin)")
    register_client_options(p)
    p.set_defaults(func=run)


def _when(t) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t)) if t else "-"


def run(args) -> int:
    from .job import ApiFailure, _client
    try:
        c = _client(args)
        if args.action == "status":
            st = c.get("/api/printer/build_box")
        else:
            st = c.post("/api/printer/build_box", {"action": args.action, **({"note": args.note} if args.note else {})})
    except ApiFailure as e:
        print(e.line())
        return 1
    j, last = st.get("job"), st.get("last")
    line = f"build box: {st['state']}"
    if st["state"] == "full" and j:
        line += f" (job {j['id']} {j['name']} printed into it, finished {_when(j.get('finished'))})"
    print(line)
    if last:
        print(f"last confirmed {last['action']} at {_when(last['time'])} by {last.get('who') or 'unknown'}"
              + (f": {last['note']}" if last.get("note") else ""))
    if st["state"] == "full":
        print("the next job waits: empty or exchange the box, then 'helixhost box emptied'")
    return 0
