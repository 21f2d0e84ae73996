"""Host codec of the inkjet-driver wire protocol (spec: ``firmware_protocol/PROTOCOL.md``).

Frames (all integers little-endian)::

    0  u8   0xA5          sync 0
    1  u8   0x5A          sync 1
    2  u8   type          message id (messages.yaml)
    3  u8   flags         bit 0 = SEQUENCED (reliable, in-order, acked); other bits 0
    4  u16  seq           sequence number of a sequenced frame (0 otherwise)
    6  u16  ack           driver->host: next sequence number the driver expects; host->driver: 0
    8  u16  len           payload length, 0..MAX_PAYLOAD
    10 u16  hcrc          crc32(frame[2:10]) & 0xFFFF (header check: fast rejection, fast resync)
    12 ...  payload[len]
    12+len  u32 crc       crc32(frame[2:12+len]) (zlib CRC-32, IEEE 802.3)

* :func:`encode` turns a message dataclass into one frame.
* :class:`FrameDecoder` turns any byte stream into messages; it never raises,
  resynchronises at the next good frame and counts what it threw away in ``.stats``.
* :func:`encode_line_blocks` packs and compresses drop levels into self-contained
  :class:`LineBlock` messages; :func:`decode_line_block` is the reference decoder
  (what the firmware does; the simulator uses it).
"""
from __future__ import annotations

import dataclasses
import struct
import zlib
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

SYNC = b"\xA5\x5A"
HEADER_LEN = 12
TRAILER_LEN = 4
OVERHEAD = HEADER_LEN + TRAILER_LEN
MAX_PAYLOAD = 16384            # hard limit of the spec; a driver may announce less in HelloReply
DEFAULT_PAYLOAD = 4096         # default payload budget of a line block
FLAG_SEQUENCED = 0x01
VERSION = (1, 1)               # 1.1: tile upload + codec 2 (TILE); a 1.0 peer keeps working with codec 1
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


# --------------------------------------------------------------------------------------------
# frames
# --------------------------------------------------------------------------------------------
def encode(message: Message, seq: int | None = None, ack: int | None = None) -> bytes:
    """One frame for ``message`` (its own ``seq``/``ack`` unless given here)."""
    if not isinstance(message, Message) or type(message).TYPE not in _REGISTRY:
        raise ProtocolError(f"encode: {type(message).__name__} is not a protocol message")
    seq = message.seq if seq is None else seq
    ack = message.ack if ack is None else ack
    try:
        payload = message._pack()
    except struct.error as e:
        raise ProtocolError(f"encode {type(message).__name__}: a field is out of range for its type ({e}); "
                            f"fields: {message}") from None
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"encode {type(message).__name__}: payload {len(payload)} bytes exceeds the "
                            f"protocol limit {MAX_PAYLOAD}")
    flags = FLAG_SEQUENCED if message.SEQUENCED else 0
    if not message.SEQUENCED:
        seq = 0
    head = struct.pack("<BBHHH", message.TYPE, flags, seq & 0xFFFF, ack & 0xFFFF, len(payload))
    hcrc = zlib.crc32(head) & 0xFFFF
    body = head + struct.pack("<H", hcrc) + payload
    return SYNC + body + _CRC.pack(zlib.crc32(body))


def frame_len(message: Message) -> int:
    """Bytes on the wire for ``message`` (framing included)."""
    if isinstance(message, LineBlock):
        return OVERHEAD + message.nbytes
    return OVERHEAD + len(message._pack())


