"""Host codec: frames, decoder robustness (hypothesis), line compression round trips."""
from __future__ import annotations

import pickle
import zlib

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st, HealthCheck

from helixhost import protocol as P

MESSAGES = [
    P.Hello(nonce=5), P.Configure(job_id=3, first_line=-10, last_line=99, lines_per_rev=7154, nozzles=860,
                                  bits_per_pixel=2, seq=9),
    P.StopAt(line=1234, seq=65535), P.Abort(job_id=1, through_seq=77), P.Heartbeat(host_ms=99),
    P.HelloReply(buffer_lines=10, buffer_bytes=1 << 20, nonce=5, next_seq=3, firmware="fw"),
    P.Status(state=P.State.UNDERRUN, faults=P.Fault.UNDERRUN, job_id=3, last_fired=50, ack=12),
    P.Error(code=P.ErrorCode.BAD_BLOCK, ref_seq=4, ref_type=3, text="bad"),
]


def _block():
    lv = np.zeros((40, 50), np.uint8)
    lv[5:30, 10:40] = 2
    lv[12, 3] = 3
    return P.encode_line_blocks(1000, lv, 2)[0]


@pytest.mark.parametrize("msg", MESSAGES + [_block()], ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    frame = P.encode(msg)
    assert frame[:2] == P.SYNC and len(frame) == P.frame_len(msg)
    out = P.FrameDecoder().feed(frame)
    exp = msg if msg.SEQUENCED else __import__("dataclasses").replace(msg, seq=0)
    assert out == [exp]


def test_encode_rejects_out_of_range_field():
    with pytest.raises(P.ProtocolError, match="out of range"):
        P.encode(P.StopAt(line=2 ** 40))
    with pytest.raises(P.ProtocolError):
        P.encode("not a message")


def test_header_check_catches_every_single_bit_error():
    """hcrc is the low 16 bits of CRC-32 over 8 header bytes; CRC is affine, so checking the syndrome of
    every single-bit error on one header proves it for all headers."""
    base = bytes(8)
    c0 = zlib.crc32(base)
    for k in range(64):
        e = bytearray(base)
        e[k // 8] ^= 1 << (k % 8)
        assert (zlib.crc32(bytes(e)) ^ c0) & 0xFFFF != 0


_frames = st.sampled_from([P.encode(m) for m in MESSAGES] + [P.encode(_block(), seq=4)])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_frames, st.data())
def test_every_single_bit_error_is_caught_and_decoder_resyncs(frame, data):
    bit = data.draw(st.integers(0, len(frame) * 8 - 1))
    bad = bytearray(frame)
    bad[bit // 8] ^= 1 << (bit % 8)
    good = P.encode(P.Heartbeat(host_ms=4242))
    dec = P.FrameDecoder()
    out = dec.feed(bytes(bad) + good * 3)
    out += dec.feed(good * 700)     # enough bytes to complete any frame a corrupted len asked for
    assert all(m == P.Heartbeat(host_ms=4242) for m in out), out[:3]
    assert len(out) >= 700 + 2      # at most the frame(s) swallowed as a corrupt frame's tail are lost
    assert dec.stats["bad_messages"] == 0
    if bit >= 16:                    # the sync itself was intact: the bad frame was seen and rejected
        # by the check covering the flipped bit: the header's CRC-16 (sync excluded) or the frame's CRC-32
        kind = "header_errors" if bit < P.HEADER_LEN * 8 else "crc_errors"
        assert dec.stats[kind] >= 1, (bit, dec.stats)
    else:                            # sync broken: its bytes are skipped while hunting for the next sync
        assert dec.stats["skipped"] >= 1, (bit, dec.stats)


@settings(max_examples=200, deadline=None)
@given(_frames, st.data())
def test_every_truncation_is_caught_and_decoder_resyncs(frame, data):
    cut = data.draw(st.integers(0, len(frame) - 1))
    good = P.encode(P.Heartbeat(host_ms=7))
    dec = P.FrameDecoder()
    out = dec.feed(frame[:cut] + good)
    out += dec.feed(good * 800)
    assert out and all(m == P.Heartbeat(host_ms=7) for m in out)
    assert len(out) >= 800      # the first good frame may be eaten as the truncated frame's tail, no more


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400), st.integers(1, 64))
def test_decoder_never_raises_on_garbage_and_split_feeds(junk, step):
    good = P.encode(P.StopAt(line=5, seq=1))
    stream = junk + good + junk[:7] + good * 400
    dec = P.FrameDecoder()
    out = []
    for i in range(0, len(stream), step):
        # the parser itself (feed() would swallow its exceptions into a dropped buffer: a bug would hide)
        dec._feed(stream[i:i + step], out)
    # random junk cannot pass a CRC-16 header and a CRC-32: nothing but the good frames comes out
    assert all(m == P.StopAt(line=5, seq=1) for m in out), out[:3]
    # the frame right after the junk may be eaten as the tail of a junk "frame", none of the 400 after it
    assert 400 <= len(out) <= 401, len(out)


