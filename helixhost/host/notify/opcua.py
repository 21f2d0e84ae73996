"""A read-only OPC UA server after OPC 40540 "OPC UA for Additive Manufacturing" (issue 24), with asyncua
(the optional extra ``helixhost[opcua]``).

The companion NodeSets (DI, Machinery, Machinery Jobs, MachineTool, AdditiveManufacturing) are not
imported: they are not shipped with asyncua, and the Machinery Jobs NodeSet is reported not to load in it
(UA-Nodeset #121). The same browse names are built from the specifications instead, each in its
companion specification's namespace URI, as plain objects and variables (no type definitions of those
specifications): a client that browses by browse name finds what the specification names::

    Objects/Machines (Machinery)/<machine name>
      Identification (DI): Manufacturer, Model, ProductInstanceUri, SerialNumber, SoftwareRevision,
                           AMTechnologyIdentifier (AM) = "BJT"
      MachineryItemState (Machinery): CurrentState (LocalizedText: NotAvailable, OutOfService, NotExecuting,
                           Executing), CurrentStateNumber
      MachineryOperationMode (Machinery): CurrentState (None, Maintenance, Setup, Processing)
      JobManagement (Machinery Jobs)/CurrentJob: JobOrderID, Name, State, Progress,
                           CurrentRun: RunNumber, CurrentLayer (= revolution), TotalLayers, StartTime
      Equipment (MachineTool)/Materials (AM)/Sand, Binder, Activator: Name, Identifier (the lot),
                           RemainingQuantity, EngineeringUnits, ReadyForProduction
      Notification (MachineTool)/ActiveAlarms: the messages of the alarms that are active

Values follow the daemon within ``opcua.update_s`` (0.5 s): a task on the daemon's loop takes a snapshot
(cheap: the engine's status, the current job row and the materials on a worker thread), and the server,
on its own thread with its own event loop (its encoding and cryptography never run on the print loop),
writes what changed. Security: one endpoint, Basic256Sha256 Sign & Encrypt, with the daemon's own
certificate (made on first start in ``<data_dir>/opcua/``, RSA 2048, SHA-256). Users are the API keys:
user name = the key's name, password = the key; anonymous access is off unless ``opcua.allow_anonymous``.
"""
from __future__ import annotations

import asyncio
import logging
import socket
import threading
import time
from pathlib import Path
from urllib.parse import urlparse


log = logging.getLogger("helixhost.opcua")

__all__ = ["OpcUaServer", "NS", "item_state", "snapshot_of"]

NS = {"machinery": "http://opcfoundation.org/UA/Machinery/", "di": "http://opcfoundation.org/UA/DI/",
      "jobs": "http://opcfoundation.org/UA/Machinery/Jobs/", "mt": "http://opcfoundation.org/UA/MachineTool/",
      "am": "http://opcfoundation.org/UA/AdditiveManufacturing/", "helix": "urn:helixhost:printer"}
ITEM_STATES = {"NotAvailable": 0, "OutOfService": 1, "NotExecuting": 2, "Executing": 3}
MATERIALS = ("sand", "binder", "activator")


def item_state(printer_state: str | None, engine_ok: bool) -> tuple[str, str]:
    """(MachineryItemState, MachineryOperationMode) of the printer's state (OPC 40001-1)."""
    s = printer_state or ""
    if not engine_ok or s in ("disconnected", "unavailable", ""):
        return "NotAvailable", "None"
    if s in ("error", "estop"):
        return "OutOfService", "Maintenance"
    if s in ("printing", "starting", "pausing", "resuming"):
        return "Executing", "Processing"
    if s == "paused":
        return "NotExecuting", "Processing"
    return "NotExecuting", "None"


