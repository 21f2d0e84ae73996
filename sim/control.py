"""The simulator's control port: JSON lines over TCP on 127.0.0.1.

Requests (one JSON object per line; each gets exactly one JSON line back):

- ``{"op": "status"}`` -> ``{"ok": true, "drive": {...}, "inkjet": {...} | null}``
- ``{"op": "inject", "target": "drive" | "inkjet", "fault": NAME, ...params}`` -> ``{"ok": true, "result": {...}}``
- ``{"op": "unplug", "seconds": T, "new_path": false, "wait": false}`` -> ``{"ok": true, "result": {"old_path",
  ...}}``: pull the inkjet pty's cable for T wall seconds (``helixsim.cable``); with ``wait`` the answer comes
  after the replug and names the new ``path``; the status's ``inkjet_cable`` says where it is now
- ``{"op": "clear"}`` -> undo injected link/encoder faults on both devices
- ``{"op": "reboot", "notice": true}`` -> the inkjet driver board resets: buffer, tile and job lost, a new
  boot id (``{"ok": true, "result": {"boot_id": ..., "previous_boot_id": ..., "reboots": N}}``)
- ``{"op": "reset"}`` -> the whole machine back to its power-on state, for the next test on a shared rig
  (a session-scoped simulator): injected faults cleared on the drive, the RTU line and the inkjet driver;
  the drive switch-on disabled at standstill at its power-up position (``--drive-turns``), default ramps, no
  fault, its link restored (a host's Modbus session stays open); the inkjet driver rebooted without notice
  (job, buffer, tile and sequence lost, a new boot id, a TCP host connection closed: a daemon reconnects and
  says HELLO again) with a fresh record (fired lines, ``lines_fired_twice``, boot sections, ``reboots`` and
  ``tiles_loaded`` 0 again). Kept across it, the counts since the simulator started: the inkjet status's
  ``since_start`` = ``{"tile_uploads": N (TILE_ENDs taken), "tile_uploads_started": N (TILE_BEGINs taken),
  "resets": N, "connections": N}`` and the drive's ``requests`` and ``resets``. Answer: ``{"ok": true,
  "result": {"drive": {"reset": true, "state", "turns", "requests", "resets"}, "inkjet": {"reset": true,
  "boot_id", "since_start": {...}} | null, "rtu": {...} | null}}``. A pty cable pulled with ``unplug`` is not
  plugged back by it (wait for the replug first).
- ``{"op": "shutdown"}`` -> ``{"ok": true}``, then the simulator stops

A bad request gets ``{"ok": false, "error": "..."}`` and never stops the simulator.
"""
from __future__ import annotations

import asyncio
import inspect
import json
import logging
from typing import Any, Callable

log = logging.getLogger("helixsim.control")
MAX_LINE = 64 * 1024


