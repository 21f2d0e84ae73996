"""The consumables' tables (issue 23): the fired ledger (:mod:`.ledger`), materials (:mod:`.materials`), the
maintenance log (:mod:`.maintenance`) and the nozzle checks (:mod:`.headhealth`).  Created at first use with
``CREATE TABLE IF NOT EXISTS`` on the store's database (no schema version of their own: they only add tables)."""
from __future__ import annotations

import threading
import weakref

SCHEMA = """
CREATE TABLE IF NOT EXISTS ledger_jobs (
    job_id INTEGER PRIMARY KEY,
    machine TEXT,
    first_line INTEGER NOT NULL,
    counted_to INTEGER NOT NULL,
    nozzle_to INTEGER NOT NULL,
    lines INTEGER NOT NULL DEFAULT 0,
    revolutions INTEGER NOT NULL DEFAULT 0,
    drops INTEGER NOT NULL DEFAULT 0,
    binder_pl REAL NOT NULL DEFAULT 0,
    levels TEXT NOT NULL DEFAULT '[]',
    nozzles BLOB,
    updated REAL
);
CREATE TABLE IF NOT EXISTS ledger_parts (
    job_id INTEGER NOT NULL,
    part INTEGER NOT NULL,
    drops INTEGER NOT NULL DEFAULT 0,
    binder_pl REAL NOT NULL DEFAULT 0,
    PRIMARY KEY (job_id, part)
);
CREATE TABLE IF NOT EXISTS ledger_machine (
    machine TEXT PRIMARY KEY,
    lines INTEGER NOT NULL DEFAULT 0,
    revolutions INTEGER NOT NULL DEFAULT 0,
    drops INTEGER NOT NULL DEFAULT 0,
    binder_pl REAL NOT NULL DEFAULT 0,
    travel_mm REAL NOT NULL DEFAULT 0,
    print_s REAL NOT NULL DEFAULT 0,
    nozzles BLOB,
    updated REAL
);

CREATE TABLE IF NOT EXISTS materials (
    kind TEXT PRIMARY KEY,
    lot TEXT,
    unit TEXT NOT NULL,
    loaded REAL NOT NULL DEFAULT 0,
    used REAL NOT NULL DEFAULT 0,
    low REAL,
    updated REAL,
    by TEXT
);
CREATE TABLE IF NOT EXISTS material_loads (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    time REAL NOT NULL,
    kind TEXT NOT NULL,
    lot TEXT,
    action TEXT NOT NULL,
    amount REAL NOT NULL,
    on_hand REAL NOT NULL,
    by TEXT,
    note TEXT
);
CREATE TABLE IF NOT EXISTS material_use (
    job_id INTEGER NOT NULL,
    kind TEXT NOT NULL,
    lot TEXT NOT NULL,
    used REAL NOT NULL DEFAULT 0,
    PRIMARY KEY (job_id, kind, lot)
);
CREATE TABLE IF NOT EXISTS maintenance_log (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    item TEXT NOT NULL,
    time REAL NOT NULL,
    by TEXT,
    note TEXT,
    baseline TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS nozzle_checks (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    time REAL NOT NULL,
    machine TEXT NOT NULL,
    nozzles_out TEXT NOT NULL,
    heads TEXT NOT NULL,
    by TEXT
);
"""

_ensured: "weakref.WeakSet" = weakref.WeakSet()
_lock = threading.Lock()


def ensure(store) -> None:
    """Create the consumables' tables in ``store`` once per store object."""
    if store in _ensured:
        return
    with _lock:
        if store not in _ensured:
            store._db.executescript(SCHEMA)
            _ensured.add(store)
