"""The chaos suite's fault registry (bench/chaos.py): one entry per fault kind.

``FAULTS[name] = Fault(name, group, moments, apply, words, needs, what)``: ``apply(run, rng) -> dict`` does it
to the running scenario (``run``: a ``chaos.Scenario``: ``run.sim``, ``run.proxy``, ``run.kill_daemon()``, ...)
and returns what was done; ``words``: a stop reason must contain one of them (case-insensitive) to "name the
fault"; ``needs``: ``(target, fault)`` pairs the simulator must know (probed at run time over its control port:
a fault the build lacks is listed as "not available in this build" and never scheduled); ``modes``: the inkjet
transports it works on: ``tcp`` (the driver on TCP behind the harness's frame proxy) and/or ``pty`` (the driver
on a pseudo-terminal behind a stable link path, ``--inkjet-pty --inkjet-link``, no proxy): the proxy's faults
are ``tcp`` only, the serial unplug ``pty`` only, the rest both. A scenario runs in ``pty`` mode when one of its
faults needs it, and the draw never pairs a ``pty``-only fault with a ``tcp``-only one (chaos.draw_schedule).

A fault another engineer adds to the simulator plugs in with one ``fault(...)`` entry below (driver reboot:
``reboot``; serial unplug: ``unplug``, pty only). A ``("op", NAME)`` need is a control op of the simulator
(``{"op": NAME, ...}``, sim/control.py), not an injected fault.
"""
from __future__ import annotations

import os
import resource
import sqlite3
import stat
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

#: when a fault may strike, in the order a print passes them (pause/resume/recovery: the harness makes them)
MOMENTS = ("idle", "tile", "prefill", "ramp", "mid", "pause", "resume", "recovery", "last_rev")
PRINTING = ("tile", "prefill", "ramp", "mid", "pause", "resume", "recovery", "last_rev")


@dataclass
class Fault:
    name: str
    group: str
    moments: tuple
    apply: Callable
    words: tuple
    needs: tuple = ()
    what: str = ""
    modes: tuple = field(default=("tcp", "pty"))     # inkjet transports it works on


FAULTS: dict[str, Fault] = {}


def fault(name, group, moments, words, needs=(), what="", modes=("tcp", "pty")):
    def reg(fn):
        FAULTS[name] = Fault(name, group, tuple(moments), fn, tuple(words), tuple(needs), what, tuple(modes))
        return fn
    return reg


def _later(seconds: float, fn) -> None:
    t = threading.Timer(seconds, fn)
    t.daemon = True
    t.start()


LINK_WORDS = ("inkjet", "driver", "link", "host", "underrun", "lost", "quiet", "desync")
DRIVE_WORDS = ("drive", "modbus", "fault", "quick", "position", "sync", "watchdog", "communication")


# ------------------------------------------------------------------ link (inkjet driver <-> host)
@fault("link_drop", "link", PRINTING, LINK_WORDS, needs=(("inkjet", "drop_link"),),
       what="the driver closes the TCP link (the host reconnects)")
def _link_drop(run, rng):
    return run.sim_inject("inkjet", "drop_link")


@fault("link_corrupt", "link", PRINTING, LINK_WORDS, needs=(("inkjet", "corrupt"),),
       what="a burst of 1..8 damaged bytes, host->driver or driver->host")
def _link_corrupt(run, rng):
    return run.sim_inject("inkjet", "corrupt", direction=rng.choice(("rx", "tx")), bytes=rng.randint(1, 8))


@fault("link_stall", "link", PRINTING, LINK_WORDS, needs=(("inkjet", "stall"),),
       what="the driver stops reading for 0.2..0.6 s (shorter than its host-lost timeout)")
def _link_stall(run, rng):
    return run.sim_inject("inkjet", "stall", duration_s=round(rng.uniform(0.2, 0.6), 2))


@fault("link_frames_drop", "link", PRINTING, LINK_WORDS, modes=("tcp",),
       what="the proxy drops the next 1..6 host frames")
