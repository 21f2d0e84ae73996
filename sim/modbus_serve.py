"""The simulated drive's transport: a real pymodbus 3.16 server (Modbus TCP on 127.0.0.1, or RTU on the drive
end of a :class:`helixsim.rtu.RtuPtyLine`) whose ``SimDevice(action=...)`` runs for every request, apart from the
CiA 402 device behind it (:mod:`helixsim.drive`).

The action refreshes the registers from the device before a read and feeds a write into its state machine
(each register the request touches, decoded from the registers as they will be); a register the map does not
have, or a write to a read-only one, is ILLEGAL_ADDRESS. The link faults live here: ``drop_link`` closes the
server (``close``) or leaves every request unanswered (``silent``: it waits until the link is back, then
GATEWAY_NO_RESPONSE) until it is restored.

:class:`ModbusServeMixin` runs on :class:`helixsim.drive.DriveSim` (its ``map``, ``_regs_by_addr``,
``_update``, ``_refresh``, ``_write``, ``_watchdog``, ``_event``).
"""
from __future__ import annotations

import asyncio
import time

READ_CODES = (3, 4)


class ModbusServeMixin:
    """The Modbus server of :class:`helixsim.drive.DriveSim` (see the module docstring)."""

    async def _action(self, function_code, start_address, address, count, registers, set_values):
        """pymodbus SimDevice action: runs for every request before the registers are read or written."""
        from pymodbus.constants import ExcCodes
        if not self.link_up:
            # "silent": the drive hears nothing and answers nothing until the link is back
            if self._silence_over is not None:
                await self._silence_over.wait()
            return ExcCodes.GATEWAY_NO_RESPONSE
        self.requests += 1
        self.last_request_wall = time.monotonic()
        now = self._update()
        table = "input" if function_code == 4 else "holding"
        for a in range(address, address + count):
            r = self._regs_by_addr.get(a)
            if r is None or r.table != table:
                return ExcCodes.ILLEGAL_ADDRESS
        if set_values is None or function_code in READ_CODES:
            self._refresh(start_address, registers, now)
            return None
        # a write: decode every register the request touches from the registers as they will be
        new = list(registers)
        o = address - start_address
        new[o:o + len(set_values)] = [int(v) for v in set_values]
        touched = []
        for r in self.map.registers.values():
            if r.table == "holding" and r.address < address + count and r.address + r.words > address:
                if r.access != "rw":
                    return ExcCodes.ILLEGAL_ADDRESS
                touched.append(r)
        for r in sorted(touched, key=lambda r: r.address):
            ro = r.address - start_address
            raw = self.map.decode(r, new[ro:ro + r.words])
            exc = self._write(r.name, raw, now)
            if exc is not None:
                return exc
        return None

    def _device(self):
        from pymodbus.simulator import DataType, SimData, SimDevice
        blocks = []
        for r in sorted(self.map.registers.values(), key=lambda r: r.address):
            blocks.append(SimData(address=r.address, count=r.words, values=0, datatype=DataType.REGISTERS,
                                  readonly=(r.access == "r")))
        return SimDevice(id=self.device_id, simdata=blocks, action=self._action)

    async def _listen(self) -> None:
        from pymodbus.server import ModbusTcpServer
        if getattr(self, "_rtu", None) is not None:
            await self._listen_rtu()
            return
        self._server = ModbusTcpServer(self._device(), address=(self.host, self.port))
        await self._server.serve_forever(background=True)
        if self.port == 0:
            self.port = self._server.transport.sockets[0].getsockname()[1]

    async def serve(self, host: str = "127.0.0.1", port: int = 0) -> int:
        """Start serving Modbus TCP on host:port (0 = any free port); returns the port."""
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError(f"the simulated drive binds loopback only, got host {host!r}")
        self.host, self.port = "127.0.0.1" if host == "localhost" else host, int(port)
        await self._listen()
        self.last_request_wall = time.monotonic()
        self._tasks.append(asyncio.create_task(self._watchdog(), name="drive-sim-watchdog"))
        return self.port

    async def _listen_rtu(self) -> None:
        from pymodbus import FramerType
        from pymodbus.server import ModbusSerialServer
        path, baudrate = self._rtu
        self._server = ModbusSerialServer(self._device(), framer=FramerType.RTU, port=path, baudrate=baudrate,
                                          timeout=1.0, reconnect_delay=0.1)
        await self._server.serve_forever(background=True)

    async def serve_rtu(self, path: str, baudrate: int = 115200) -> None:
        """Serve Modbus RTU on the serial device ``path`` (the drive end of a :class:`helixsim.rtu.RtuPtyLine`)."""
        self._rtu = (path, int(baudrate))
        self.port = None
        await self._listen()
        self.last_request_wall = time.monotonic()
        self._tasks.append(asyncio.create_task(self._watchdog(), name="drive-sim-watchdog"))

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            try:
                await t
            except (asyncio.CancelledError, Exception):
                pass
        self._tasks.clear()
        if self._silence_over is not None:
            self._silence_over.set()
        if self._server is not None:
            await self._server.shutdown()
            self._server = None

    async def _drop_link(self, duration_s: float | None, mode: str) -> None:
        self.link_up = False
        self._silence_over = asyncio.Event()
        self.link_restore_at = None if duration_s is None else time.monotonic() + duration_s
        if mode == "close" and self._server is not None:
            srv, self._server = self._server, None
            await srv.shutdown()
        self._event("drop_link", f"link dropped ({mode}) for {duration_s if duration_s is not None else 'ever'} s")

    async def _restore_link(self) -> None:
        self.link_restore_at = None
        if self._server is None:
            for _ in range(50):
                try:
                    await self._listen()
                    break
                except (OSError, RuntimeError):
                    await asyncio.sleep(0.05)
        self.link_up = True
        if self._silence_over is not None:
            self._silence_over.set()
        self.last_request_wall = time.monotonic()
        self._event("restore_link", "link restored")
