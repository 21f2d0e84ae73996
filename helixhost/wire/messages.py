"""Messages of the inkjet-driver wire protocol (spec: ``firmware_protocol/PROTOCOL.md``): the protocol's
constants, driver states, fault bits and error codes, and one frozen dataclass per message (``messages.yaml``).

Framing is in :mod:`.frames`; the line codecs in :mod:`.codec1` and :mod:`.codec2`; the drop tile in :mod:`.tile`.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import ClassVar

SYNC = b"\xA5\x5A"
HEADER_LEN = 12
TRAILER_LEN = 4
OVERHEAD = HEADER_LEN + TRAILER_LEN
MAX_PAYLOAD = 16384            # hard limit of the spec; a driver may announce less in HelloReply
DEFAULT_PAYLOAD = 4096         # default payload budget of a line block
FLAG_SEQUENCED = 0x01
VERSION = (1, 2)               # 1.1: tile upload + codec 2 (TILE); a 1.0 peer keeps working with codec 1
                               # 1.2: the idle STATUS period (PROTOCOL.md 3): no byte layout changes
NO_LINE = -(2 ** 31)           # "no line" in i32 line fields
CODEC_DRLE = 1                 # codec 1: packed drop levels, delta/literal skip-copy runs (every 1.x driver)
CODEC_TILE = 2                 # codec 2 (protocol 1.1): coverage runs; levels = driver's tile row (A mod P)
BLOCK_HEADER_LEN = 12
BLOCK_MAX_LINES = 2048         # default cap of lines per block (credit granularity)

_HDR = struct.Struct("<2sBBHHHH")
_CRC = struct.Struct("<I")


class ProtocolError(ValueError):
    """A message or a line block cannot be encoded or decoded; the message says what and where."""


# --------------------------------------------------------------------------------------------
# driver states, fault bits, error codes
# --------------------------------------------------------------------------------------------
class State:
    IDLE = 0        # no job configured
    ACTIVE = 1      # job configured: fires buffered lines as the encoder crosses them
    STOPPED = 2     # stop_at line fired: fires nothing more until CONFIGURE
    DONE = 3        # last line of the job fired
    UNDERRUN = 4    # the encoder reached the next job line before it was buffered: fires nothing until CONFIGURE
    HOST_LOST = 5   # no frame from the host for host_timeout: fires nothing until CONFIGURE
    ABORTED = 6     # ABORT received: buffer flushed, fires nothing until CONFIGURE
    NAMES = {0: "IDLE", 1: "ACTIVE", 2: "STOPPED", 3: "DONE", 4: "UNDERRUN", 5: "HOST_LOST", 6: "ABORTED"}


# (1.2, PROTOCOL.md 3 "Idle STATUS period") a driver whose last HELLO said 1.2 or later sends its periodic STATUS
# every IDLE_STATUS_S instead of 50 ms while its state is one of IDLE_STATUS_STATES (no job that can fire or resume);
# the host then heartbeats at the same period and calls the driver lost after IDLE_LOST_S without a frame
IDLE_STATUS_S = 0.5
IDLE_STATUS_STATES = (State.IDLE, State.DONE, State.ABORTED)
IDLE_LOST_S = 2.0


class Fault:
    UNDERRUN = 0x0001       # latched: a line was due and not buffered
    HOST_LOST = 0x0002      # latched: host heartbeat timeout
    OVERRUN = 0x0004        # latched: host sent beyond its credit (block dropped)
    BAD_DATA = 0x0008       # latched: a line block was rejected (see Error)
    HEAD = 0x0010           # head hardware fault (reserved for real boards)
    NAMES = {0x0001: "UNDERRUN", 0x0002: "HOST_LOST", 0x0004: "OVERRUN", 0x0008: "BAD_DATA", 0x0010: "HEAD"}

    @classmethod
    def names(cls, bits: int) -> list[str]:
        return [n for b, n in cls.NAMES.items() if bits & b]


class ErrorCode:
    BAD_MESSAGE = 1     # unknown type, wrong payload length, wrong flags
    BAD_CONFIG = 2      # CONFIGURE values unsupported (nozzles, bpp, line range)
    BAD_BLOCK = 3       # line block does not decode, or its nozzles/bpp differ from the job
    OUT_OF_RANGE = 4    # block beyond last_line, or leaves a gap after the buffered lines
    NO_JOB = 5          # LINES / STOP_AT with no job configured (or the job was aborted)
    OVERRUN = 6         # block does not fit the free buffer (host ignored the credits)
    VERSION = 7         # protocol major version not supported
    BAD_TILE = 8        # (1.1) tile upload refused: shape, size, order, CRC, or the tile is in use
    NAMES = {1: "BAD_MESSAGE", 2: "BAD_CONFIG", 3: "BAD_BLOCK", 4: "OUT_OF_RANGE", 5: "NO_JOB",
             6: "OVERRUN", 7: "VERSION", 8: "BAD_TILE"}


# --------------------------------------------------------------------------------------------
# messages
# --------------------------------------------------------------------------------------------
_REGISTRY: dict[int, type] = {}


def _message(cls):
    _REGISTRY[cls.TYPE] = cls
    return cls


@dataclass(frozen=True)
class Message:
    TYPE: ClassVar[int] = -1
    SEQUENCED: ClassVar[bool] = False
    FMT: ClassVar[struct.Struct] = struct.Struct("<")
    FIELDS: ClassVar[tuple] = ()
    TEXT: ClassVar[str | None] = None        # name of a trailing variable-length field, if any

    def _pack(self) -> bytes:
        head = self.FMT.pack(*(getattr(self, f) for f in self.FIELDS))
        if self.TEXT is None:
            return head
        tail = getattr(self, self.TEXT)
        if isinstance(tail, str):
            tail = tail.encode("utf-8", "replace")
        return head + bytes(tail)

    @classmethod
    def _unpack(cls, payload: bytes, seq: int, ack: int):
        n = cls.FMT.size
        if cls.TEXT is None and len(payload) != n:
            raise ProtocolError(f"{cls.__name__}: payload is {len(payload)} bytes, must be {n}")
        if len(payload) < n:
            raise ProtocolError(f"{cls.__name__}: payload is {len(payload)} bytes, must be at least {n}")
        vals = dict(zip(cls.FIELDS, cls.FMT.unpack_from(payload, 0)))
        if cls.TYPE < 0x80 and vals.get("reserved"):     # PROTOCOL.md 4: the driver refuses non-zero reserved
            raise ProtocolError(f"{cls.__name__}: reserved field is {vals['reserved']:#x}, must be 0")
        if cls.TEXT is not None:
            tail = bytes(payload[n:])
            vals[cls.TEXT] = tail.decode("utf-8", "replace") if cls._text_is_str() else tail
        return cls(**vals, seq=seq, ack=ack)

    @classmethod
    def _text_is_str(cls) -> bool:
        return True


@_message
@dataclass(frozen=True)
class Hello(Message):
    """host -> driver, unsequenced: start (or restart) a session; the driver answers HelloReply."""
    TYPE: ClassVar[int] = 0x01
    FMT: ClassVar[struct.Struct] = struct.Struct("<BBHI")
    FIELDS: ClassVar[tuple] = ("version_major", "version_minor", "max_payload", "nonce")
    version_major: int = VERSION[0]
    version_minor: int = VERSION[1]
    max_payload: int = MAX_PAYLOAD
    nonce: int = 0
    seq: int = 0
    ack: int = 0


@_message
@dataclass(frozen=True)
class Configure(Message):
    """host -> driver, sequenced: set up a job; flushes the line buffer, clears faults, stop_line = last_line."""
    TYPE: ClassVar[int] = 0x02
    SEQUENCED: ClassVar[bool] = True
    FMT: ClassVar[struct.Struct] = struct.Struct("<IiiIHBB")
    FIELDS: ClassVar[tuple] = ("job_id", "first_line", "last_line", "lines_per_rev", "nozzles",
                               "bits_per_pixel", "reserved")
    job_id: int = 0
    first_line: int = 0
    last_line: int = 0
    lines_per_rev: int = 0
    nozzles: int = 0
    bits_per_pixel: int = 2
    reserved: int = 0
    codec: int = CODEC_DRLE
    tile_id: int = 0
    seq: int = 0
    ack: int = 0

    #: protocol 1.1 extension (payload bytes 20..27): u8 codec, 3 bytes zero, u32 tile_id. Sent only when
    #: codec != 1 or tile_id != 0, so a codec-1 Configure is byte-identical to 1.0 (and a 1.0 driver, which
    #: takes exactly 20 bytes, refuses an extended one with ERROR BAD_MESSAGE instead of misreading it).
    EXT_FMT: ClassVar[struct.Struct] = struct.Struct("<BxxxI")
    EXT_FIELDS: ClassVar[tuple] = ("codec", "tile_id")

    @property
    def extended(self) -> bool:
        return self.codec != CODEC_DRLE or self.tile_id != 0

    def _pack(self) -> bytes:
        head = super()._pack()
        if not self.extended:
            return head
        return head + self.EXT_FMT.pack(self.codec, self.tile_id)

    @classmethod
    def _unpack(cls, payload: bytes, seq: int, ack: int):
        n, e = cls.FMT.size, cls.EXT_FMT.size
        if len(payload) not in (n, n + e):
            raise ProtocolError(f"Configure: payload is {len(payload)} bytes, must be {n} (1.0) or {n + e} (1.1)")
        vals = dict(zip(cls.FIELDS, cls.FMT.unpack_from(payload, 0)))
        if vals["reserved"]:                              # PROTOCOL.md 4: reserved byte 19 must be zero
            raise ProtocolError(f"Configure: reserved byte 19 is {vals['reserved']:#x}, must be 0")
        if len(payload) == n + e:
            if any(payload[n + 1:n + 4]):
                raise ProtocolError("Configure: extension bytes 21..23 must be zero")
            vals.update(zip(cls.EXT_FIELDS, cls.EXT_FMT.unpack_from(payload, n)))
            if vals["codec"] == CODEC_DRLE and vals["tile_id"] == 0:
                raise ProtocolError("Configure: the 1.1 extension with codec 1 and no tile must be sent as the "
                                    "20-byte 1.0 form")
        return cls(**vals, seq=seq, ack=ack)


@_message
@dataclass(frozen=True)
class LineBlock(Message):
    """host -> driver, sequenced: ``count`` consecutive absolute lines from ``first_line``, compressed.

    ``data`` is the code stream (PROTOCOL.md "Line codec"); it is self-contained (its first line is coded
    against an empty line), so a block can be decoded and a job resumed at any block boundary.
    ``payload`` (block header + data) is what a credit of ``len(payload)`` bytes pays for.
    """
    TYPE: ClassVar[int] = 0x03
    SEQUENCED: ClassVar[bool] = True
    FMT: ClassVar[struct.Struct] = struct.Struct("<iHHBBH")
    FIELDS: ClassVar[tuple] = ("first_line", "count", "nozzles", "bits_per_pixel", "codec", "reserved")
    TEXT: ClassVar[str | None] = "data"
    first_line: int = 0
    count: int = 0
    nozzles: int = 0
    bits_per_pixel: int = 2
    codec: int = CODEC_DRLE
    reserved: int = 0
    data: bytes = b""
    seq: int = 0
    ack: int = 0

    @classmethod
    def _text_is_str(cls) -> bool:
        return False

    @property
    def last_line(self) -> int:
        return self.first_line + self.count - 1

    @property
    def payload(self) -> bytes:
        return self._pack()

    @property
    def nbytes(self) -> int:
        """Credit cost in bytes: the LINES payload length (block header + code stream)."""
        return BLOCK_HEADER_LEN + len(self.data)


@_message
@dataclass(frozen=True)
class StopAt(Message):
    """host -> driver, sequenced: fire up to and including ``line``, then nothing (pause)."""
    TYPE: ClassVar[int] = 0x04
    SEQUENCED: ClassVar[bool] = True
    FMT: ClassVar[struct.Struct] = struct.Struct("<i")
    FIELDS: ClassVar[tuple] = ("line",)
    line: int = 0
    seq: int = 0
    ack: int = 0


@_message
@dataclass(frozen=True)
class Abort(Message):
    """host -> driver, unsequenced (acted on at once): stop firing, flush; discard every sequenced
    frame with seq before ``through_seq`` (sent before the abort). ``job_id`` 0 = whatever job."""
    TYPE: ClassVar[int] = 0x05
    FMT: ClassVar[struct.Struct] = struct.Struct("<IHH")
    FIELDS: ClassVar[tuple] = ("job_id", "through_seq", "reserved")
    job_id: int = 0
    through_seq: int = 0
    reserved: int = 0
    seq: int = 0
    ack: int = 0


@_message
@dataclass(frozen=True)
class Heartbeat(Message):
    """host -> driver, unsequenced, every 100 ms: the host is alive."""
    TYPE: ClassVar[int] = 0x06
    FMT: ClassVar[struct.Struct] = struct.Struct("<I")
    FIELDS: ClassVar[tuple] = ("host_ms",)
    host_ms: int = 0
    seq: int = 0
    ack: int = 0


@_message
@dataclass(frozen=True)
class HelloReply(Message):
    """driver -> host: answer to Hello; ``next_seq`` is the sequence number the driver expects next."""
    TYPE: ClassVar[int] = 0x81
    FMT: ClassVar[struct.Struct] = struct.Struct("<BBHIIHBBIH")
    FIELDS: ClassVar[tuple] = ("version_major", "version_minor", "max_payload", "buffer_lines",
                               "buffer_bytes", "max_nozzles", "bpp_mask", "codec_mask", "nonce", "next_seq")
    TEXT: ClassVar[str | None] = "firmware"
    version_major: int = VERSION[0]
    version_minor: int = VERSION[1]
    max_payload: int = MAX_PAYLOAD
    buffer_lines: int = 0
    buffer_bytes: int = 0
    max_nozzles: int = 0
    bpp_mask: int = 0b10110      # bit b set = b bits per pixel supported (1, 2, 4)
    codec_mask: int = 0b110      # (1.1; "reserved" = 0 in 1.0) bit c set = codec c supported; 0 = codec 1 only
    nonce: int = 0
    next_seq: int = 0
    firmware: str = ""
    seq: int = 0
    ack: int = 0


@_message
@dataclass(frozen=True)
class Status(Message):
    """driver -> host, every 50 ms and at once after each batch of sequenced frames (that is the ack)."""
    TYPE: ClassVar[int] = 0x82
    FMT: ClassVar[struct.Struct] = struct.Struct("<BBHIiiiiiIIIIII")
    FIELDS: ClassVar[tuple] = ("state", "flags", "faults", "job_id", "last_fired", "next_line",
                               "buffered_end", "stop_line", "encoder_line", "free_lines", "free_bytes",
                               "underruns", "lines_fired", "crc_errors", "uptime_ms")
    FLAG_NAK: ClassVar[int] = 0x01       # sent because a sequenced frame arrived out of order
    FLAG_RESET: ClassVar[int] = 0x02     # the board resets after this report: its last word (PROTOCOL.md 3, Reboot)
    state: int = State.IDLE
    flags: int = 0
    faults: int = 0
    job_id: int = 0
    last_fired: int = NO_LINE
    next_line: int = NO_LINE
    buffered_end: int = NO_LINE
    stop_line: int = NO_LINE
    encoder_line: int = 0
    free_lines: int = 0
    free_bytes: int = 0
    underruns: int = 0
    lines_fired: int = 0
    crc_errors: int = 0
    uptime_ms: int = 0
    seq: int = 0
    ack: int = 0

    @property
    def state_name(self) -> str:
        return State.NAMES.get(self.state, f"STATE_{self.state}")

    @property
    def fault_names(self) -> list[str]:
        return Fault.names(self.faults)

    @property
    def buffered(self) -> int:
        if self.next_line == NO_LINE or self.buffered_end == NO_LINE:
            return 0
        return max(0, self.buffered_end - self.next_line)

    def as_dict(self) -> dict:
        d = {f: getattr(self, f) for f in self.FIELDS}
        d.update(state=self.state_name, faults=self.fault_names, ack=self.ack, buffered=self.buffered)
        return d


@_message
@dataclass(frozen=True)
class Error(Message):
    """driver -> host: a frame was received intact but refused; ``ref_seq``/``ref_type`` name it."""
    TYPE: ClassVar[int] = 0x83
    FMT: ClassVar[struct.Struct] = struct.Struct("<HHBB")
    FIELDS: ClassVar[tuple] = ("code", "ref_seq", "ref_type", "reserved")
    TEXT: ClassVar[str | None] = "text"
    code: int = 0
    ref_seq: int = 0
    ref_type: int = 0
    reserved: int = 0
    text: str = ""
    seq: int = 0
    ack: int = 0

    @property
    def code_name(self) -> str:
        return ErrorCode.NAMES.get(self.code, f"ERROR_{self.code}")


# -- protocol 1.1: the drop tile (codec 2) ----------------------------------------------------------
class TileState:
    NONE = 0        # the driver holds no tile
    LOADING = 1     # TILE_BEGIN taken, TILE_DATA arriving; not usable yet
    READY = 2       # TILE_END checked it (size and CRC): codec-2 jobs may use it
    NAMES = {0: "NONE", 1: "LOADING", 2: "READY"}


@_message
@dataclass(frozen=True)
class TileBegin(Message):
    """host -> driver, sequenced (1.1): start uploading tile ``tile_id``: ``period`` rows of ``nozzles`` levels
    at ``bits_per_pixel``, packed as lines (``total_bytes`` = period * line_bytes), CRC-32 ``crc`` of the packed
    bytes. Discards the tile the driver held (refused with BAD_TILE while a codec-2 job is ACTIVE/STOPPED)."""
    TYPE: ClassVar[int] = 0x07
    SEQUENCED: ClassVar[bool] = True
    FMT: ClassVar[struct.Struct] = struct.Struct("<IIHBBII")
    FIELDS: ClassVar[tuple] = ("tile_id", "period", "nozzles", "bits_per_pixel", "reserved", "total_bytes", "crc")
    tile_id: int = 0
    period: int = 0
    nozzles: int = 0
    bits_per_pixel: int = 2
    reserved: int = 0
    total_bytes: int = 0
    crc: int = 0
    seq: int = 0
    ack: int = 0


@_message
@dataclass(frozen=True)
class TileData(Message):
    """host -> driver, sequenced (1.1): packed tile bytes ``offset .. offset+len(data)-1`` (in order, no gaps)."""
    TYPE: ClassVar[int] = 0x08
    SEQUENCED: ClassVar[bool] = True
    FMT: ClassVar[struct.Struct] = struct.Struct("<II")
    FIELDS: ClassVar[tuple] = ("tile_id", "offset")
    TEXT: ClassVar[str | None] = "data"
    tile_id: int = 0
    offset: int = 0
    data: bytes = b""
    seq: int = 0
    ack: int = 0

    @classmethod
    def _text_is_str(cls) -> bool:
        return False


@_message
@dataclass(frozen=True)
class TileEnd(Message):
    """host -> driver, sequenced (1.1): the upload is complete; the driver checks size and CRC, then holds the
    tile (READY) and answers TILE_STATUS, or answers ERROR BAD_TILE and holds none."""
    TYPE: ClassVar[int] = 0x09
    SEQUENCED: ClassVar[bool] = True
    FMT: ClassVar[struct.Struct] = struct.Struct("<I")
    FIELDS: ClassVar[tuple] = ("tile_id",)
    tile_id: int = 0
    seq: int = 0
    ack: int = 0


@_message
@dataclass(frozen=True)
class TileStatus(Message):
    """driver -> host (1.1): the tile the driver holds; sent right after HELLO_REPLY to a 1.1 host and after
    every TILE_END. ``capacity`` = the largest packed tile (bytes) the driver can hold."""
    TYPE: ClassVar[int] = 0x84
    FMT: ClassVar[struct.Struct] = struct.Struct("<IIHBBIII")
    FIELDS: ClassVar[tuple] = ("tile_id", "period", "nozzles", "bits_per_pixel", "tile_state", "received",
                               "total_bytes", "capacity")
    tile_id: int = 0
    period: int = 0
    nozzles: int = 0
    bits_per_pixel: int = 0
    tile_state: int = TileState.NONE
    received: int = 0
    total_bytes: int = 0
    capacity: int = 0
    seq: int = 0
    ack: int = 0

    @property
    def ready(self) -> bool:
        return self.tile_state == TileState.READY

    def as_dict(self) -> dict:
        d = {f: getattr(self, f) for f in self.FIELDS}
        d["tile_state"] = TileState.NAMES.get(self.tile_state, f"STATE_{self.tile_state}")
        return d


def codecs_of(codec_mask: int) -> set[int]:
    """Codecs a driver supports from HelloReply.codec_mask (0 = a 1.0 driver: codec 1 only)."""
    if not codec_mask:
        return {CODEC_DRLE}
    return {c for c in range(8) if codec_mask >> c & 1}


@dataclass(frozen=True)
class BadMessage:
    """An intact frame (CRC good) whose content is not a valid message: unknown type, wrong length, wrong flags.
    Not an error of the link: the receiver answers it (driver: Error BAD_MESSAGE) and, if sequenced, acks it."""
    type_id: int
    seq: int
    ack: int
    flags: int
    reason: str
    payload: bytes = b""


MESSAGE_TYPES: dict[int, type] = dict(_REGISTRY)
