"""``helixhost record JOB --out DIR`` and ``helixhost record verify-marks JOB`` (issue 22).

``record JOB``: write the job's build record (``record.json`` + ``record.pdf``, helixhost.host.record) into
``--out`` (default ``data_dir/records/job_<JOB>``) from the daemon's store (``--config`` / ``--data-dir``);
their sha256 go into the audit trail.  The same final job's record written again is byte-identical.

``record verify-marks JOB``: read each marked part's serial back from what the driver fired and decode it
(libdmtx): from a driver record folder (``--printed DIR``: ``rev_NNNNN.png`` as ``helixsim --record`` writes
them) or, by default, from the host's sliced pictures (``print.record_dir/sliced``) cut at the last line the
driver confirmed fired.  Exit 0 when every mark reads back as its serial, 1 otherwise.
"""
from __future__ import annotations

import json
import sys


def register(sub) -> None:
    p = sub.add_parser("record", help="the build record of a job (record.json + record.pdf); verify-marks",
                       description="Write a job's build record, or (verify-marks JOB) read its parts' marks back "
                                   "from what the driver fired.")
    p.add_argument("what", nargs="+", metavar="JOB | verify-marks JOB",
                   help="a job id (write its record), or verify-marks and a job id")
    p.add_argument("--out", metavar="DIR", help="where record.json and record.pdf go (default data_dir/records/job_N)")
    p.add_argument("--printed", metavar="DIR", help="verify-marks: a driver record folder (its printed/ or the "
                                                    "rev_NNNNN.png themselves)")
    p.add_argument("--config", metavar="FILE", help="daemon settings file (default: the shipped one)")
    p.add_argument("--data-dir", metavar="DIR", help="daemon data folder (overrides server.data_dir)")
    p.add_argument("--json", action="store_true", help="print the answer as JSON")
    p.set_defaults(func=run)


def _job_id(raw: str) -> int:
    if not raw.isdigit() or int(raw) < 1:
        raise SystemExit(f"helixhost record: {raw!r} is not a job number (helixhost job list shows them)")
    return int(raw)


def run(args) -> int:
    from ..geometry.machine import Machine
    from ..host.settings import Settings
    from ..host.store import JobStore, NotFound
    w = list(args.what)
    verify = w[0] == "verify-marks"
    if verify:
        w = w[1:]
    if len(w) != 1:
        print("helixhost record: give one job: helixhost record JOB [--out DIR] | helixhost record verify-marks JOB",
              file=sys.stderr)
        return 2
    jid = _job_id(w[0])
    settings = Settings.load(args.config, overrides={"data_dir": args.data_dir})
    db = settings.data_dir / "helixhost.db"
    if not db.exists():
        print(f"helixhost record: no daemon database at {db} (give --data-dir or --config)", file=sys.stderr)
        return 1
    machine = Machine.load(settings.machine.profile)
    store = JobStore(db)
    try:
        try:
            store.get_job(jid)
        except NotFound as e:
            print(f"helixhost record: {e}", file=sys.stderr)
            return 1
        return _verify(args, store, jid, machine, settings) if verify else _write(args, store, jid, machine, settings)
    finally:
        store.close()


def _write(args, store, jid, machine, settings) -> int:
    from pathlib import Path

    from ..host import record
    out = Path(args.out) if args.out else settings.data_dir / "records" / f"job_{jid}"
    res = record.write(store, jid, machine, out, settings.print.serial_pattern,
                       settings.data_dir / "records" / "cache", who="cli")
    ans = {"json": str(res["json"]), "pdf": str(res["pdf"]), "sha256": res["sha256"],
           "reproducible": res["reproducible"]}
    if args.json:
        print(json.dumps(ans))
        return 0
    print(f"wrote {res['json']}\n      {res['pdf']}")
    for k, v in res["sha256"].items():
        print(f"sha256 {k}: {v} (in the audit trail)")
    if not res["reproducible"]:
        print(f"note: {res['record']['reproducible_why']}")
    return 0


def _verify(args, store, jid, machine, settings) -> int:
    from pathlib import Path

    from ..geometry import marks
    from ..host.record import model_path
    from ..host.record.verify import printed_source, verify_marks
    marks.encoder(), marks.reader()      # MissingExtra (helixhost[record]) before any work
    job = store.get_job(jid)
    ser = store.serials_get(jid)
    if ser is None or not any(p.get("mark") for p in ser["parts"]):
        print(f"helixhost record: job {jid} has no marked parts" + ("" if ser else " (no serials yet: not printed)"),
              file=sys.stderr)
        return 1
    L, N = machine.lines_per_rev, machine.num_nozzles
    if args.printed:
        d = Path(args.printed)
        d = d / "printed" if (d / "printed").is_dir() else d
        src, what = printed_source(d, L, N), f"the driver's record {d}"
    else:
        rd = settings.print.record_dir
        if rd is None or not (Path(rd) / "sliced").is_dir():
            print("helixhost record: no record of what was fired: give --printed DIR (a driver record) or set "
                  "print.record_dir so the host keeps its sliced pictures", file=sys.stderr)
            return 1
        last = job.get("last_line")
        src, what = printed_source(Path(rd) / "sliced", L, N, last), \
            f"the host's sliced pictures {Path(rd) / 'sliced'} up to the driver's last confirmed line {last}"
    rows = verify_marks(job, ser, machine, model_path(store, job), src)
    if args.json:
        print(json.dumps({"job": jid, "source": what, "marks": rows}))
    else:
        print(f"job {jid}: marks read back from {what} (decoder: libdmtx)")
        for r in rows:
            ex = f" (excluded from line {r['excluded_from_line']})" if r.get("excluded_from_line") is not None else ""
            print(f"  part {r['part']:>3}  {r['serial']:<32} {'OK  ' if r['ok'] else 'FAIL'} {r['message']}{ex}")
    return 0 if rows and all(r["ok"] for r in rows) else 1