def _frames_drop(run, rng):
    n = rng.randint(1, 6)
    run.proxy.burst("drop", n)
    return {"frames": n}


@fault("link_frames_dup", "link", PRINTING, LINK_WORDS, modes=("tcp",),
       what="the proxy sends the next 1..6 host frames twice")
def _frames_dup(run, rng):
    n = rng.randint(1, 6)
    run.proxy.burst("dup", n)
    return {"frames": n}


@fault("link_frames_reorder", "link", PRINTING, LINK_WORDS, modes=("tcp",),
       what="the proxy swaps each of the next 1..4 host frames with the one after it")
def _frames_reorder(run, rng):
    n = rng.randint(1, 4)
    run.proxy.burst("reorder", n)
    return {"frames": n}


@fault("link_dead", "link", PRINTING, LINK_WORDS, modes=("tcp",),
       what="nothing passes either way for 1.6..2.5 s: longer than the driver's 1 s host-lost timeout")
def _link_dead(run, rng):
    s = round(rng.uniform(1.6, 2.5), 2)
    run.proxy.blackhole(s)
    return {"seconds": s}


# ------------------------------------------------------------------ inkjet driver board (others add these)
@fault("driver_reboot", "inkjet", PRINTING, LINK_WORDS + ("reboot", "boot"), needs=(("op", "reboot"),),
       what="the driver reboots: line buffer and tile lost, a new boot id (sim control op 'reboot' with its reset "
            "notice, issue 12 s12b)")
def _driver_reboot(run, rng):
    return run.sim_op("reboot", notice=True)


@fault("serial_unplug", "inkjet", PRINTING, LINK_WORDS + ("serial", "port", "unplug"),
       needs=(("op", "unplug"),), modes=("pty",),
       what="the serial device is unplugged for 0.5..2 s and plugged back, at the same or a new /dev/pts number "
            "behind the same link path (pty; sim 'unplug', issue 11 s11)")
def _serial_unplug(run, rng):
    return run.sim_op("unplug", seconds=round(rng.uniform(0.5, 2.0), 2), new_path=rng.random() < 0.5)


# ------------------------------------------------------------------ drive
@fault("drive_fault", "drive", ("idle",) + PRINTING, DRIVE_WORDS, needs=(("drive", "drive_fault"),),
       what="the servo drive faults (over current, 0x2310)")
def _drive_fault(run, rng):
    return run.sim_inject("drive", "drive_fault")


@fault("modbus_drop", "drive", ("idle",) + PRINTING, DRIVE_WORDS, needs=(("drive", "drop_link"),),
       what="the drive closes its Modbus TCP link for 0.3..0.8 s (shorter than its 1 s watchdog)")
def _modbus_drop(run, rng):
    return run.sim_inject("drive", "drop_link", mode="close", duration_s=round(rng.uniform(0.3, 0.8), 2))


@fault("watchdog_trip", "drive", PRINTING, DRIVE_WORDS, needs=(("drive", "drop_link"),),
       what="the drive stops answering for 1.5..2.5 s: its 1 s communication watchdog trips")
def _watchdog_trip(run, rng):
    return run.sim_inject("drive", "drop_link", mode="silent", duration_s=round(rng.uniform(1.5, 2.5), 2))


@fault("encoder_glitch", "drive", PRINTING, DRIVE_WORDS, needs=(("drive", "encoder_glitch"),),
       what="the reported position jumps by 2000..8000 counts for 0.2..0.5 s")
def _encoder_glitch(run, rng):
    return run.sim_inject("drive", "encoder_glitch", counts=rng.randint(2000, 8000),
                          duration_s=round(rng.uniform(0.2, 0.5), 2))


# ------------------------------------------------------------------ daemon
@fault("daemon_kill", "daemon", ("idle",) + PRINTING, ("restart", "recover", "journal", "interrupted", "driver"),
       what="SIGKILL of the daemon and its workers (its process group), restarted 1..2 s later")
