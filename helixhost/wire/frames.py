"""Frames of the driver wire protocol: sync, header check, payload, CRC-32 (``firmware_protocol/PROTOCOL.md``).

:func:`encode` turns a message into one frame; :class:`FrameDecoder` turns any byte stream into messages,
never raises and resynchronises at the next good frame. The message formats are in :mod:`.messages`.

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
"""
from __future__ import annotations

import struct
import zlib

from .messages import (BadMessage, FLAG_SEQUENCED, HEADER_LEN, LineBlock, MAX_PAYLOAD, Message, OVERHEAD,
    ProtocolError, SYNC, TRAILER_LEN, _CRC, _REGISTRY)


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