def test_bad_message_for_intact_frame_of_wrong_length():
    good_payload = P.StopAt(line=1)._pack() + b"\x00"
    head = bytes([P.StopAt.TYPE, 1, 2, 0, 0, 0, len(good_payload), 0])
    body = head + (zlib.crc32(head) & 0xFFFF).to_bytes(2, "little") + good_payload
    frame = P.SYNC + body + zlib.crc32(body).to_bytes(4, "little")
    out = P.FrameDecoder().feed(frame)
    assert len(out) == 1 and isinstance(out[0], P.BadMessage) and "payload" in out[0].reason


# ---------------------------------------------------------------------------- line codec
@pytest.mark.parametrize("bpp", [1, 2, 4])
@pytest.mark.parametrize("N", [1, 7, 32, 33, 860])
def test_pack_unpack(bpp, N):
    rng = np.random.default_rng(N * bpp)
    lv = rng.integers(0, 1 << bpp, (9, N)).astype(np.uint8)
    p = P.pack_lines(lv, bpp)
    assert p.shape == (9, P.line_bytes(N, bpp)) and p.shape[1] % 4 == 0
    assert (P.unpack_lines(p, N, bpp) == lv).all()
    # reference bit layout: nozzle j at bit (j*bpp) % 8 of byte j*bpp // 8
    j = N - 1
    assert (((p[:, j * bpp // 8] >> ((j * bpp) % 8)) & ((1 << bpp) - 1)) == lv[:, j]).all()


def _printlike(rng, count, N, bpp):
    lv = np.zeros((count, N), np.uint8)
    top = (1 << bpp) - 1
    for _ in range(4):
        a, b = sorted(rng.integers(0, count, 2))
        c, d = sorted(rng.integers(0, N, 2))
        lv[a:b, c:d] = rng.integers(1, top + 1)
    k = rng.integers(0, count)
    lv[k:k + 20] = (rng.random((len(lv[k:k + 20]), N)) < 0.2) * rng.integers(0, top + 1, (len(lv[k:k + 20]), N))
    return lv.astype(np.uint8)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2 ** 20), st.integers(1, 300), st.integers(1, 700), st.sampled_from([1, 2, 4]),
       st.sampled_from([256, 1024, 4096]))
def test_line_blocks_round_trip(seed, count, N, bpp, max_payload):
    rng = np.random.default_rng(seed)
    lv = _printlike(rng, count, N, bpp)
    if P.line_bytes(N, bpp) + 40 > max_payload - P.BLOCK_HEADER_LEN:
        max_payload = 4096
    blocks = P.encode_line_blocks(500, lv, bpp, max_payload=max_payload)
    assert blocks[0].first_line == 500
    nxt = 500
    out = []
    for b in blocks:
        assert b.first_line == nxt and b.nbytes <= max_payload and b.count <= P.BLOCK_MAX_LINES
        nxt += b.count
        out.append(P.decode_line_block(b.payload, N, bpp))      # each block on its own
        assert pickle.loads(pickle.dumps(b)) == b
    assert nxt == 500 + count
    assert (np.concatenate(out) == lv).all()


def test_empty_lines_cost_about_one_byte_per_64():
    blocks = P.encode_line_blocks(0, np.zeros((4096, 6144), np.uint8), 2)
    assert sum(len(b.data) for b in blocks) <= 4096 // 64 + len(blocks)


def test_compression_of_slowly_changing_lines():
    N = 2048
    lv = np.zeros((2000, N), np.uint8)
    edge = (600 + 200 * np.sin(np.arange(2000) / 100)).astype(int)
    for i, e in enumerate(edge):
        lv[i, 300:e] = 3
    blocks = P.encode_line_blocks(0, lv, 2)
    raw = P.raw_line_bytes(2000, N, 2)
    assert sum(b.nbytes for b in blocks) * 50 < raw


def test_bad_levels_and_shapes_raise_clear_errors():
    with pytest.raises(P.ProtocolError, match="exceeds the 2-bit range"):
        P.encode_line_blocks(0, np.full((3, 8), 4, np.uint8), 2)
    with pytest.raises(P.ProtocolError, match="uint8"):
        P.encode_line_blocks(0, np.zeros((3, 8), np.int32), 2)
    with pytest.raises(P.ProtocolError, match="2-D"):
        P.encode_line_blocks(0, np.zeros(8, np.uint8), 2)
    with pytest.raises(P.ProtocolError, match="bits_per_pixel"):
        P.encode_line_blocks(0, np.zeros((3, 8), np.uint8), 3)
    with pytest.raises(P.ProtocolError, match="raise max_payload"):
        P.encode_line_blocks(0, np.full((2, 6144), 1, np.uint8), 2, max_payload=512)


def test_decode_rejects_inconsistent_blocks():
    b = _block()
    with pytest.raises(P.ProtocolError, match="coded for 50 nozzles"):
        P.decode_line_block(b.payload, 51, 2)
    with pytest.raises(P.ProtocolError):
        P.decode_line_block(b.payload[:-1], 50, 2)
    with pytest.raises(P.ProtocolError, match="left after"):
        P.decode_line_block(b.payload + b"\x40", 50, 2)
    bad = bytearray(b.payload)
    bad[P.BLOCK_HEADER_LEN] = 0x00          # REPEAT as the first code: not self-contained
    with pytest.raises(P.ProtocolError, match="REPEAT"):
        P.decode_line_block(bytes(bad), 50, 2)