def _daemon_kill(run, rng):
    return run.kill_daemon(restart_after_s=round(rng.uniform(1.0, 2.0), 2))


@fault("worker_kill", "daemon", ("prefill", "ramp", "mid", "last_rev"),
       ("worker", "pipeline", "process", "revolution", "underrun", "slic"),
       what="SIGKILL of one pipeline worker process")
def _worker_kill(run, rng):
    kids = run.daemon_children()
    if not kids:
        return {"skipped": "no pipeline worker running at that moment"}
    pid = rng.choice(sorted(kids))
    try:
        os.kill(pid, 9)
    except ProcessLookupError:
        return {"skipped": f"worker {pid} already gone"}
    return {"pid": pid}


# ------------------------------------------------------------------ storage
@fault("storage_full", "storage", PRINTING, ("disk", "full", "storage", "database", "journal", "write", "space"),
       what="the data dir is full for 1.5..3 s: the daemon's file-size limit (prlimit RLIMIT_FSIZE) is set to 0, "
            "so every write that grows a file fails with EFBIG/SQLITE_FULL")
def _storage_full(run, rng):
    pid = run.daemon_pid()
    s = round(rng.uniform(1.5, 3.0), 2)
    if pid is None:
        return {"skipped": "no daemon running"}
    _soft, hard = resource.prlimit(pid, resource.RLIMIT_FSIZE)
    resource.prlimit(pid, resource.RLIMIT_FSIZE, (0, hard))

    def undo():
        try:
            resource.prlimit(pid, resource.RLIMIT_FSIZE, (hard, hard))
        except (ProcessLookupError, OSError):
            pass
    _later(s, undo)
    return {"pid": pid, "seconds": s}


@fault("storage_readonly", "storage", PRINTING, ("read-only", "readonly", "permission", "storage", "database",
                                                 "journal", "write"),
       what="the data dir and its files lose their write permission for 1.5..3 s (chmod; an open SQLite "
            "handle keeps writing: new files fail)")
def _storage_readonly(run, rng):
    s = round(rng.uniform(1.5, 3.0), 2)
    paths = [run.data_dir, *sorted(p for p in Path(run.data_dir).rglob("*"))]
    modes = {}
    for p in paths:
        try:
            m = stat.S_IMODE(p.stat().st_mode)
            modes[p] = m
            os.chmod(p, m & ~0o222)
        except OSError:
            pass

    def undo():
        for p, m in modes.items():
            try:
                os.chmod(p, m)
            except OSError:
                pass
    _later(s, undo)
    run.on_cleanup(undo)
    return {"seconds": s, "paths": len(modes)}


@fault("sqlite_locked", "storage", PRINTING, ("database", "locked", "storage", "journal", "busy"),
       what="another process holds the job store in BEGIN EXCLUSIVE for 1..3 s")
def _sqlite_locked(run, rng):
    s = round(rng.uniform(1.0, 3.0), 2)
    got = threading.Event()
    info = {"seconds": s}

    def hold():
        try:
            c = sqlite3.connect(run.db_path, timeout=5.0, isolation_level=None)
            c.execute("BEGIN EXCLUSIVE")
            info["locked_at"] = time.monotonic()
            got.set()
            time.sleep(s)
            c.execute("ROLLBACK")
            c.close()
        except sqlite3.Error as e:
            info["error"] = str(e)
            got.set()
    threading.Thread(target=hold, daemon=True).start()
    got.wait(6)
    return info


# ------------------------------------------------------------------ clock
@fault("clock_step", "clock", ("idle",) + PRINTING, ("clock", "time"),
       what="the daemon's wall clock (time.time, through the harness's sitecustomize hook) steps by +-1 h; "
            "its timing runs on time.monotonic, which a wall-clock step does not move")
def _clock_step(run, rng):
    step = rng.choice((-3600.0, 3600.0, -86400.0))
    return run.step_clock(step)