class FrameDecoder:
    """Incremental frame decoder: ``feed(bytes) -> list`` of messages (and :class:`BadMessage`).

    Never raises on any input. A frame whose header check or CRC fails is dropped and the search for
    the next sync restarts one byte after the bad frame's sync, so a good frame right behind garbage,
    a truncated frame or a corrupted frame is found. ``stats``: frames, bytes, skipped (bytes thrown
    away while hunting for sync), header_errors, crc_errors, too_long, bad_messages.
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD):
        self.max_payload = int(max_payload)
        self._buf = bytearray()
        self.stats = {"frames": 0, "bytes": 0, "skipped": 0, "header_errors": 0, "crc_errors": 0,
                      "too_long": 0, "bad_messages": 0}

    @property
    def errors(self) -> int:
        s = self.stats
        return s["header_errors"] + s["crc_errors"] + s["too_long"]

    def pending(self) -> int:
        return len(self._buf)

    def feed(self, data) -> list:
        out = []
        try:
            self._feed(data, out)
        except Exception:     # defensive: a decoder bug must never kill a link; drop the buffer
            self.stats["skipped"] += len(self._buf)
            self._buf = bytearray()
        return out

    def _feed(self, data, out: list) -> None:
        buf = self._buf
        buf += data
        self.stats["bytes"] += len(data)
        pos = 0
        n = len(buf)
        st = self.stats
        while True:
            i = buf.find(SYNC, pos)
            if i < 0:
                keep = 1 if n > pos and buf[n - 1] == 0xA5 else 0
                st["skipped"] += n - pos - keep
                pos = n - keep
                break
            if i > pos:
                st["skipped"] += i - pos
            pos = i
            if n - i < HEADER_LEN:
                break
            typ, flags, seq, ack, ln, hcrc = struct.unpack_from("<BBHHHH", buf, i + 2)
            if zlib.crc32(buf[i + 2:i + 10]) & 0xFFFF != hcrc:
                st["header_errors"] += 1
                st["skipped"] += 1
                pos = i + 1
                continue
            if ln > self.max_payload:
                st["too_long"] += 1
                st["skipped"] += 1
                pos = i + 1
                continue
            end = i + HEADER_LEN + ln + TRAILER_LEN
            if n < end:
                break
            (crc,) = _CRC.unpack_from(buf, end - 4)
            with memoryview(buf) as mv:
                good = zlib.crc32(mv[i + 2:end - 4]) == crc
                payload = bytes(mv[i + HEADER_LEN:end - 4]) if good else b""
            if not good:
                st["crc_errors"] += 1
                st["skipped"] += 1
                pos = i + 1
                continue
            pos = end
            st["frames"] += 1
            out.append(self._message(typ, flags, seq, ack, payload))
        if pos:
            del buf[:pos]

    def _message(self, typ, flags, seq, ack, payload):
        cls = _REGISTRY.get(typ)
        if cls is None:
            self.stats["bad_messages"] += 1
            return BadMessage(typ, seq, ack, flags, f"unknown message type 0x{typ:02x}", payload)
        want = FLAG_SEQUENCED if cls.SEQUENCED else 0
        if flags != want:
            self.stats["bad_messages"] += 1
            return BadMessage(typ, seq, ack, flags, f"{cls.__name__}: flags 0x{flags:02x}, must be 0x{want:02x}",
                              payload)
        try:
            return cls._unpack(payload, seq, ack)
        except (ProtocolError, struct.error, TypeError) as e:
            self.stats["bad_messages"] += 1
            return BadMessage(typ, seq, ack, flags, str(e), payload)


# --------------------------------------------------------------------------------------------
# line packing
# --------------------------------------------------------------------------------------------
def line_bytes(nozzles: int, bits_per_pixel: int) -> int:
    """Bytes of one packed line: N*bpp bits padded to a whole 32-bit word."""
    return -(-nozzles * bits_per_pixel // 32) * 4


def _check_bpp(bpp) -> int:
    if bpp not in (1, 2, 4):
        raise ProtocolError(f"bits_per_pixel must be 1, 2 or 4, got {bpp!r}")
    return int(bpp)


def pack_lines(levels: np.ndarray, bits_per_pixel: int) -> np.ndarray:
    """Drop levels uint8 (count, N) -> packed lines uint8 (count, W), W = line_bytes(N, bpp).

    Nozzle j sits in byte ``j*bpp // 8`` at bit ``(j*bpp) % 8`` (LSB first); pad bits are 0.
    Levels must be < 2**bpp (not checked here; see encode_line_blocks).
    """
    bpp = _check_bpp(bits_per_pixel)
    lv = np.asarray(levels, dtype=np.uint8)
    count, n = lv.shape
    per = 8 // bpp
    W = line_bytes(n, bpp)
    npad = W * per
    if npad != n or not lv.flags.c_contiguous:
        p = np.zeros((count, npad), np.uint8)
        p[:, :n] = lv
        lv = p
    if per == 1:
        return lv.reshape(count, W).copy()
    dt = {2: np.uint16, 4: np.uint32, 8: np.uint64}[per]
    x = lv.view(dt).reshape(count, W)
    acc = x.copy()
    sh = 8 - bpp
    for i in range(1, per):
        acc |= x >> dt(i * sh)
    return (acc & dt(0xFF)).astype(np.uint8)


def unpack_lines(packed: np.ndarray, nozzles: int, bits_per_pixel: int) -> np.ndarray:
    """Inverse of :func:`pack_lines`: uint8 (count, W) -> uint8 (count, nozzles)."""
    bpp = _check_bpp(bits_per_pixel)
    p = np.asarray(packed, dtype=np.uint8)
    per = 8 // bpp
    mask = (1 << bpp) - 1
    out = np.empty((p.shape[0], p.shape[1], per), np.uint8)
    for i in range(per):
        out[:, :, i] = (p >> (i * bpp)) & mask
    return out.reshape(p.shape[0], -1)[:, :nozzles]


# --------------------------------------------------------------------------------------------
# line codec (DRLE: per-line delta/literal skip-copy runs + runs of empty/repeated lines)
# --------------------------------------------------------------------------------------------
# line codes
OP_REPEAT = 0x00     # 0x00..0x3F: previous line again, (H & 0x3F) + 1 times
OP_ZERO = 0x40       # 0x40..0x7F: (H & 0x3F) + 1 empty lines
OP_DELTA = 0x80      # skip/copy commands applied to a copy of the previous line, then 0x00
OP_LITERAL = 0x81    # skip/copy commands applied to an empty line, then 0x00
_T_ZERO, _T_REPEAT, _T_DELTA, _T_LITERAL = 0, 1, 2, 3


def _ext_len(v: np.ndarray) -> np.ndarray:
    """Extension bytes of a 4-bit count field holding v (15 = escape: v = 15 + sum of ext bytes)."""
    return np.where(v < 15, 0, (v - 15) // 255 + 1)


def _runs(mask: np.ndarray, c0: int):
    """Literal runs of a (R, W) bool mask, gaps of 1 byte merged.

    Returns (row, start, length, skip, cost) int64 arrays, one entry per run, sorted by (row, start);
    start is relative to the window (byte c0 of the line), skip relative to the end of the previous run
    of the row (first run: from line byte 0). cost = bytes of the command incl. extensions and literals.
    """
    R, W = mask.shape
    m = mask.copy()
    if W >= 3:
        m[:, 1:-1] |= mask[:, :-2] & mask[:, 2:]
    pad = np.zeros((R, W + 2), np.int8)
    pad[:, 1:-1] = m
    d = np.diff(pad, axis=1)                      # (R, W+1)
    st = np.flatnonzero(d == 1)
    en = np.flatnonzero(d == -1)
    row = st // (W + 1)
    start = st % (W + 1)
    length = en % (W + 1) - start
    prev_end = np.empty_like(start)
    if start.size:
        prev_end[0] = -c0
        prev_end[1:] = start[:-1] + length[:-1]
        first = np.ones(start.size, bool)
        first[1:] = row[1:] != row[:-1]
        prev_end[first] = -c0
    skip = start - prev_end
    cost = 1 + _ext_len(skip) + _ext_len(length) + length
    return row, start, length, skip, cost


def _split_blocks(T: np.ndarray, cost: np.ndarray, lcost: np.ndarray, first_abs_line: int,
                  max_payload: int, max_lines: int):
    """Cut coded lines into self-contained blocks of at most ``max_payload`` bytes and ``max_lines`` lines.

    ``T`` (count,) line codes, ``cost`` (count,) bytes of each line as coded, ``lcost`` (count,) bytes of
    each line coded on its own (a block's first line cannot refer to the line before it). Returns
    ``(bstart, bend, Tf)``: first and end line of each block, and the line codes with every block's
    first REPEAT/DELTA line turned LITERAL. Both codecs share this rule.
    """
    count = T.size
    budget = max_payload - BLOCK_HEADER_LEN
    cum = np.zeros(count + 1, np.int64)
    np.cumsum(cost, out=cum[1:])
    starts = []
    s = 0
    while s < count:
        fc = int(lcost[s]) if T[s] in (_T_REPEAT, _T_DELTA) else int(cost[s])
        if fc > budget:
            raise ProtocolError(f"line {first_abs_line + s} codes to {fc} bytes, more than the block budget "
                                f"{budget} (max_payload {max_payload} - {BLOCK_HEADER_LEN}); raise max_payload to "
                                f">= {fc + BLOCK_HEADER_LEN}")
        e = int(np.searchsorted(cum, cum[s + 1] + budget - fc, side="right")) - 1
        e = max(s + 1, min(e, s + max_lines, count))
        starts.append(s)
        s = e
    bstart = np.array(starts, np.int64)
    bend = np.append(bstart[1:], count)
    Tf = T.copy()
    fs = bstart[(T[bstart] == _T_REPEAT) | (T[bstart] == _T_DELTA)]
    Tf[fs] = _T_LITERAL
    return bstart, bend, Tf


def _group_items(Tf: np.ndarray, bstart: np.ndarray):
    """Items of a coded stream: ZERO/REPEAT lines in groups of <= 64, one item per DELTA/LITERAL line.

    Returns ``(items, item_end)``: first line and end line of each item; no item crosses a block start.
    """
    count = Tf.size
    is_run = (Tf == _T_ZERO) | (Tf == _T_REPEAT)
    newseg = np.ones(count, bool)
    newseg[1:] = Tf[1:] != Tf[:-1]
    newseg[bstart] = True
    seg_id = np.cumsum(newseg) - 1
    seg_start = np.flatnonzero(newseg)
    pos_in_seg = np.arange(count) - seg_start[seg_id]
    items = np.flatnonzero(newseg | ~is_run | (pos_in_seg % 64 == 0))
    return items, np.append(items[1:], count)



def encode_line_blocks(first_abs_line: int, levels: np.ndarray, bits_per_pixel: int,
                       max_payload: int = DEFAULT_PAYLOAD, max_lines: int = BLOCK_MAX_LINES) -> list[LineBlock]:
    """Pack and compress drop levels into self-contained line blocks.

    levels: uint8 (count, N), line i is absolute line ``first_abs_line + i``; values < 2**bits_per_pixel.
    Each block's payload (12-byte block header + codes) is <= max_payload bytes and holds <= max_lines
    lines; its first line is coded against an empty line, so every block decodes on its own.
    Vectorised over all lines (numpy); cost is dominated by the non-empty lines.
    """
    bpp = _check_bpp(bits_per_pixel)
    lv = np.asarray(levels)
    if lv.ndim != 2:
        raise ProtocolError(f"levels must be a 2-D array (lines, nozzles), got shape {lv.shape}")
    if lv.dtype != np.uint8:
        raise ProtocolError(f"levels must be uint8 drop levels, got dtype {lv.dtype}")
    count, N = lv.shape
    if N < 1 or N > 65535:
        raise ProtocolError(f"nozzles N={N} out of range 1..65535")
    if not (NO_LINE < first_abs_line and first_abs_line + count - 1 < 2 ** 31):
        raise ProtocolError(f"absolute lines {first_abs_line}..{first_abs_line + count - 1} do not fit int32")
    if not (BLOCK_HEADER_LEN + 8 <= max_payload <= MAX_PAYLOAD):
        raise ProtocolError(f"max_payload {max_payload} out of range {BLOCK_HEADER_LEN + 8}..{MAX_PAYLOAD}")
    max_lines = int(min(max(1, max_lines), 65535))
    if count == 0:
        return []
    W = line_bytes(N, bpp)
    lv = np.ascontiguousarray(lv)
    # -- empty lines, repeated lines ------------------------------------------------------------
    if N % 8 == 0:
        V = lv.view(np.uint64)
    elif N % 4 == 0:
        V = lv.view(np.uint32)
    else:
        V = lv
    nonzero = V.max(axis=1) != 0
    act = np.flatnonzero(nonzero)                 # active (non-empty) lines
    T = np.zeros(count, np.int8)                  # _T_ZERO
    cost = np.ones(count, np.int64)               # upper bound for Z/R lines: 1 byte
    lcost = np.ones(count, np.int64)              # cost when forced literal (block start)
    if act.size:
        sub = lv[act]
        mx = int(sub.max())
        if mx >= (1 << bpp):
            bad = act[np.flatnonzero(sub.max(axis=1) >= (1 << bpp))[0]]
            raise ProtocolError(f"drop level {mx} at absolute line {first_abs_line + int(bad)} exceeds the "
                                f"{bpp}-bit range 0..{(1 << bpp) - 1}; check bits_per_pixel of the machine profile")
        has_prev = np.zeros(act.size, bool)
        has_prev[1:] = act[1:] == act[:-1] + 1
        rep = np.zeros(act.size, bool)
        hp = np.flatnonzero(has_prev)
        if hp.size:
            rep[hp] = (V[act[hp]] == V[act[hp] - 1]).all(axis=1)
        P = pack_lines(sub, bpp)                  # (A, W)
        colany = np.flatnonzero(P.max(axis=0))
        c0, c1 = int(colany[0]), int(colany[-1]) + 1
        Pw = P[:, c0:c1]
        # literal runs for every active line (needed when a block starts on it)
        rL = _runs(Pw != 0, c0)
        costL = np.bincount(rL[0], weights=rL[4], minlength=act.size).astype(np.int64) + 2
        # delta runs for active lines whose previous line is active and different
        dd = np.flatnonzero(has_prev & ~rep)
        costD = np.full(act.size, np.iinfo(np.int64).max // 4, np.int64)
        rD = None
        if dd.size:
            rD = _runs(Pw[dd] != Pw[dd - 1], c0)
            costD[dd] = np.bincount(rD[0], weights=rD[4], minlength=dd.size).astype(np.int64) + 2
        useD = costD < costL
        tA = np.where(rep, _T_REPEAT, np.where(useD, _T_DELTA, _T_LITERAL)).astype(np.int8)
        T[act] = tA
        cA = np.where(rep, 1, np.minimum(costD, costL))
        cost[act] = cA
        lcost[act] = costL
    bstart, bend, Tf = _split_blocks(T, cost, lcost, first_abs_line, max_payload, max_lines)
    items, item_end = _group_items(Tf, bstart)
    nitem = items.size
    itype = Tf[items]
    isize = np.ones(nitem, np.int64)
    # runs of coded lines
    runs_parts = []
    if act.size:
        rowpos = np.full(count, -1, np.int64)
        rowpos[act] = np.arange(act.size)
        coded_lines = items[(itype == _T_DELTA) | (itype == _T_LITERAL)]
        ar = rowpos[coded_lines]                  # active rows of coded lines
        choseD = Tf[coded_lines] == _T_DELTA
        item_of_line = np.full(count, -1, np.int64)
        item_of_line[items] = np.arange(nitem)
        # literal-coded rows
        selL = np.zeros(act.size, bool)
        selL[ar[~choseD]] = True
        kL = selL[rL[0]]
        runs_parts.append((act[rL[0][kL]], rL[1][kL], rL[2][kL], rL[3][kL], rL[4][kL], Pw, rL[0][kL]))
        if rD is not None and choseD.any():
            selD = np.zeros(dd.size, bool)
            dpos = np.full(act.size, -1, np.int64)
            dpos[dd] = np.arange(dd.size)
            selD[dpos[ar[choseD]]] = True
            kD = selD[rD[0]]
            prow = dd[rD[0][kD]]                  # active row index of the line
            runs_parts.append((act[prow], rD[1][kD], rD[2][kD], rD[3][kD], rD[4][kD], Pw, prow))
        isize_lines = np.zeros(count, np.int64)
        for (ln, _st, _le, _sk, cst, _src, _pr) in runs_parts:
            isize_lines += np.bincount(ln, weights=cst, minlength=count).astype(np.int64)
        isize[(itype == _T_DELTA) | (itype == _T_LITERAL)] = 2 + isize_lines[coded_lines]
    ioff = np.zeros(nitem + 1, np.int64)
    np.cumsum(isize, out=ioff[1:])
    out = np.zeros(int(ioff[-1]), np.uint8)
    glen = item_end - items
    hdr = np.where(itype == _T_ZERO, OP_ZERO | (glen - 1),
                   np.where(itype == _T_REPEAT, OP_REPEAT | (glen - 1),
                            np.where(itype == _T_DELTA, OP_DELTA, OP_LITERAL)))
    out[ioff[:-1]] = hdr.astype(np.uint8)
    if runs_parts:
        ln = np.concatenate([p[0] for p in runs_parts])
        st = np.concatenate([p[1] for p in runs_parts])
        le = np.concatenate([p[2] for p in runs_parts])
        sk = np.concatenate([p[3] for p in runs_parts])
        cs = np.concatenate([p[4] for p in runs_parts])
        pr = np.concatenate([p[6] for p in runs_parts])
        order = np.lexsort((st, ln))
        ln, st, le, sk, cs, pr = ln[order], st[order], le[order], sk[order], cs[order], pr[order]
        if ln.size:
            # byte offset of each run: item offset + 1 + exclusive cumsum of costs within the line
            cc = np.cumsum(cs)
            firstrun = np.ones(ln.size, bool)
            firstrun[1:] = ln[1:] != ln[:-1]
            base = np.maximum.accumulate(np.where(firstrun, cc - cs, -1))
            roff = ioff[item_of_line[ln]] + 1 + (cc - cs - base)
            es, el = _ext_len(sk), _ext_len(le)
            out[roff] = ((np.minimum(sk, 15) << 4) | np.minimum(le, 15)).astype(np.uint8)
            for ext, val, at in ((es, sk, roff + 1), (el, le, roff + 1 + es)):
                k = np.flatnonzero(ext)
                if k.size:
                    n_ext = ext[k]
                    tot = int(n_ext.sum())
                    rep_start = np.repeat(at[k], n_ext)
                    within = np.arange(tot) - np.repeat(np.cumsum(n_ext) - n_ext, n_ext)
                    out[rep_start + within] = 255
                    last = at[k] + n_ext - 1
                    out[last] = ((val[k] - 15) - 255 * (n_ext - 1)).astype(np.uint8)
            lit_at = roff + 1 + es + el
            tot = int(le.sum())
            within = np.arange(tot) - np.repeat(np.cumsum(le) - le, le)
            src = np.repeat(pr * Pw.shape[1] + st, le) + within
            out[np.repeat(lit_at, le) + within] = Pw.reshape(-1)[src]
    # -- cut into LineBlocks ----------------------------------------------------------------------
    boff = ioff[np.searchsorted(items, bstart)]
    boff_end = np.append(boff[1:], ioff[-1])
    blocks = []
    raw = out.tobytes()
    for b in range(bstart.size):
        s0, s1 = int(bstart[b]), int(bend[b])
        blocks.append(LineBlock(first_line=int(first_abs_line + s0), count=s1 - s0, nozzles=N,
                                bits_per_pixel=bpp, codec=CODEC_DRLE, data=raw[int(boff[b]):int(boff_end[b])]))
    return blocks


def _read_count(data, pos: int, field_val: int, end: int, what: str):
    v = field_val
    if v == 15:
        while True:
            if pos >= end:
                raise ProtocolError(f"{what}: code stream ends inside a count extension at byte {pos}")
            b = data[pos]
            pos += 1
            v += b
            if b != 255:
                break
    return v, pos


def decode_line_block(block_payload, nozzles: int, bits_per_pixel: int) -> np.ndarray:
    """Reference decoder: a LINES payload (block header + codes, or a LineBlock) -> uint8 (count, nozzles).

    Raises :class:`ProtocolError` naming the byte offset when the block is inconsistent (wrong N/bpp,
    a command past the end of the line, missing or extra lines, non-zero pad bits, REPEAT/DELTA first).
    """
    if isinstance(block_payload, LineBlock):
        block_payload = block_payload.payload
    data = bytes(block_payload)
    bpp = _check_bpp(bits_per_pixel)
    if len(data) < BLOCK_HEADER_LEN:
        raise ProtocolError(f"line block: {len(data)} bytes, shorter than its {BLOCK_HEADER_LEN}-byte header")
    first, count, n, b, codec, _ = LineBlock.FMT.unpack_from(data, 0)
    if n != nozzles or b != bpp:
        raise ProtocolError(f"line block at line {first}: coded for {n} nozzles at {b} bpp, the job has "
                            f"{nozzles} nozzles at {bpp} bpp")
    if codec != CODEC_DRLE:
        raise ProtocolError(f"line block at line {first}: unknown codec {codec} (this decoder knows {CODEC_DRLE})")
    if count == 0:
        raise ProtocolError(f"line block at line {first}: count is 0 (a block holds at least one line)")
    W = line_bytes(nozzles, bpp)
    out = np.zeros((count, W), np.uint8)
    cur = bytearray(W)
    zero = bytes(W)
    pos, end = BLOCK_HEADER_LEN, len(data)
    i = 0
    have_prev = False
    what = f"line block at line {first}"
    while i < count:
        if pos >= end:
            raise ProtocolError(f"{what}: code stream ends after {i} of {count} lines")
        h = data[pos]
        pos += 1
        if h < 0x80:
            m = (h & 0x3F) + 1
            if i + m > count:
                raise ProtocolError(f"{what}: run of {m} lines at byte {pos - 1} overruns the block's {count} lines")
            if h < 0x40:
                if not have_prev:
                    raise ProtocolError(f"{what}: REPEAT at byte {pos - 1} with no previous line in this block")
                out[i:i + m] = np.frombuffer(bytes(cur), np.uint8)
            else:
                cur[:] = zero
                have_prev = True
            i += m
            continue
        if h == OP_DELTA:
            if not have_prev:
                raise ProtocolError(f"{what}: DELTA at byte {pos - 1} with no previous line in this block")
        elif h == OP_LITERAL:
            cur[:] = zero
        else:
            raise ProtocolError(f"{what}: unknown line code 0x{h:02x} at byte {pos - 1}")
        x = 0
        while True:
            if pos >= end:
                raise ProtocolError(f"{what}: code stream ends inside line {first + i}")
            c = data[pos]
            pos += 1
            if c == 0:
                break
            skip, pos = _read_count(data, pos, c >> 4, end, what)
            n_lit, pos = _read_count(data, pos, c & 15, end, what)
            x += skip
            if x + n_lit > W or pos + n_lit > end:
                raise ProtocolError(f"{what}: command at byte {pos} writes bytes {x}..{x + n_lit} of line "
                                    f"{first + i}, which has {W} bytes (or the stream is short)")
            cur[x:x + n_lit] = data[pos:pos + n_lit]
            pos += n_lit
            x += n_lit
        out[i] = np.frombuffer(bytes(cur), np.uint8)
        have_prev = True
        i += 1
    if pos != end:
        raise ProtocolError(f"{what}: {end - pos} bytes left after its {count} lines")
    levels = unpack_lines(out, nozzles, bpp)
    if nozzles * bpp != W * 8:
        per = 8 // bpp
        full = unpack_lines(out, W * per, bpp)
        if full[:, nozzles:].any():
            raise ProtocolError(f"{what}: non-zero pad bits beyond nozzle {nozzles - 1}")
    return levels


def raw_line_bytes(count: int, nozzles: int, bits_per_pixel: int) -> int:
    """Bytes of ``count`` lines packed without compression (the reference for compression ratios)."""
    return count * line_bytes(nozzles, bits_per_pixel)


# --------------------------------------------------------------------------------------------
# protocol 1.1: the drop tile and codec 2 (TILE: coverage runs; levels come from the driver's tile)
# --------------------------------------------------------------------------------------------
TILE_DATA_HEADER_LEN = 8       # TileData: u32 tile_id, u32 offset, then bytes
# codec-2 line codes (same first-byte layout as codec 1: runs of zero/repeated lines, then coded lines)
C2_REPEAT = 0x00     # 0x00..0x3F: the previous line's coverage again, (H & 0x3F) + 1 times
C2_ZERO = 0x40       # 0x40..0x7F: (H & 0x3F) + 1 lines with no coverage
C2_DELTA = 0x80      # one byte per run of the previous line: (dstart << 4 | dstop) 4-bit two's complement
C2_LITERAL = 0x81    # uvarint run count, then per run: uvarint gap (from the previous run's stop), uvarint length
C2_ESCAPE = 0x88     # DELTA run byte: zigzag uvarint dstart, zigzag uvarint dstop follow (|d| > 7)


def _check_tile(tile, bits_per_pixel: int) -> np.ndarray:
    bpp = _check_bpp(bits_per_pixel)
    t = np.asarray(tile)
    if t.ndim != 2 or t.dtype != np.uint8:
        raise ProtocolError(f"tile must be a uint8 array (period, nozzles), got {t.dtype} {t.shape}")
    P_, N = t.shape
    if not (1 <= P_ <= 2 ** 31 - 1) or not (1 <= N <= 65535):
        raise ProtocolError(f"tile shape {t.shape}: period must be >= 1 and nozzles 1..65535")
    if t.size and int(t.max()) >= (1 << bpp):
        raise ProtocolError(f"tile level {int(t.max())} exceeds the {bpp}-bit range 0..{(1 << bpp) - 1}; "
                            f"check bits_per_pixel of the machine profile")
    return np.ascontiguousarray(t)


def pack_tile(tile, bits_per_pixel: int) -> bytes:
    """Tile uint8 (P, N) -> the packed bytes the driver receives: P lines of line_bytes(N, bpp), row 0 first."""
    t = _check_tile(tile, bits_per_pixel)
    return pack_lines(t, bits_per_pixel).tobytes()


def unpack_tile(data, period: int, nozzles: int, bits_per_pixel: int) -> np.ndarray:
    """Inverse of :func:`pack_tile`; ProtocolError if the size or the pad bits are wrong."""
    bpp = _check_bpp(bits_per_pixel)
    W = line_bytes(nozzles, bpp)
    if len(data) != period * W:
        raise ProtocolError(f"tile data is {len(data)} bytes, a {period} x {nozzles} tile at {bpp} bpp is "
                            f"{period * W}")
    packed = np.frombuffer(bytes(data), np.uint8).reshape(period, W)
    if nozzles * bpp != W * 8 and unpack_lines(packed, W * 8 // bpp, bpp)[:, nozzles:].any():
        raise ProtocolError(f"tile: non-zero pad bits beyond nozzle {nozzles - 1}")
    return unpack_lines(packed, nozzles, bpp)


def tile_id_of(tile, bits_per_pixel: int) -> int:
    """A tile's identity: CRC-32 of (period, nozzles, bpp, packed bytes), never 0 (0 = "no tile")."""
    t = _check_tile(tile, bits_per_pixel)
    crc = zlib.crc32(struct.pack("<4sIHB", b"HXT1", t.shape[0], t.shape[1], int(bits_per_pixel)))
    crc = zlib.crc32(pack_lines(t, bits_per_pixel), crc)
    return crc or 1


def tile_messages(tile_id: int, tile, bits_per_pixel: int, max_payload: int = MAX_PAYLOAD) -> list:
    """[TileBegin, TileData..., TileEnd] uploading ``tile`` as ``tile_id`` in frames of <= max_payload bytes."""
    t = _check_tile(tile, bits_per_pixel)
    if not (1 <= int(tile_id) <= 0xFFFFFFFF):
        raise ProtocolError(f"tile_id must be 1..2**32-1 (0 means no tile), got {tile_id!r}")
    data = pack_tile(t, bits_per_pixel)
    chunk = (min(max_payload, MAX_PAYLOAD) - TILE_DATA_HEADER_LEN) // 4 * 4
    if chunk < 4:
        raise ProtocolError(f"max_payload {max_payload} too small for tile data")
    msgs = [TileBegin(tile_id=int(tile_id), period=t.shape[0], nozzles=t.shape[1], bits_per_pixel=int(bits_per_pixel),
                      total_bytes=len(data), crc=zlib.crc32(data))]
    for off in range(0, len(data), chunk):
        msgs.append(TileData(tile_id=int(tile_id), offset=off, data=data[off:off + chunk]))
    msgs.append(TileEnd(tile_id=int(tile_id)))
    return msgs


def _uv_len(v: np.ndarray) -> np.ndarray:
    """Bytes of LEB128 unsigned varints (values < 2**21)."""
    return 1 + (v >= 128) + (v >= 16384)


def _zz(v: np.ndarray) -> np.ndarray:
    return np.where(v < 0, -2 * v - 1, 2 * v)


def _put_uv(out: np.ndarray, at: np.ndarray, v: np.ndarray) -> None:
    n = _uv_len(v)
    for b in range(3):
        k = n > b
        if not k.any():
            break
        byte = (v[k] >> (7 * b)) & 0x7F
        out[at[k] + b] = (byte | np.where(n[k] > b + 1, 0x80, 0)).astype(np.uint8)


def _csr_slice(runs, nozzles: int, k0: int, k1):
    try:
        offsets, start, stop = runs
    except (TypeError, ValueError):
        raise ProtocolError(f"runs must be (offsets, start, stop), got {type(runs).__name__}") from None
    offsets = np.asarray(offsets, np.int64)
    k1 = offsets.shape[0] - 1 if k1 is None else int(k1)
    if offsets.ndim != 1 or not (0 <= k0 <= k1 <= offsets.shape[0] - 1):
        raise ProtocolError(f"lines {k0}..{k1} are outside the runs' {offsets.shape[0] - 1} lines")
    count = k1 - k0
    off = offsets[k0:k1 + 1]
    if np.any(np.diff(off) < 0):
        raise ProtocolError("runs offsets must not decrease")
    i0, i1 = int(off[0]), int(off[-1])
    st = np.asarray(start, np.int64)[i0:i1]
    sp = np.asarray(stop, np.int64)[i0:i1]
    if st.shape != sp.shape or st.shape[0] != i1 - i0:
        raise ProtocolError(f"runs start/stop have {st.shape[0]}/{sp.shape[0]} entries in lines {k0}..{k1 - 1}, "
                            f"the offsets say {i1 - i0}")
    row = np.repeat(np.arange(count, dtype=np.int64), np.diff(off))
    if st.size:
        bad = np.flatnonzero((st < 0) | (sp > nozzles) | (sp < st))
        if bad.size:
            i = int(bad[0])
            raise ProtocolError(f"line {k0 + int(row[i])}: run {st[i]}:{sp[i]} is outside 0:{nozzles} or reversed")
        same = row[1:] == row[:-1]
        bad = np.flatnonzero(same & (st[1:] < sp[:-1]))
        if bad.size:
            i = int(bad[0]) + 1
            raise ProtocolError(f"line {k0 + int(row[i])}: runs {st[i - 1]}:{sp[i - 1]} and {st[i]}:{sp[i]} overlap "
                                f"or are out of order")
        # normalise: drop empty runs, merge touching ones
        keep = sp > st
        row, st, sp = row[keep], st[keep], sp[keep]
        if st.size:
            new = np.ones(st.size, bool)
            new[1:] = (row[1:] != row[:-1]) | (st[1:] != sp[:-1])
            first = np.flatnonzero(new)
            last = np.append(first[1:], st.size) - 1
            row, st, sp = row[first], st[first], sp[last]
    return count, row, st, sp


def encode_run_blocks(first_abs_line: int, runs, nozzles: int, bits_per_pixel: int, k0: int = 0,
                      k1: int | None = None, max_payload: int = DEFAULT_PAYLOAD,
                      max_lines: int = BLOCK_MAX_LINES) -> list[LineBlock]:
    """Codec 2 (protocol 1.1): code the coverage of lines k0..k1-1 of a slicer's CSR runs into LineBlocks.

    runs = (offsets (K+1,), start, stop) as ``HelixSlicer.runs(n)`` returns (line k covers nozzles
    ``start[i]:stop[i]`` for i in ``offsets[k]:offsets[k+1]``); line k0 is absolute line ``first_abs_line``.
    The driver fires ``tile[A mod P, j]`` on covered nozzles j of absolute line A and 0 elsewhere, which is
    exactly what ``FiringPlanner`` computes, so the blocks carry only where the part is. Blocks are
    self-contained (first line ZERO or LITERAL), <= max_payload bytes and <= max_lines lines; vectorised.
    """
    bpp = _check_bpp(bits_per_pixel)
    N = int(nozzles)
    if not 1 <= N <= 65535:
        raise ProtocolError(f"nozzles N={N} out of range 1..65535")
    if not (BLOCK_HEADER_LEN + 8 <= max_payload <= MAX_PAYLOAD):
        raise ProtocolError(f"max_payload {max_payload} out of range {BLOCK_HEADER_LEN + 8}..{MAX_PAYLOAD}")
    max_lines = int(min(max(1, max_lines), 65535))
    count, row, st, sp = _csr_slice(runs, N, int(k0), k1)
    if not (NO_LINE < first_abs_line and first_abs_line + count - 1 < 2 ** 31):
        raise ProtocolError(f"absolute lines {first_abs_line}..{first_abs_line + count - 1} do not fit int32")
    if count == 0:
        return []
    R = np.bincount(row, minlength=count).astype(np.int64)
    roff = np.zeros(count + 1, np.int64)
    np.cumsum(R, out=roff[1:])
    nr = st.size
    # literal cost of every run (gap from the previous run's stop in its line, or from nozzle 0)
    prev_sp = np.zeros(nr, np.int64)
    if nr:
        prev_sp[1:] = sp[:-1]
        prev_sp[roff[:-1][R > 0]] = 0
    gap, length = st - prev_sp, sp - st
    lrc = _uv_len(gap) + _uv_len(length)
    costL = 1 + _uv_len(R) + np.bincount(row, weights=lrc, minlength=count).astype(np.int64)
    # delta against the previous line when it has the same number of runs
    sameR = np.zeros(count, bool)
    sameR[1:] = (R[1:] == R[:-1]) & (R[1:] > 0)
    rsame = sameR[row] if nr else np.zeros(0, bool)
    jd = np.flatnonzero(rsame)
    ds = np.zeros(nr, np.int64)
    de = np.zeros(nr, np.int64)
    ds[jd] = st[jd] - st[jd - R[row[jd]]]
    de[jd] = sp[jd] - sp[jd - R[row[jd]]]
    small = (np.abs(ds) <= 7) & (np.abs(de) <= 7)
    drc = np.where(small, 1, 1 + _uv_len(_zz(ds)) + _uv_len(_zz(de)))
    costD = 1 + np.bincount(row, weights=drc, minlength=count).astype(np.int64)
    changed = np.bincount(row, weights=((ds != 0) | (de != 0)).astype(np.int64), minlength=count)
    rep = sameR & (changed == 0)
    T = np.where(R == 0, _T_ZERO, np.where(rep, _T_REPEAT,
                                           np.where(sameR & (costD < costL), _T_DELTA, _T_LITERAL))).astype(np.int8)
    cost = np.where((T == _T_ZERO) | (T == _T_REPEAT), 1, np.where(T == _T_DELTA, costD, costL)).astype(np.int64)
    lcost = np.where(R == 0, 1, costL)
    bstart, bend, Tf = _split_blocks(T, cost, lcost, first_abs_line, max_payload, max_lines)
    items, item_end = _group_items(Tf, bstart)
    itype = Tf[items]
    lineD, lineL = Tf == _T_DELTA, Tf == _T_LITERAL
    lsize = np.where(lineD, costD, np.where(lineL, costL, 1))
    isize = lsize[items]
    ioff = np.zeros(items.size + 1, np.int64)
    np.cumsum(isize, out=ioff[1:])
    out = np.zeros(int(ioff[-1]), np.uint8)
    glen = item_end - items
    hdr = np.where(itype == _T_ZERO, C2_ZERO | (glen - 1),
                   np.where(itype == _T_REPEAT, C2_REPEAT | (glen - 1),
                            np.where(itype == _T_DELTA, C2_DELTA, C2_LITERAL)))
    out[ioff[:-1]] = hdr.astype(np.uint8)
    if nr:
        line_at = np.full(count, -1, np.int64)
        line_at[items] = ioff[:-1]
        # run count of LITERAL lines
        li = np.flatnonzero(lineL)
        _put_uv(out, line_at[li] + 1, R[li])
        base = line_at + 1 + np.where(lineL, _uv_len(R), 0)
        rD, rL = lineD[row], lineL[row]
        rc = np.where(rD, drc, np.where(rL, lrc, 0))
        cc = np.cumsum(rc)
        first_cc = np.zeros(count, np.int64)
        has = R > 0
        first_cc[has] = (cc - rc)[roff[:-1][has]]
        at = base[row] + (cc - rc) - first_cc[row]
        k = np.flatnonzero(rL)
        if k.size:
            _put_uv(out, at[k], gap[k])
            _put_uv(out, at[k] + _uv_len(gap[k]), length[k])
        k = np.flatnonzero(rD & small)
        if k.size:
            out[at[k]] = (((ds[k] & 0xF) << 4) | (de[k] & 0xF)).astype(np.uint8)
        k = np.flatnonzero(rD & ~small)
        if k.size:
            out[at[k]] = C2_ESCAPE
            zs, ze = _zz(ds[k]), _zz(de[k])
            _put_uv(out, at[k] + 1, zs)
            _put_uv(out, at[k] + 1 + _uv_len(zs), ze)
    boff = ioff[np.searchsorted(items, bstart)]
    boff_end = np.append(boff[1:], ioff[-1])
    raw = out.tobytes()
    return [LineBlock(first_line=int(first_abs_line + s0), count=int(s1 - s0), nozzles=N, bits_per_pixel=bpp,
                      codec=CODEC_TILE, data=raw[int(b0):int(b1)])
            for s0, s1, b0, b1 in zip(bstart.tolist(), bend.tolist(), boff.tolist(), boff_end.tolist())]


def _read_uv(data: bytes, pos: int, end: int, what: str):
    v = 0
    for b in range(3):
        if pos >= end:
            raise ProtocolError(f"{what}: code stream ends inside a varint at byte {pos}")
        c = data[pos]
        pos += 1
        v |= (c & 0x7F) << (7 * b)
        if not c & 0x80:
            return v, pos
    raise ProtocolError(f"{what}: varint longer than 3 bytes at byte {pos - 3}")


def decode_run_block(block_payload, nozzles: int, bits_per_pixel: int):
    """Reference decoder of a codec-2 block -> (first_line, offsets (count+1,), start, stop) int64 CSR runs.

    ProtocolError naming the byte when the stream is inconsistent (a run outside 0:N, empty, overlapping
    or out of order, missing or extra lines, REPEAT/DELTA first, reserved codes).
    """
    if isinstance(block_payload, LineBlock):
        block_payload = block_payload.payload
    data = bytes(block_payload)
    bpp = _check_bpp(bits_per_pixel)
    if len(data) < BLOCK_HEADER_LEN:
        raise ProtocolError(f"line block: {len(data)} bytes, shorter than its {BLOCK_HEADER_LEN}-byte header")
    first, count, n, b, codec, _ = LineBlock.FMT.unpack_from(data, 0)
    if n != nozzles or b != bpp:
        raise ProtocolError(f"line block at line {first}: coded for {n} nozzles at {b} bpp, the job has "
                            f"{nozzles} nozzles at {bpp} bpp")
    if codec != CODEC_TILE:
        raise ProtocolError(f"line block at line {first}: codec {codec}, this decoder takes codec {CODEC_TILE}")
    if count == 0:
        raise ProtocolError(f"line block at line {first}: count is 0 (a block holds at least one line)")
    what = f"line block at line {first}"
    pos, end = BLOCK_HEADER_LEN, len(data)
    offs = [0]
    S: list[int] = []
    E: list[int] = []
    prev: list[tuple[int, int]] = []
    have_prev = False
    i = 0
    while i < count:
        if pos >= end:
            raise ProtocolError(f"{what}: code stream ends after {i} of {count} lines")
        h = data[pos]
        pos += 1
        if h < 0x80:
            m = (h & 0x3F) + 1
            if i + m > count:
                raise ProtocolError(f"{what}: run of {m} lines at byte {pos - 1} overruns the block's {count} lines")
            if h < 0x40:
                if not have_prev:
                    raise ProtocolError(f"{what}: REPEAT at byte {pos - 1} with no previous line in this block")
            else:
                prev = []
            have_prev = True
            for _ in range(m):
                for s_, e_ in prev:
                    S.append(s_)
                    E.append(e_)
                offs.append(len(S))
            i += m
            continue
        cur = []
        if h == C2_DELTA:
            if not have_prev:
                raise ProtocolError(f"{what}: DELTA at byte {pos - 1} with no previous line in this block")
            for s_, e_ in prev:
                if pos >= end:
                    raise ProtocolError(f"{what}: code stream ends inside line {first + i}")
                c = data[pos]
                pos += 1
                if c == C2_ESCAPE:
                    zs, pos = _read_uv(data, pos, end, what)
                    ze, pos = _read_uv(data, pos, end, what)
                    d1, d2 = (zs >> 1) ^ -(zs & 1), (ze >> 1) ^ -(ze & 1)
                else:
                    d1, d2 = c >> 4, c & 15
                    if d1 == 8 or d2 == 8:
                        raise ProtocolError(f"{what}: reserved delta byte 0x{c:02x} at byte {pos - 1}")
                    d1 -= (d1 & 8) << 1
                    d2 -= (d2 & 8) << 1
                cur.append((s_ + d1, e_ + d2))
        elif h == C2_LITERAL:
            nruns, pos = _read_uv(data, pos, end, what)
            x = 0
            for _ in range(nruns):
                g, pos = _read_uv(data, pos, end, what)
                ln, pos = _read_uv(data, pos, end, what)
                cur.append((x + g, x + g + ln))
                x += g + ln
        else:
            raise ProtocolError(f"{what}: unknown line code 0x{h:02x} at byte {pos - 1}")
        x = 0
        for s_, e_ in cur:
            if s_ < x or e_ <= s_ or e_ > nozzles:
                raise ProtocolError(f"{what}: line {first + i} has run {s_}:{e_}, empty, outside 0:{nozzles}, "
                                    f"or overlapping the run before it (byte {pos})")
            x = e_
            S.append(s_)
            E.append(e_)
        offs.append(len(S))
        prev = cur
        have_prev = True
        i += 1
    if pos != end:
        raise ProtocolError(f"{what}: {end - pos} bytes left after its {count} lines")
    return first, np.array(offs, np.int64), np.array(S, np.int64), np.array(E, np.int64)


def levels_from_tile(tile: np.ndarray, first_abs_line: int, offsets, start, stop) -> np.ndarray:
    """What a codec-2 driver fires: uint8 (count, N), line i = ``tile[(first_abs_line+i) mod P]`` on its runs,
    0 elsewhere (floor modulo: also right for negative lines)."""
    t = np.asarray(tile)
    P_, N = t.shape
    offsets = np.asarray(offsets, np.int64)
    count = offsets.shape[0] - 1
    nb = int(offsets[-1] - offsets[0])
    if nb == 0:
        return np.zeros((count, N), np.uint8)
    rows = np.repeat(np.arange(count, dtype=np.int64), np.diff(offsets))
    st = np.asarray(start, np.int64)[int(offsets[0]):int(offsets[-1])]
    sp = np.asarray(stop, np.int64)[int(offsets[0]):int(offsets[-1])]
    bounds = np.empty(2 * nb + 2, np.int64)
    bounds[0] = 0
    bounds[1:-1:2] = rows * N + st
    bounds[2:-1:2] = rows * N + sp
    bounds[-1] = count * N
    vals = np.zeros(2 * nb + 1, np.uint8)
    vals[1::2] = 255
    mask = np.repeat(vals, np.diff(bounds)).reshape(count, N)
    return np.bitwise_and(mask, t[(first_abs_line + np.arange(count, dtype=np.int64)) % P_], out=mask)


def decode_block(block_payload, nozzles: int, bits_per_pixel: int, tile: np.ndarray | None = None) -> np.ndarray:
    """Driver side, any codec: a LINES payload -> levels uint8 (count, nozzles). Codec 2 needs the tile."""
    if isinstance(block_payload, LineBlock):
        block_payload = block_payload.payload
    data = bytes(block_payload)
    if len(data) >= BLOCK_HEADER_LEN and data[9] == CODEC_TILE:
        if tile is None:
            raise ProtocolError(f"line block at line {struct.unpack_from('<i', data)[0]}: codec 2 needs a tile; "
                                f"the job was configured without one")
        if tile.shape[1] != nozzles:
            raise ProtocolError(f"tile has {tile.shape[1]} nozzles, the job {nozzles}")
        first, offs, st, sp = decode_run_block(data, nozzles, bits_per_pixel)
        return levels_from_tile(tile, first, offs, st, sp)
    return decode_line_block(data, nozzles, bits_per_pixel)