def snapshot_of(engine, store, machine, materials_fn=None) -> dict:
    """What the server shows (a worker thread: it reads the store)."""
    st = (engine.status() if engine is not None else None) or {}
    job = None
    jid = st.get("job_id")
    if jid is not None:
        try:
            job = store.get_job(jid)
        except Exception:
            job = None
    alarms = []
    if st.get("state") in ("error", "estop") and st.get("message"):
        alarms.append(str(st["message"]))
    if (st.get("drive") or {}).get("fault"):
        alarms.append("drive fault")
    info = engine.info() if engine is not None else {"available": False, "error": "no engine"}
    if info.get("error"):
        alarms.append(str(info["error"]))
    mats = {}
    if materials_fn is not None:
        try:
            mats = materials_fn() or {}
        except Exception as e:
            log.debug("materials not read: %s", e)
    L = machine.lines_per_rev
    last = st.get("last_fired")
    return {"state": st.get("state"), "engine_ok": bool(info.get("available")), "job": job,
            "layer": int(last // L) if isinstance(last, int) and last >= 0 else 0,
            "layers_total": int(st.get("revolutions_total") or 0), "progress": float(st.get("progress") or 0.0),
            "alarms": alarms, "materials": mats, "time": time.time()}


class OpcUaServer:
    def __init__(self, settings, store, engine, machine, materials_fn=None):
        self.settings, self.store, self.engine, self.machine = settings, store, engine, machine
        self.cfg = settings.opcua
        self.materials_fn = materials_fn
        self._snap: dict | None = None
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self.error: str | None = None
        self.updates = 0
        self._feeder: asyncio.Task | None = None
        self.dir = Path(settings.data_dir) / "opcua"

    def status(self) -> dict:
        return {"enabled": True, "endpoint": self.cfg.endpoint, "running": self._ready.is_set() and self.error is None,
                "error": self.error, "updates": self.updates, "security": "Basic256Sha256 SignAndEncrypt",
                "anonymous": self.cfg.allow_anonymous}

    # -- the daemon's side ----------------------------------------------------------------------
    async def start(self) -> None:
        import asyncua  # noqa: F401  (ImportError: the extra is not installed; said by the caller)
        self._snap = await asyncio.to_thread(snapshot_of, self.engine, self.store, self.machine, self.materials_fn)
        self._thread = threading.Thread(target=self._run, name="opcua", daemon=True)
        self._thread.start()
        await asyncio.to_thread(self._ready.wait, 60)
        if self.error:
            raise RuntimeError(self.error)
        self._feeder = asyncio.get_running_loop().create_task(self._feed(), name="opcua-feed")
        log.info("OPC UA server at %s (Basic256Sha256, %s)", self.cfg.endpoint,
                 "anonymous allowed" if self.cfg.allow_anonymous else "users: API key name + key")

    async def _feed(self) -> None:
        while True:
            await asyncio.sleep(self.cfg.update_s / 2)
            try:
                self._snap = await asyncio.to_thread(snapshot_of, self.engine, self.store, self.machine,
                                                     self.materials_fn)
            except Exception as e:
                log.debug("OPC UA snapshot failed: %s", e)

    async def close(self) -> None:
        if self._feeder is not None:
            self._feeder.cancel()
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 15)

    # -- the server's thread ----------------------------------------------------------------------
    def _run(self) -> None:
        try:
            asyncio.run(self._serve())
        except Exception as e:
            self.error = f"{type(e).__name__}: {e}"
            log.exception("the OPC UA server stopped")
        finally:
            self._ready.set()

    def _user_manager(self):
        from asyncua.server.user_managers import UserManager
        from asyncua.server.user_managers import User, UserRole
        from ..access import KeyRing, check_secret

        store, anonymous = self.store, self.cfg.allow_anonymous
        ring = KeyRing.__new__(KeyRing)
        ring.store = store

        class KeyUsers(UserManager):
            def get_user(self, iserver, username=None, password=None, certificate=None):
                if username is None:
                    return User(role=UserRole.User) if anonymous else None
                try:
                    secret = password.decode() if isinstance(password, bytes) else str(password or "")
                    row = ring._row_for(secret)
                    if row is None or row["revoked"] is not None or row["name"] != username:
                        return None
                    return User(role=UserRole.User, name=username) if check_secret(secret, row["hash"]) else None
                except Exception:
                    log.debug("OPC UA login of %r failed", username, exc_info=True)
                    return None
        return KeyUsers()

    async def _certificate(self) -> tuple[Path, Path]:
        from asyncua.crypto.cert_gen import setup_self_signed_certificate
        from cryptography.x509.oid import ExtendedKeyUsageOID
        self.dir.mkdir(parents=True, exist_ok=True)
        cert, key = self.dir / "server-cert.der", self.dir / "server-key.pem"
        host = urlparse(self.cfg.endpoint).hostname or "127.0.0.1"
        await setup_self_signed_certificate(key, cert, f"urn:helixhost:{self.machine.name}:{socket.gethostname()}",
                                            host, [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH],
                                            {"countryName": "DE", "organizationName": "helixhost",
                                             "commonName": f"helixhost {self.machine.name}"})
        key.chmod(0o600)
        return cert, key

    async def _serve(self) -> None:
        from asyncua import Server, ua
        from .opcua_model import build_model, write_snapshot
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        server = Server(user_manager=self._user_manager())
        await server.init()
        server.set_endpoint(self.cfg.endpoint)
        server.set_server_name(f"helixhost {self.machine.name}")
        server.set_application_uri(f"urn:helixhost:{self.machine.name}:{socket.gethostname()}")
        server.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt])
        server.set_security_IDs(["Anonymous", "Username"] if self.cfg.allow_anonymous else ["Username"])
        cert, key = await self._certificate()
        await server.load_certificate(str(cert))
        await server.load_private_key(str(key))
        model = await build_model(server, self.machine, NS)
        async with server:
            self._ready.set()
            last = None
            while not self._stop.is_set():
                snap = self._snap
                if snap is not None and snap is not last:
                    await write_snapshot(model, snap, item_state)
                    self.updates += 1
                    last = snap
                try:
                    await asyncio.wait_for(self._stop.wait(), self.cfg.update_s / 2)
                except asyncio.TimeoutError:
                    pass
