"""The RS-485 line under a Modbus RTU drive: what a status poll costs on it, and a quiet line after a timeout.

*Stale replies.* RTU frames carry no transaction id: the host takes the first well-formed reply from its
device id as the answer to the request in flight. A drive that answers after the host's response timeout
(busy, a slow gateway) answers a request the host gave up on, and a host that has sent its next request by
then takes that stale reply for the new one (a wrong position, a wrong statusword, and every later answer
one behind). The Modbus serial line guide leaves it to the master; libmodbus does what :func:`settle` does:
after a timeout (and after reopening the port) wait one response timeout with nothing in flight, so a late
reply arrives while nobody waits for it (pymodbus then ignores it), then flush the serial input.

*Poll rate.* One status poll is one request/reply per register block (:meth:`DriveMap.blocks`): a read
request is 8 bytes (device id, function, address, count, CRC), its reply 5 + 2 x count bytes; each frame is
preceded by 3.5 characters of silence (t3.5, 1.750 ms above 19200 baud), and the drive needs some turnaround
before it answers. :func:`poll_budget` adds that up; :func:`fit_poll_hz` says whether the configured poll
rate fits the line and what rate does (``DriveClient.connect`` warns and clamps with the reason).

*Retries.* :class:`RtuLineMixin` is the request path of :class:`helixhost.motion.drive.DriveClient`: every
request waits for a settle in progress; on ``rtu://`` a command or read without a good answer marks the line
for a settle and is sent again up to ``rtu_retries`` times (the status poll passes 0: the next poll is its
retry), counted in ``status()["rtu_retries"]`` and ``status()["rtu_settles"]``.
"""
from __future__ import annotations

import asyncio
import logging

from .errors import DriveCommError

log = logging.getLogger("helixhost.motion")

READ_REQUEST_BYTES = 8            # id, function, start (2), count (2), CRC (2)
READ_REPLY_OVERHEAD = 5           # id, function, byte count, CRC (2)
TURNAROUND_S = 0.001              # the drive's answer latency assumed per transaction (a typical servo: <1 ms)
HEADROOM = 0.8                    # use at most this share of the line for status polls: commands need room, and
                                  # the poll loop's own jitter (bench/bench_rtu.py reached 42.5 Hz asking 50 of 59.5)


def char_time_s(baudrate: int, bytesize: int = 8, parity: str = "N", stopbits: int = 1) -> float:
    """Seconds one character takes on the line: start bit, data bits, parity bit (if any), stop bits."""
    return (1 + int(bytesize) + (0 if str(parity).upper() == "N" else 1) + int(stopbits)) / float(baudrate)


def t35_s(baudrate: int, bytesize: int = 8, parity: str = "N", stopbits: int = 1) -> float:
    """Inter-frame silence (Modbus over serial line 2.5.1.1): 3.5 characters, fixed at 1.750 ms above 19200."""
    return 0.00175 if baudrate > 19200 else 3.5 * char_time_s(baudrate, bytesize, parity, stopbits)


def poll_budget(blocks, baudrate: int, bytesize: int = 8, parity: str = "N", stopbits: int = 1,
                turnaround_s: float = TURNAROUND_S) -> dict:
    """Line time of one status poll reading ``blocks`` ([(table, address, count, regs)]): seconds and parts."""
    c = char_time_s(baudrate, bytesize, parity, stopbits)
    gap = t35_s(baudrate, bytesize, parity, stopbits)
    chars = sum(READ_REQUEST_BYTES + READ_REPLY_OVERHEAD + 2 * int(b[2]) for b in blocks)
    n = len(blocks)
    total = chars * c + 2 * n * gap + n * turnaround_s
    return {"seconds": total, "requests": n, "chars": chars, "char_s": c, "t35_s": gap,
            "max_hz": 1.0 / total if total > 0 else float("inf")}