class ControlServer:
    """``ControlServer(drive, inkjet=None, on_shutdown=None)``; ``await serve(host, port) -> port``."""

    def __init__(self, drive, inkjet=None, on_shutdown: Callable[[], Any] | None = None):
        self.drive = drive
        self.inkjet = inkjet
        self.on_shutdown = on_shutdown
        self._server: asyncio.AbstractServer | None = None
        self._conns: set[asyncio.StreamWriter] = set()
        self.port: int | None = None

    async def serve(self, host: str = "127.0.0.1", port: int = 0) -> int:
        if host not in ("127.0.0.1", "localhost"):
            raise ValueError(f"the control port binds loopback only, got host {host!r}")
        self._server = await asyncio.start_server(self._handle, "127.0.0.1", port, limit=MAX_LINE)
        self.port = self._server.sockets[0].getsockname()[1]
        return self.port

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            for w in list(self._conns):
                w.close()
            try:
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
            except asyncio.TimeoutError:
                pass
            self._server = None

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._conns.add(writer)
        try:
            while True:
                try:
                    line = await reader.readline()
                except (asyncio.LimitOverrunError, ValueError):
                    writer.write(b'{"ok": false, "error": "request line longer than 65536 bytes"}\n')
                    await writer.drain()
                    break
                if not line:
                    break
                if not line.strip():
                    continue
                answer, stop = await self.handle_line(line)
                writer.write((json.dumps(answer, default=_jsonable) + "\n").encode())
                await writer.drain()
                if stop and self.on_shutdown is not None:
                    r = self.on_shutdown()
                    if inspect.isawaitable(r):
                        await r
                    break
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            self._conns.discard(writer)
            writer.close()

    async def handle_line(self, line: bytes) -> tuple[dict, bool]:
        try:
            req = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            return {"ok": False, "error": f"not a JSON line: {e}; send e.g. {{\"op\": \"status\"}}"}, False
        if not isinstance(req, dict):
            return {"ok": False, "error": "the request must be a JSON object with an \"op\""}, False
        op = req.pop("op", None)
        try:
            if op == "status":
                return {"ok": True, "drive": self.drive.status(),
                        "rtu": self.rtu.status() if getattr(self, "rtu", None) is not None else None,
                        "inkjet": self.inkjet.status() if self.inkjet is not None else None,
                        "inkjet_cable": self.cable.status() if getattr(self, "cable", None) is not None else None}, False
            if op == "unplug":
                if getattr(self, "cable", None) is None:
                    return {"ok": False, "error": "unplug needs the inkjet driver on a pty (start the simulator with "
                                                  "--inkjet-pty)"}, False
                return {"ok": True, "result": await self.cable.unplug(**req)}, False
            if op == "inject":
                target = req.pop("target", None)
                fault = req.pop("fault", None)
                if not isinstance(fault, str):
                    return {"ok": False, "error": "inject needs \"fault\": a fault name"}, False
                if target == "rtu":
                    if getattr(self, "rtu", None) is None:
                        return {"ok": False, "error": "no RTU line in this simulator (start it with --modbus-rtu-pty)"}, False
                    res = self.rtu.inject(fault, **req)
                elif target == "drive":
                    res = await self.drive.inject_async(fault, **req)
                elif target == "inkjet":
                    if self.inkjet is None:
                        return {"ok": False, "error": "no inkjet driver in this simulator (started without "
                                                      "--inkjet-port/--inkjet-pty or helixsim.inkjet missing)"}, False
                    res = self.inkjet.inject(fault, **req)
                    if inspect.isawaitable(res):
                        res = await res
                else:
                    return {"ok": False, "error": f"inject target must be \"drive\" or \"inkjet\", got {target!r}"}, False
                return {"ok": True, "result": res}, False
            if op == "clear":
                await self.drive.clear()
                if getattr(self, "rtu", None) is not None:
                    self.rtu.clear()
                if self.inkjet is not None and hasattr(self.inkjet, "clear"):
                    r = self.inkjet.clear()
                    if inspect.isawaitable(r):
                        await r
                return {"ok": True}, False
            if op == "reboot":                 # the inkjet driver board resets (PROTOCOL.md 3, Reboot)
                if self.inkjet is None or not hasattr(self.inkjet, "reboot"):
                    return {"ok": False, "error": "no inkjet driver in this simulator to reboot"}, False
                return {"ok": True, "result": self.inkjet.reboot(notice=bool(req.get("notice", True)))}, False
            if op == "reset":                  # power-on state between tests of a shared rig (docstring)
                return {"ok": True, "result": await self.reset()}, False
            if op == "shutdown":
                return {"ok": True}, True
            return {"ok": False, "error": f"unknown op {op!r}; known: status, inject, unplug, clear, reboot, reset, "
                                          f"shutdown"}, False
        except (ValueError, TypeError, KeyError) as e:
            return {"ok": False, "error": f"{op}: {e}"}, False
        except Exception as e:  # the sim must survive any request
            log.exception("control request failed")
            return {"ok": False, "error": f"{op}: internal error {type(e).__name__}: {e}"}, False


    async def reset(self) -> dict:
        """The ``reset`` op: every device of the simulated machine to its power-on state (module docstring)."""
        out = {"drive": await self.drive.reset(), "inkjet": None, "rtu": None}
        rtu = getattr(self, "rtu", None)
        if rtu is not None:
            rtu.clear()
            out["rtu"] = rtu.status()
        if self.inkjet is not None:
            out["inkjet"] = self.inkjet.reset()
        return out


def _jsonable(o):
    try:
        import numpy as np
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:
        pass
    if isinstance(o, (set, tuple)):
        return list(o)
    return str(o)