def fit_poll_hz(poll_hz: float, blocks, opts: dict, url: str = "") -> tuple[float, dict, str | None]:
    """(poll rate to use, budget, warning or None): ``poll_hz`` when it fits ``HEADROOM`` of the line at the
    baud rate in ``opts`` (``parse_url``'s rtu options), else the rate that does, with the reason."""
    b = poll_budget(blocks, int(opts.get("baudrate", 19200)), int(opts.get("bytesize", 8)),
                    str(opts.get("parity", "N")), int(opts.get("stopbits", 1)))
    fits = HEADROOM * b["max_hz"]
    b["fits_hz"] = fits
    if not poll_hz or poll_hz <= fits:
        return poll_hz, b, None          # fits; 0 = as fast as the line answers, asked for (benchmarks)
    msg = (f"drive {url}: the status poll ({b['requests']} request(s), {b['chars']} characters, "
           f"{b['seconds'] * 1e3:.1f} ms a poll at {int(opts.get('baudrate', 19200))} baud with 3.5-character "
           f"gaps) fits {b['max_hz']:.1f} polls/s on this line; configured {poll_hz:g} Hz: polling at {fits:.1f} Hz "
           f"({HEADROOM:.0%} of the line). Raise the drive's baud rate, or put statusword, position and velocity "
           f"in adjacent registers (one read), or lower drive.poll_hz")
    return fits, b, msg


async def settle(client, quiet_s: float) -> bool:
    """After a timeout or a reopen: ``quiet_s`` with nothing in flight (a late reply arrives unasked and is
    dropped), then the serial input flushed. True when a serial port was flushed."""
    await asyncio.sleep(quiet_s)
    ser = getattr(getattr(getattr(client, "ctx", None), "transport", None), "sync_serial", None)
    if ser is None:
        return False
    try:
        ser.reset_input_buffer()
    except Exception as e:          # the port failed meanwhile: the next request says so
        log.debug("rtu: flushing the input failed: %s", e)
        return False
    return True


class RtuLineMixin:
    """The request path over the line (see the module docstring); on Modbus TCP just the timeout."""

    def _rtu_note(self) -> str:
        """The RTU line's counts for a message about the drive's silence ('' on TCP)."""
        if self.kind != "rtu":
            return ""
        return (f"; RTU line: {self.failed_polls} failed polls, {self.rtu_retries} commands retried, "
                f"{self.rtu_settles} settles since connect")

    async def _exchange(self, make, what: str, retries: int | None = None, check=None, wrong=None):
        """One request (``make()`` -> its coroutine), settled first on rtu; on rtu a request without a good
        answer is sent again up to ``retries`` times (default ``rtu_retries``; the status poll passes 0: the
        next poll is its retry), each counted in ``status()["rtu_retries"]``. ``check(reply)`` false means the
        reply answers another request (``wrong(reply)`` says how): on rtu the line settles and the request
        goes again, as after no answer."""
        from pymodbus.exceptions import ModbusException
        n = (self.rtu_retry_limit if retries is None else int(retries)) if self.kind == "rtu" else 0
        for attempt in range(n + 1):
            await self._rtu_settle()
            try:
                rr = await asyncio.wait_for(make(), timeout=self.timeout_s + 0.5)
            except (ModbusException, asyncio.TimeoutError, OSError, AttributeError) as e:
                problem = f"no answer {what}", f"{type(e).__name__}: {e}"
            else:
                if check is None or check(rr):
                    return rr
                problem = f"a wrong answer {what}", wrong(rr) if wrong else repr(rr)
            self._rtu_dirty = self.kind == "rtu"
            if attempt < n and self._client is not None:
                self.rtu_retries += 1
                continue
            how = (f" ({attempt + 1} attempt{'s' if attempt else ''}; on RTU: no reply, a reply with a bad "
                   f"CRC that was dropped, or a late reply to an earlier request)") if self.kind == "rtu" else ""
            raise DriveCommError(f"drive {self.url}: {problem[0]}{how}: {problem[1]}")

    async def _rtu_settle(self) -> None:
        """rtu, after a failed request or a reopen: let a late reply come unasked, flush (:func:`rtuline.settle`)."""
        t = self._settle_task
        if (t is None or t.done()) and self._rtu_dirty and self._client is not None:
            self._rtu_dirty = False
            self.rtu_settles += 1
            t = self._settle_task = asyncio.ensure_future(settle(self._client, self.rtu_settle_s))
        if t is not None and not t.done():
            await asyncio.shield(t)      # every request waits for it: none may go out while the line settles
