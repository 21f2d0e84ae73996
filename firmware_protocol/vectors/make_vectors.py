#!/usr/bin/env python3
"""Writes every golden vector file in this folder from explicit inputs (PROTOCOL.md section 11).

    python firmware_protocol/vectors/make_vectors.py           # (re)write the files
    python firmware_protocol/vectors/make_vectors.py --check   # exit 1 and name the files that would change

Inputs are literal here (or drawn from a seeded numpy RNG); the bytes come from the reference codec
(``helixhost.protocol``) and the hand-made corrupt streams below, so the files are reproducible byte for byte
and a change of the codec that changes a vector shows up as a diff of these files.
"""
from __future__ import annotations

import argparse
import json
import struct
import sys
import zlib
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from helixhost import protocol as P  # noqa: E402

NONCE = 0x12345678
TILE8 = [[0, 1, 2, 3, 3, 2, 1, 0], [1, 1, 1, 1, 0, 0, 0, 0], [3, 0, 0, 3, 0, 3, 3, 0]]


def dump(obj) -> str:
    return json.dumps(obj, indent=1) + "\n"


def fields_of(m: P.Message) -> dict:
    names = list(m.FIELDS)
    if isinstance(m, P.Configure) and m.extended:
        names += list(m.EXT_FIELDS)
    if m.TEXT is not None:
        names.append(m.TEXT)
    out = {}
    for k in names:
        v = getattr(m, k)
        out[k] = v.hex() if isinstance(v, bytes) else v
    return out


def raw_frame(typ: int, flags: int, seq: int, ack: int, payload: bytes) -> bytes:
    """A frame with any header content (for corrupt and bad-message streams)."""
    head = struct.pack("<BBHHH", typ, flags, seq, ack, len(payload))
    body = head + struct.pack("<H", zlib.crc32(head) & 0xFFFF) + payload
    return P.SYNC + body + struct.pack("<I", zlib.crc32(body))


# ------------------------------------------------------------------------------------------ messages.json
def lines_vector_levels() -> np.ndarray:
    lv = np.zeros((8, 16), np.uint8)
    lv[2:5, 4:9] = 3
    lv[4, 0] = 1
    return lv


def messages() -> dict:
    tile = np.array(TILE8, np.uint8)
    tid = P.tile_id_of(tile, 2)
    tmsgs = P.tile_messages(tid, tile, 2, max_payload=12)
    c2_runs = [[(2, 6)], [(2, 6)], [(3, 7)], [], [(0, 3), (5, 8)], [(0, 3), (6, 8)], [(0, 1), (30, 40)]]
    c2_block = P.encode_run_blocks(100, csr(c2_runs), 40, 2)[0]
    lines_block = P.encode_line_blocks(100, lines_vector_levels(), 2)[0]
    hr = dict(max_payload=16384, buffer_lines=16384, buffer_bytes=8 << 20, max_nozzles=65535, bpp_mask=22,
              nonce=NONCE, next_seq=7)
    V = [
        ("hello", P.Hello(version_major=1, version_minor=0, max_payload=16384, nonce=NONCE), 0, 0, ""),
        ("configure", P.Configure(job_id=42, first_line=0, last_line=43815, lines_per_rev=43816, nozzles=6144,
                                  bits_per_pixel=2), 0, 0, ""),
        ("stop_at", P.StopAt(line=21908), 5, 0, ""),
        ("abort", P.Abort(job_id=42, through_seq=9), 0, 0, ""),
        ("heartbeat", P.Heartbeat(host_ms=1000), 0, 0, ""),
        ("hello_reply", P.HelloReply(version_major=1, version_minor=1, codec_mask=6, firmware="helixsim-inkjet 1.1",
                                     **hr), 0, 0, "1.1 driver: codec_mask 6 = codecs 1 and 2"),
        ("status", P.Status(state=1, flags=0, faults=0, job_id=42, last_fired=1999, next_line=2000, buffered_end=3500,
                            stop_line=43815, encoder_line=1999, free_lines=14884, free_bytes=8300000, underruns=0,
                            lines_fired=2000, crc_errors=1, uptime_ms=123456), 0, 12, ""),
        ("status_nak_underrun", P.Status(state=4, flags=1, faults=1, job_id=42, last_fired=2999, next_line=3000,
                                         buffered_end=3000, stop_line=43815, encoder_line=3000, free_lines=16384,
                                         free_bytes=8 << 20, underruns=1, lines_fired=3000, crc_errors=0,
                                         uptime_ms=0), 0, 30,
         "NAK flag: a frame arrived out of order; host retransmits from ack"),
        ("status_reset_notice", P.Status(state=1, flags=2, faults=0, job_id=42, last_fired=2499, next_line=2500,
                                         buffered_end=4000, stop_line=43815, encoder_line=2499, free_lines=14884,
                                         free_bytes=8300000, underruns=0, lines_fired=2500, crc_errors=0,
                                         uptime_ms=654321), 0, 13,
         "RESET flag (1.1): the board resets after this report; last_fired is final (PROTOCOL.md 3, Reboot)"),
        ("error", P.Error(code=4, ref_seq=17, ref_type=3, text="block ends at line 50000, after the job last line "
                                                                "43815"), 0, 0, ""),
        ("lines", lines_block, 3, 0, ""),
        ("hello_reply_v1_0", P.HelloReply(version_major=1, version_minor=0, codec_mask=0,
                                          firmware="helixsim-inkjet 1.0", **hr), 0, 7,
         "a 1.0 driver: version 1.0, byte 15 (reserved in 1.0, codec_mask in 1.1) = 0 = codec 1 only: the host sends "
         "no tile messages and no codec 2"),
        ("configure_codec2", P.Configure(job_id=42, first_line=0, last_line=43815, lines_per_rev=43816, nozzles=6144,
                                         bits_per_pixel=2, codec=2, tile_id=0x1234ABCD), 3, 0,
         "1.1 extended form (28 bytes): codec 2 on the tile the driver holds; a 1.0 driver answers Error BAD_MESSAGE "
         "(wrong length)"),
        ("tile_begin", tmsgs[0], 10, 0,
         f"tile {TILE8} (3 rows x 8 nozzles, 2 bpp) packed as 3 lines of 4 bytes; tile_id = protocol.tile_id_of "
         f"(any non-zero id is valid)"),
        ("tile_data", tmsgs[1], 11, 0, "packed bytes 0..3 (4-byte chunks for the vector; real uploads send "
                                       "max_payload-8 per frame)"),
        ("tile_end", tmsgs[-1], 14, 0, None),
        ("tile_status", P.TileStatus(tile_id=tid, period=3, nozzles=8, bits_per_pixel=2, tile_state=2, received=12,
                                     total_bytes=12, capacity=32 << 20), 0, 15, None),
        ("hello_v1_2", P.Hello(version_major=1, version_minor=2, max_payload=16384, nonce=NONCE), 0, 0,
         "a 1.2 host: the same 8 bytes, minor 2 asks a 1.2 driver for the idle STATUS period (PROTOCOL.md 3; "
         "idle_status.json)"),
        ("lines_codec2", c2_block, 15, 0,
         "codec 2, 40 nozzles: lines 100..106 = 2:6 (LITERAL), 2:6 (REPEAT), 3:7 (DELTA), none (ZERO), 0:3+5:8 "
         "(LITERAL), 0:3+6:8 (DELTA), 0:1+30:40 (DELTA with escape); the levels it fires on a 40-nozzle tile: "
         "codec2.json case lines_codec2_vector"),
    ]
    out = []
    for name, m, seq, ack, note in V:
        v = {"name": name, "type": type(m).__name__, "seq": seq if m.SEQUENCED else 0, "ack": ack,
             "fields": fields_of(m), "hex": P.encode(m, seq=seq, ack=ack).hex()}
        if note is not None:
            v["note"] = note
        out.append(v)
    return {"doc": "one golden frame per message type: decode(hex) must give type/seq/ack/fields; encode(fields) "
                   "must give hex", "vectors": out}


# ------------------------------------------------------------------------------------------ lines.json
def lines() -> dict:
    rng = np.random.default_rng(11)
    cases = []

    def case(name, first, lv, bpp, note, host=True):
        lv = np.asarray(lv, np.uint8)
        if host:
            blocks = P.encode_line_blocks(first, lv, bpp)
            assert len(blocks) == 1, name
            payload = blocks[0].payload
        else:
            payload = host_payload_override[name]
        assert np.array_equal(P.decode_line_block(payload, lv.shape[1], bpp), lv), name
        c = {"name": name, "first_line": first, "nozzles": int(lv.shape[1]), "bits_per_pixel": bpp,
             "levels": lv.tolist(), "payload_hex": payload.hex(), "note": note}
        if not host:
            c["encoded_by_host"] = False
        cases.append(c)

    case("empty_lines", 0, np.zeros((100, 32)), 2, "100 empty lines: 2 ZERO codes (64+36)")
    lv = np.zeros((6, 32), np.uint8)
    lv[:, 8:20] = 2
    case("repeat", 10, lv, 2, "one LITERAL line then REPEAT x5")
    lv = np.zeros((4, 32), np.uint8)
    lv[0, 8:20] = 1
    lv[1, 8:21] = 1
    lv[2, 9:21] = 1
    lv[3, 9:22] = 3
    case("delta", 20, lv, 2, "edges move by one nozzle: DELTA lines")
    lv = np.zeros((3, 30), np.uint8)
    lv[1] = 1
    lv[2, 29] = 3
    case("pad_bits", 30, lv, 2, "N=30 at 2 bpp: 60 bits padded to 64 (2 words); pad bits 0")
    case("bpp1", 40, [[1, 1, 0, 0, 1, 1, 1, 1, 0, 1, 1, 0, 1, 0, 0, 0, 1, 0, 0, 1, 1, 0, 1, 1],
                      [0, 0, 1, 0, 1, 0, 1, 1, 0, 0, 1, 0, 1, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 1],
                      [0, 1, 1, 1, 0, 1, 0, 1, 0, 1, 0, 1, 1, 0, 0, 0, 0, 1, 0, 1, 0, 0, 0, 0],
                      [0, 0, 1, 1, 1, 1, 1, 0, 1, 1, 1, 0, 0, 0, 1, 0, 0, 1, 0, 1, 0, 0, 0, 0],
                      [0, 1, 1, 1, 1, 0, 0, 1, 1, 0, 1, 0, 1, 1, 0, 1, 1, 1, 1, 1, 0, 0, 0, 0]], 1, "1 bit per pixel")
    case("bpp4", 50, [[0, 15, 0, 13, 13, 11, 2, 13, 15, 13, 11, 4, 8, 7, 13, 5, 6, 4, 7, 9],
                      [7, 5, 8, 9, 2, 9, 11, 1, 9, 7, 14, 6, 5, 11, 13, 1, 1, 2, 5, 8],
                      [9, 6, 14, 10, 2, 5, 3, 3, 13, 14, 6, 3, 13, 2, 2, 4, 5, 5, 4, 3]], 4, "4 bits per pixel, dense")
    lv = np.zeros((2, 2048), np.uint8)
    lv[:, 2000:2040] = 3
    case("long_skip", 60, lv, 2, "skip of 500 bytes: escape 15 + ext bytes 255, 230")
    # added in 1.1 vectors: copy extensions, negative lines, a skip that ends exactly at W
    case("copy_extension", 70, rng.integers(1, 4, (2, 128)), 2,
         "dense lines of 32 bytes: LITERAL C = 0x0F, copy = 15 + ext byte 17, then 32 literal bytes (a live stream "
         "has thousands of these)")
    case("copy_extension_long", 80, rng.integers(1, 4, (1, 1100)), 2,
         "a dense line of 1100 nozzles (276 bytes, the last one pad): copy = 15 + ext bytes 255, 5 = 275 (255 = add and continue)")
    lv = np.zeros((8, 32), np.uint8)
    lv[2:6, 3:11] = 2
    lv[5, 20] = 1
    case("negative_lines", -5, lv, 2, "absolute lines -5..2 (first_line is a signed i32: fb ff ff ff)")
    lv = np.zeros((2, 16), np.uint8)
    lv[:, 0:2] = 1
    case("skip_ends_at_w", -2, lv, 2,
         "not what the host sends, still valid: line 2 is DELTA with skip 4 = W (C = 0x40) then the end code; "
         "a skip may end exactly at W", host=False)
    # added with the 1.2 errata: the 1-byte-gap merge and the tie rule (PROTOCOL.md 6, Host encoder)
    case("literal_gap_merge", 90, levels_of_bytes([[5, 0, 7, 0, 0, 9, 0, 0], [6, 0, 8, 0, 0, 9, 0, 0],
                                                   [6, 0, 8, 0, 0, 9, 0, 1], [5, 0, 0, 0, 0, 0, 0, 0],
                                                   [3, 0, 0, 0, 0, 0, 0, 0]], 32, 2), 2,
         "packed lines (8 bytes) 05 00 07 00 00 09 00 00 / 06 00 08 00 00 09 00 00 / 06 00 08 00 00 09 00 01 / "
         "05 00.. / 03 00..: line 0 LITERAL C=0x03 (the 1-byte gap at byte 1 is copied: 05 00 07), C=0x21 (the "
         "2-byte gap is skipped); line 1 DELTA C=0x03 over its 1-byte gap (6 bytes, LITERAL 8); line 2 DELTA skip 7 "
         "copy 1 (4 bytes, LITERAL 10); line 3 LITERAL (4 bytes, DELTA 7); line 4: DELTA 80 01 03 00 and LITERAL "
         "81 01 03 00 cost 4 bytes each: a tie is coded LITERAL")
    return {"doc": "line blocks (codec 1): encode_line_blocks(first_line, levels, bpp) must give payload_hex (one "
                   "block) unless encoded_by_host is false; decode_line_block(payload) must give levels. "
                   "multi_block_cases: one encoder call (max_payload 4096, max_lines 2048) over lines given packed "
                   "(section 6 packing, one hex string per line) must give exactly these blocks (PROTOCOL.md 6, "
                   "Host encoder: where blocks are cut)",
            "cases": cases, "multi_block_cases": lines_multi()}


def levels_of_bytes(rows, nozzles: int, bpp: int) -> np.ndarray:
    """Drop levels whose packed lines (section 6) are ``rows`` (bytes, zero-padded to W)."""
    packed = np.zeros((len(rows), P.line_bytes(nozzles, bpp)), np.uint8)
    for i, r in enumerate(rows):
        packed[i, :len(r)] = r
    return P.unpack_lines(packed, nozzles, bpp)


def lines_multi() -> list:
    """Codec-1 cases of several blocks: the budget cut, the 2,048-line cap and the 1-byte charge of empty lines."""
    rng = np.random.default_rng(25)
    N, bpp = 64, 2
    out = []

    def case(name, first, lv, note):
        lv = np.asarray(lv, np.uint8)
        blocks = P.encode_line_blocks(first, lv, bpp)
        assert len(blocks) > 1, name
        got = np.concatenate([P.decode_line_block(b.payload, N, bpp) for b in blocks])
        assert np.array_equal(got, lv), name
        out.append({"name": name, "first_line": first, "nozzles": N, "bits_per_pixel": bpp, "max_payload": 4096,
                    "max_lines": 2048, "lines_hex": [r.tobytes().hex() for r in P.pack_lines(lv, bpp)],
                    "blocks": [{"first_line": b.first_line, "count": b.count, "payload_bytes": b.nbytes,
                                "payload_hex": b.payload.hex()} for b in blocks], "note": note})

    case("budget_cut", 1000, rng.integers(1, 4, (400, N)),
         "400 dense random lines of 16 bytes, each LITERAL (C = 0x0F, ext 01, 16 bytes: 20 bytes with code and end) "
         "or DELTA where that is shorter: the first block takes lines while their coded bytes stay <= 4096 - 12 = "
         "4,084: 204 lines, 4,077 + 12 bytes; the rest (196 lines) is the second block")
    lv = np.zeros((2100, N), np.uint8)
    lv[:, 10:20] = 2
    case("line_cap", -100, lv,
         "2,100 equal lines: LITERAL then REPEAT; the block is cut at 2,048 lines (max_lines); the next block's first "
         "line, a REPEAT in the stream, is coded LITERAL (a block is self-contained)")
    lv = np.zeros((2160, N), np.uint8)
    lv[:150] = rng.integers(1, 4, (150, N))
    lv[2150:] = rng.integers(1, 4, (10, N))
    case("empty_lines_charged", 0, lv,
         "150 dense lines (~3,000 bytes), 2,000 empty lines, 10 dense lines: the cut charges every ZERO line 1 byte "
         "(an upper bound: 64 of them share one code byte), so the first block ends inside the empty run, at line "
         "1,236, where its charge reaches 4,084 bytes while it sends 3,015 + 12")
    return out


# skip_ends_at_w: header, LITERAL C=0x01 byte 0x05, end; DELTA C=0x40 (skip 4 = W), end
host_payload_override = {
    "skip_ends_at_w": P.LineBlock(first_line=-2, count=2, nozzles=16, bits_per_pixel=2,
                                  data=bytes([0x81, 0x01, 0x05, 0x00, 0x80, 0x40, 0x00])).payload,
}


# ------------------------------------------------------------------------------------------ codec2.json
def csr(lines_runs):
    offs, S, E = [0], [], []
    for runs in lines_runs:
        for a, b in runs:
            S.append(a)
            E.append(b)
        offs.append(len(S))
    return np.array(offs, np.int64), np.array(S, np.int64), np.array(E, np.int64)


def codec2() -> dict:
    rng = np.random.default_rng(2)
    cases = []

    def case(name, first, runs, tile, bpp, note, payload=None):
        tile = np.asarray(tile, np.uint8)
        N = tile.shape[1]
        if payload is None:
            blocks = P.encode_run_blocks(first, csr(runs), N, bpp)
            assert len(blocks) == 1, name
            payload = blocks[0].payload
        f, o, S, E = P.decode_run_block(payload, N, bpp)
        got = [[[int(S[k]), int(E[k])] for k in range(o[i], o[i + 1])] for i in range(len(o) - 1)]
        want = [[list(r) for r in line] for line in runs]
        assert f == first and got == want, (name, got, want)
        lv = P.levels_from_tile(tile, first, o, S, E)
        assert np.array_equal(P.decode_block(payload, N, bpp, tile), lv)
        c = {"name": name, "first_line": first, "nozzles": N, "bits_per_pixel": bpp, "tile": tile.tolist(),
             "tile_id": P.tile_id_of(tile, bpp), "runs": want, "payload_hex": bytes(payload).hex(),
             "rows": [int((first + i) % tile.shape[0]) for i in range(len(runs))], "levels": lv.tolist(),
             "note": note}
        if payload is not None and name in HAND_MADE:
            c["encoded_by_host"] = False
        cases.append(c)

    case("levels_tile8", 100, [[(0, 8)], [(2, 6)], [(2, 6)], [], [(0, 1), (4, 8)], [(1, 2), (5, 8)]], TILE8, 2,
         "the 3 x 8 tile of messages.json tile_begin: line A fires tile[A mod 3] on its runs (rows 1, 2, 0, ...)")
    case("negative_lines", -4, [[(0, 8)], [(0, 8)], [(0, 8)], [(0, 8)], [(0, 8)], [(0, 8)]], TILE8, 2,
         "absolute lines -4..1, full coverage: rows by floor modulo: -4 mod 3 = 2, -3 -> 0, -2 -> 1, -1 -> 2, 0, 1")
    tile40 = rng.integers(0, 4, (5, 40))
    case("lines_codec2_vector", 100, [[(2, 6)], [(2, 6)], [(3, 7)], [], [(0, 3), (5, 8)], [(0, 3), (6, 8)],
                                      [(0, 1), (30, 40)]], tile40, 2,
         "the runs of messages.json lines_codec2 (same payload) on a 5 x 40 tile (seeded): the levels it fires")
    case("bpp1_escape", 7, [[(0, 3)], [(0, 3)], [(20, 30)], [(21, 30)]], rng.integers(0, 2, (4, 30)), 1,
         "1 bpp, a jump of 20 nozzles (DELTA escape 0x88 with zigzag uvarints, or LITERAL)")
    case("touching_runs", 0, [[(0, 3), (3, 8)]], TILE8, 2,
         "hand-made: gap 0 after the first run (runs touch): valid, fires like 0:8; the host merges such runs",
         payload=P.LineBlock(first_line=0, count=1, nozzles=8, bits_per_pixel=2, codec=2,
                             data=bytes([0x81, 0x02, 0x00, 0x03, 0x00, 0x05])).payload)
    case("non_canonical_uvarint", 0, [[(1, 4)]], TILE8, 2,
         "hand-made: run count 1 as 81 00, gap 1 as 81 80 00 (over-long uvarints within 3 bytes are accepted)",
         payload=P.LineBlock(first_line=0, count=1, nozzles=8, bits_per_pixel=2, codec=2,
                             data=bytes([0x81, 0x81, 0x00, 0x81, 0x80, 0x00, 0x03])).payload)
    return {"doc": "line blocks (codec 2) with the tile they decode against: decode(payload) must give runs; the "
                   "driver fires levels (line i = tile[rows[i]] on its runs, 0 elsewhere); encode_run_blocks("
                   "first_line, runs) must give payload_hex unless encoded_by_host is false. multi_block_cases: one "
                   "encoder call (max_payload 4096, max_lines 2048) over the runs given as text ('s:e s:e' per line, "
                   "'' = no coverage) must give exactly these blocks (PROTOCOL.md 6b, where blocks are cut)",
            "cases": cases, "multi_block_cases": codec2_multi()}


def codec2_multi() -> list:
    rng = np.random.default_rng(26)
    N, bpp = 256, 2
    K = 5000
    lines_runs = []
    a, b, c, d = 20, 60, 120, 180
    for k in range(K):
        if 2500 <= k < 2600 or k >= 3000:
            lines_runs.append([])
            continue
        a, b, c, d = (int(np.clip(v + rng.integers(-3, 4), lo, hi))
                      for v, lo, hi in ((a, 1, 40), (b, 45, 100), (c, 105, 150), (d, 155, 255)))
        lines_runs.append([(a, b), (c, d)])
    blocks = P.encode_run_blocks(0, csr(lines_runs), N, bpp)
    assert len(blocks) > 1
    got = []
    for bl in blocks:
        f, o, S, E = P.decode_run_block(bl.payload, N, bpp)
        got += [[(int(S[k]), int(E[k])) for k in range(o[i], o[i + 1])] for i in range(len(o) - 1)]
    assert got == lines_runs
    return [{"name": "budget_and_line_cap", "first_line": 0, "nozzles": N, "bits_per_pixel": bpp, "max_payload": 4096,
             "max_lines": 2048, "runs_text": [" ".join(f"{s_}:{e_}" for s_, e_ in r) for r in lines_runs],
             "blocks": [{"first_line": bl.first_line, "count": bl.count, "payload_bytes": bl.nbytes,
                         "payload_hex": bl.payload.hex()} for bl in blocks],
             "note": "3,000 lines of 2 runs whose edges move by -3..3 (DELTA, 3 bytes a line; a line where nothing "
                     "moved is REPEAT), lines 2500..2599 and 3000..4999 without coverage (ZERO, charged 1 byte each): "
                     "the first two blocks are cut where the charged bytes would pass 4,084, the third at 2,048 "
                     "lines"}]


HAND_MADE = {"touching_runs", "non_canonical_uvarint"}


# ------------------------------------------------------------------------------------------ bad_blocks.json
def bad_blocks() -> dict:
    def blk(codec, data, count, nozzles=16, bpp=2, first=0, hdr_nozzles=None):
        return P.LineBlock(first_line=first, count=count, nozzles=hdr_nozzles or nozzles, bits_per_pixel=bpp,
                           codec=codec, data=bytes(data)).payload
    C1, C2 = P.CODEC_DRLE, P.CODEC_TILE
    B = [
        # codec 1 (N = 16 at 2 bpp: W = 4 bytes)
        ("c1_count_zero", C1, 16, blk(C1, b"", 0), "count 0: an empty block"),
        ("c1_repeat_first", C1, 16, blk(C1, [0x00], 1), "REPEAT as the first code"),
        ("c1_delta_first", C1, 16, blk(C1, [0x80, 0x00], 1), "DELTA as the first code"),
        ("c1_reserved_code", C1, 16, blk(C1, [0x82], 1), "reserved line code 0x82"),
        ("c1_zero_overshoot", C1, 16, blk(C1, [0x43], 3), "ZERO run of 4 lines in a 3-line block"),
        ("c1_repeat_overshoot", C1, 16, blk(C1, [0x81, 0x01, 0x05, 0x00, 0x01], 2),
         "LITERAL then REPEAT x2 in a 2-line block"),
        ("c1_copy_past_w", C1, 16, blk(C1, [0x81, 0x05, 1, 2, 3, 4, 5, 0x00], 1), "copy of 5 bytes into a 4-byte line"),
        ("c1_skip_past_w", C1, 16, blk(C1, [0x81, 0x50, 0x00], 1), "skip of 5 bytes in a 4-byte line"),
        ("c1_short_copy", C1, 16, blk(C1, [0x81, 0x04, 1, 2], 1), "copy of 4 bytes, the stream ends after 2"),
        ("c1_no_end_code", C1, 16, blk(C1, [0x81, 0x01, 0x05], 1), "line without its 0x00 end code"),
        ("c1_short_extension", C1, 16, blk(C1, [0x81, 0xF0], 1), "skip escape 15 without its extension byte"),
        ("c1_bytes_left", C1, 16, blk(C1, [0x40, 0x40], 1), "a byte left after count lines"),
        ("c1_lines_missing", C1, 16, blk(C1, [0x40], 2), "stream ends after 1 of 2 lines"),
        ("c1_pad_bits", C1, 30, blk(C1, [0x81, 0x71, 0xF0, 0x00], 1, nozzles=30),
         "N = 30 at 2 bpp: byte 7 = 0xF0 sets the pad bits of nozzles 30, 31"),
        ("c1_wrong_nozzles", C1, 16, blk(C1, [0x40], 1, hdr_nozzles=17), "block coded for 17 nozzles, the job has 16"),
        # codec 2 (N = 16)
        ("c2_count_zero", C2, 16, blk(C2, b"", 0), "count 0: an empty block"),
        ("c2_repeat_first", C2, 16, blk(C2, [0x00], 1), "REPEAT as the first code"),
        ("c2_delta_first", C2, 16, blk(C2, [0x80], 1), "DELTA as the first code"),
        ("c2_reserved_code", C2, 16, blk(C2, [0x82], 1), "reserved line code 0x82"),
        ("c2_zero_overshoot", C2, 16, blk(C2, [0x41], 1), "ZERO run of 2 lines in a 1-line block"),
        ("c2_empty_run", C2, 16, blk(C2, [0x81, 0x01, 0x02, 0x00], 1), "LITERAL run of length 0"),
        ("c2_run_past_n", C2, 16, blk(C2, [0x81, 0x01, 0x0C, 0x05], 1), "run 12:17 past N = 16"),
        ("c2_delta_overlap", C2, 16, blk(C2, [0x81, 0x02, 0x00, 0x03, 0x02, 0x03, 0x80, 0x00, 0xD0], 2),
         "runs 0:3, 5:8, then DELTA moves the second start by -3: 2:8 overlaps 0:3"),
        ("c2_delta_reversed", C2, 16, blk(C2, [0x81, 0x01, 0x02, 0x04, 0x80, 0x7C], 2),
         "run 2:6, then DELTA start +7, stop -4: 9:2 is reversed"),
        ("c2_delta_reserved_nibble", C2, 16, blk(C2, [0x81, 0x01, 0x02, 0x04, 0x80, 0x18], 2),
         "DELTA run byte 0x18: a nibble 0x8 other than the escape 0x88"),
        ("c2_uvarint_too_long", C2, 16, blk(C2, [0x81, 0x81, 0x80, 0x80, 0x00, 0x00, 0x01], 1),
         "a uvarint of 4 bytes (at most 3)"),
        ("c2_short_stream", C2, 16, blk(C2, [0x81, 0x02, 0x00, 0x03], 1), "2 runs announced, the stream ends in the first"),
        ("c2_bytes_left", C2, 16, blk(C2, [0x40, 0x00], 1), "a byte left after count lines"),
        ("c2_wrong_nozzles", C2, 16, blk(C2, [0x40], 1, hdr_nozzles=17), "block coded for 17 nozzles, the job has 16"),
        # added with the 1.2 errata: a codec neither 1 nor 2 (PROTOCOL.md 5, LINES)
        ("codec3_unknown", 3, 16, blk(3, [0x40], 1), "LINES byte 9 codec = 3 (only 1 and 2 exist): refused whatever "
                                                     "follows, in a codec-1 or a codec-2 job"),
    ]
    out = []
    for name, codec, N, payload, why in B:
        try:
            if codec == C1:
                P.decode_line_block(payload, N, 2)
            elif codec == C2:
                P.decode_run_block(payload, N, 2)
            else:
                P.decode_block(payload, N, 2, np.ones((3, N), np.uint8))
        except P.ProtocolError:
            pass
        else:
            raise AssertionError(f"bad block {name} decodes")
        out.append({"name": name, "codec": codec, "nozzles": N, "bits_per_pixel": 2, "payload_hex": payload.hex(),
                    "reason": why})
    return {"doc": "LINES payloads (block header + code stream) that every decoder must refuse (driver: ERROR "
                   "BAD_BLOCK, fault BAD_DATA) for a job of nozzles at bits_per_pixel (codec 2: any tile of that "
                   "shape)", "blocks": out}


# ------------------------------------------------------------------------------------------ bad_frames.json
def bad_frames() -> dict:
    stop = bytearray(P.encode(P.StopAt(line=99), seq=4))
    hb = P.encode(P.Heartbeat(host_ms=7))
    bad_crc = bytearray(stop)
    bad_crc[14] ^= 0x04                      # payload bit flip
    bad_hdr = bytearray(stop)
    bad_hdr[8] ^= 0x01                       # len 4 -> 5
    S = [
        ("bad_crc", bytes(bad_crc) + hb, "payload bit flip: frame dropped (crc_errors+1), next frame decoded"),
        ("bad_header", bytes(bad_hdr) + hb, "len bit flip: header check fails at once, resync"),
        ("truncated", bytes(stop[:9]) + hb,
         "frame cut inside its header: the 12 bytes at its sync include the next frame's first bytes, so its header "
         "check fails (header_errors+1); resync at the next sync"),
        ("truncated_payload", bytes(stop[:17]) + hb + hb,
         "frame cut in its CRC: the next bytes are taken as its tail, CRC fails, resync finds both frames"),
        ("garbage_before_sync", bytes.fromhex("00ffa5a55a00a5") + hb, "noise, a false sync, then a frame"),
        ("unknown_type", raw_frame(0x7E, 0, 0, 0, b"") + hb,
         "intact frame of an unknown type: reported as BadMessage (driver answers Error BAD_MESSAGE)"),
        # added: the too_long counter, its order after hcrc, and skipped bytes
        ("too_long", raw_frame(0x03, 1, 0, 0, b"")[:8] + struct.pack("<H", P.MAX_PAYLOAD + 1) +
         struct.pack("<H", zlib.crc32(bytes([3, 1, 0, 0, 0, 0]) + struct.pack("<H", P.MAX_PAYLOAD + 1)) & 0xFFFF) + hb,
         "a good header announcing 16385 bytes: too_long+1 (not header_errors), resync at once"),
        ("short_payload", raw_frame(0x04, 1, 0, 0, b"\x01\x00") + hb,
         "intact StopAt frame with a 2-byte payload (its fixed part is 4): BadMessage, not a link error"),
        ("reserved_nonzero", raw_frame(0x05, 0, 0, 0, struct.pack("<IHH", 0, 0, 1)) + hb,
         "intact Abort with reserved bytes 6-7 = 1: BadMessage (the driver refuses non-zero reserved fields)"),
        # added with the 1.2 errata: what `bytes` counts, header flags in driver frames
        ("partial_tail", hb + bytes(stop[:7]),
         "a frame, then 7 bytes of the next one: bytes counts every byte fed (23), also the 7 still held waiting for "
         "the rest; frames + skipped count only what was decided"),
        ("driver_flags_bit1", raw_frame(0x82, 0x02, 0, 3, bytes(52)) + hb,
         "an intact STATUS frame (driver->host) with header flags 0x02: a bad message in either direction (header "
         "flags are never reserved-and-ignored, section 2); the host drops it"),
    ]
    out = []
    for name, data, note in S:
        dec = P.FrameDecoder()
        msgs = dec.feed(data)
        exp = []
        for m in msgs:
            if isinstance(m, P.BadMessage):
                exp.append({"type": "BadMessage", "fields": {"type_id": m.type_id}})
            else:
                exp.append({"type": type(m).__name__, "fields": {k: v for k, v in fields_of(m).items()}})
        out.append({"name": name, "hex": data.hex(), "expect": exp, "stats": dict(dec.stats), "note": note})
    return {"doc": "streams with bad frames: FrameDecoder().feed(bytes) must return exactly expect (never raising) "
                   "and end with exactly these counters (PROTOCOL.md section 2, Receiver)", "streams": out}


# ------------------------------------------------------------------------------------------ driver_errors.json
def driver_errors() -> dict:
    """Frame sequences a host sends and the ERROR the driver answers. Sequenced frames are numbered from 0: a
    driver that has run before expects HelloReply.next_seq, so add it (mod 2^16) and re-encode."""
    cfg = dict(job_id=7, first_line=0, last_line=9999, lines_per_rev=1000, nozzles=16, bits_per_pixel=2)
    ok_block = P.encode_line_blocks(0, np.zeros((10, 16), np.uint8), 2)[0]
    bad_block = P.LineBlock(first_line=0, count=1, nozzles=16, bits_per_pixel=2, data=b"\x82")
    E = P.ErrorCode
    cases = [
        ("unknown_type", [raw_frame(0x7E, 0, 0, 0, b"")], E.BAD_MESSAGE, 0x7E, 0, "2 bad message"),
        ("reserved_nonzero", [P.encode(P.Configure(**cfg, reserved=1), seq=0)], E.BAD_MESSAGE, 0x02, 0,
         "4 reserved fields"),
        ("short_payload", [raw_frame(0x04, 1, 0, 0, b"\x01\x00")], E.BAD_MESSAGE, 0x04, 0, "2 bad message"),
        ("hello_tiny_max_payload", [P.encode(P.Hello(version_minor=1, max_payload=32, nonce=1))], E.BAD_MESSAGE, 0x01, 0,
         "4 HELLO max_payload"),
        ("version", [P.encode(P.Hello(version_major=2, version_minor=0, nonce=2))], E.VERSION, 0x01, 0, "5 HELLO"),
        ("config_nozzles_zero", [P.encode(P.Configure(**{**cfg, "nozzles": 0}), seq=0)], E.BAD_CONFIG, 0x02, 0,
         "5 CONFIGURE invalid"),
        ("config_bpp3", [P.encode(P.Configure(**{**cfg, "bits_per_pixel": 3}), seq=0)], E.BAD_CONFIG, 0x02, 0,
         "5 CONFIGURE invalid"),
        ("config_lines_per_rev_zero", [P.encode(P.Configure(**{**cfg, "lines_per_rev": 0}), seq=0)], E.BAD_CONFIG,
         0x02, 0, "5 CONFIGURE invalid"),
        ("config_last_before_first", [P.encode(P.Configure(**{**cfg, "first_line": 10, "last_line": 9}), seq=0)],
         E.BAD_CONFIG, 0x02, 0, "5 CONFIGURE invalid"),
        ("config_codec2_without_tile", [P.encode(P.Configure(**cfg, codec=2, tile_id=0x7E57AB1E), seq=0)],
         E.BAD_CONFIG, 0x02, 0, "5 CONFIGURE codec 2"),
        ("config_codec3", [P.encode(P.Configure(**cfg, codec=3), seq=0)], E.BAD_CONFIG, 0x02, 0,
         "5 CONFIGURE codec 2"),
        ("lines_no_job", [P.encode(P.Abort()), P.encode(ok_block, seq=0)], E.NO_JOB, 0x03, 0, "5 LINES"),
        ("stop_at_no_job", [P.encode(P.Abort()), P.encode(P.StopAt(line=5), seq=0)], E.NO_JOB, 0x04, 0, "5 STOP_AT"),
        ("bad_block", [P.encode(P.Configure(**cfg), seq=0), P.encode(bad_block, seq=1)], E.BAD_BLOCK, 0x03, 1,
         "6 codec 1"),
        ("lines_after_gap", [P.encode(P.Configure(**cfg), seq=0),
                             P.encode(P.encode_line_blocks(10, np.zeros((5, 16), np.uint8), 2)[0], seq=1)],
         E.OUT_OF_RANGE, 0x03, 1, "5 LINES"),
        ("lines_after_last_line", [P.encode(P.Configure(**{**cfg, "last_line": 9}), seq=0),
                                   P.encode(P.encode_line_blocks(0, np.zeros((15, 16), np.uint8), 2)[0], seq=1)],
         E.OUT_OF_RANGE, 0x03, 1, "5 LINES"),
        ("overrun", [P.encode(P.Configure(**{**cfg, "last_line": 99999}), seq=0),
                     P.encode(P.LineBlock(first_line=0, count=16385, nozzles=16, bits_per_pixel=2,
                                          data=bytes([0x7F] * 256 + [0x40])), seq=1)],
         E.OVERRUN, 0x03, 1, "3 credits (a block of buffer_lines + 1 lines: here 16385 for a 16384-line buffer)"),
        ("tile_id_zero", [P.encode(P.TileBegin(tile_id=0, period=3, nozzles=8, bits_per_pixel=2, total_bytes=12),
                                   seq=0)], E.BAD_TILE, 0x07, 0, "5 TILE_BEGIN"),
        ("tile_period_zero", [P.encode(P.TileBegin(tile_id=5, period=0, nozzles=8, bits_per_pixel=2, total_bytes=0),
                                       seq=0)], E.BAD_TILE, 0x07, 0, "5 TILE_BEGIN"),
        ("tile_data_without_begin", [P.encode(P.TileData(tile_id=0x0BADF00D, offset=0, data=b"\0\0\0\0"), seq=0)],
         E.BAD_TILE, 0x08, 0, "5 TILE_DATA"),
        ("tile_crc_mismatch", [P.encode(P.TileBegin(tile_id=6, period=1, nozzles=16, bits_per_pixel=2, total_bytes=4,
                                                    crc=1), seq=0),
                               P.encode(P.TileData(tile_id=6, offset=0, data=b"\1\2\3\4"), seq=1),
                               P.encode(P.TileEnd(tile_id=6), seq=2)], E.BAD_TILE, 0x09, 2, "5 TILE_END"),
        ("abort_other_job", [P.encode(P.Configure(**cfg), seq=0), P.encode(P.Abort(job_id=8, through_seq=1))],
         E.NO_JOB, 0x05, 0, "4 ABORT"),
        # added with the 1.2 errata
        ("lines_codec3", [P.encode(P.Configure(**cfg), seq=0),
                          P.encode(P.LineBlock(first_line=0, count=1, nozzles=16, bits_per_pixel=2, codec=3,
                                               data=b"\x40"), seq=1)], E.BAD_BLOCK, 0x03, 1,
         "5 LINES (a codec other than 1 or 2: BAD_BLOCK, fault BAD_DATA)"),
        ("configure_codec1_with_tile", [P.encode(P.Configure(**cfg, codec=1, tile_id=0x1234ABCD), seq=0),
                                        P.encode(P.encode_run_blocks(0, csr([[(0, 4)]]), 16, 2)[0], seq=1)],
         E.BAD_BLOCK, 0x03, 1,
         "4 CONFIGURE (28 bytes, codec 1, tile_id != 0: a codec-1 job, tile_id not checked, no tile needed; its "
         "codec-2 block is BAD_BLOCK)"),
        ("heartbeat_flags_bit1", [raw_frame(0x06, 0x02, 0, 0, struct.pack("<I", 5))], E.BAD_MESSAGE, 0x06, 0,
         "2 header flags (bits 1-7 set: a bad message)"),
        ("abort_discards_through_seq", [P.encode(P.Configure(**cfg), seq=0), P.encode(P.Abort(through_seq=2)),
                                        P.encode(ok_block, seq=1), P.encode(P.StopAt(line=5), seq=2)],
         E.NO_JOB, 0x04, 2,
         "4 ABORT (LINES seq 1, sent before the abort, is acked and not executed: no NO_JOB for it; STOP_AT seq 2 = "
         "through_seq is executed: NO_JOB)"),
    ]
    out = []
    for name, frames, code, ref_type, ref_seq, section in cases:
        out.append({"name": name, "frames": [f.hex() for f in frames], "error": code,
                    "error_name": E.NAMES[code], "ref_type": ref_type, "ref_seq": ref_seq,
                    "section": section})
    for B in (1000, 100000):
        out.append(overrun_case(B))
    return {"doc": "after HELLO (1.1, nonce any), a driver that receives these frames in order answers exactly one "
                   "ERROR with this code, ref_type and ref_seq. Sequenced frames are numbered from 0: for a driver "
                   "that has run before, add its HelloReply.next_seq (mod 2^16) to the seq of every sequenced frame, "
                   "to ABORT's through_seq and to ref_seq where the ERROR names a sequenced frame, then re-encode the frames (header check and CRC). The arm "
                   "stands still (no line fires). A case with buffer_lines holds for a driver announcing that many "
                   "lines in HelloReply; case overrun is the one for 16,384 lines (the simulated board), "
                   "overrun_rule says how to make it for any other",
            "overrun_rule": "for a driver announcing B = HelloReply.buffer_lines: CONFIGURE job 7, lines 0..9999999, "
                            "1000 lines/rev, 16 nozzles, 2 bpp (seq 0), then LINES blocks of empty lines from line 0 "
                            "in order (seq 1, 2, ...), each of min(65535, lines still to send) lines, B + 1 lines in "
                            "all; a block of c lines is coded as c // 64 bytes 0x7F then, if c % 64 > 0, one byte "
                            "0x40 + c % 64 - 1. Every block fits except the last, which is answered ERROR OVERRUN "
                            "(ref_seq = its seq); cases overrun_buffer_1000 and overrun_buffer_100000 are made so",
            "cases": out}


def overrun_case(B: int) -> dict:
    """driver_errors.json's overrun for a driver of B buffer lines (the overrun_rule of that file)."""
    frames = [P.encode(P.Configure(job_id=7, first_line=0, last_line=9999999, lines_per_rev=1000, nozzles=16,
                                   bits_per_pixel=2), seq=0)]
    sent, seq = 0, 1
    while sent < B + 1:
        c = min(65535, B + 1 - sent)
        data = bytes([0x7F] * (c // 64) + ([0x40 + c % 64 - 1] if c % 64 else []))
        frames.append(P.encode(P.LineBlock(first_line=sent, count=c, nozzles=16, bits_per_pixel=2, data=data),
                               seq=seq))
        sent, seq = sent + c, seq + 1
    return {"name": f"overrun_buffer_{B}", "frames": [f.hex() for f in frames], "error": P.ErrorCode.OVERRUN,
            "error_name": "OVERRUN", "ref_type": 0x03, "ref_seq": seq - 1, "buffer_lines": B,
            "section": "3 credits (overrun_rule)"}


# ------------------------------------------------------------------------------------------ driver_replies.json
def driver_replies() -> dict:
    """Decisions of the text that answer with no ERROR (1.2 errata): which frames follow a HELLO of each version,
    a 28-byte codec-1 CONFIGURE with a tile id, and what the credits charge (PROTOCOL.md 3 Credits, 4, 5)."""
    cfg = dict(job_id=7, first_line=0, last_line=9999, lines_per_rev=1000, nozzles=16, bits_per_pixel=2)
    h12 = P.encode(P.Hello(version_major=1, version_minor=2, nonce=5))
    b10 = P.encode_line_blocks(0, np.zeros((10, 16), np.uint8), 2)[0]
    lv = np.zeros((10, 16), np.uint8)
    lv[:, 3:9] = 2
    b5 = P.encode_line_blocks(5, lv, 2)[0]
    big = P.encode_line_blocks(100, lines_vector_levels(), 2)[0]
    C = [
        ("hello_1_0", [P.encode(P.Hello(version_major=1, version_minor=0, nonce=1))], [{"type": "HelloReply"}], None,
         "a 1.0 host gets HELLO_REPLY only (no TILE_STATUS: a 1.0 host does not know it)"),
        ("hello_1_1", [P.encode(P.Hello(version_major=1, version_minor=1, nonce=1))],
         [{"type": "HelloReply"}, {"type": "TileStatus"}], None,
         "a 1.1 driver answers a 1.1 (or later 1.x) HELLO with HELLO_REPLY then TILE_STATUS"),
        ("hello_1_9", [P.encode(P.Hello(version_major=1, version_minor=9, nonce=1))],
         [{"type": "HelloReply"}, {"type": "TileStatus"}], None,
         "a later minor of the same major is served as the driver's own minor (it answers with its own version)"),
        ("hello_2_0", [P.encode(P.Hello(version_major=2, version_minor=0, nonce=1))],
         [{"type": "HelloReply"}, {"type": "Error", "code": P.ErrorCode.VERSION, "ref_type": 0x01, "ref_seq": 0}],
         None, "another major: HELLO_REPLY (the driver's own version), then ERROR VERSION; no TILE_STATUS (the host "
               "may not know it); state, job and expected unchanged; the idle STATUS period is off (50 ms)"),
        ("configure_codec1_with_tile", [h12, P.encode(P.Configure(**cfg, codec=1, tile_id=0x1234ABCD), seq=0)],
         [{"type": "HelloReply"}, {"type": "TileStatus"}],
         {"state": "ACTIVE", "job_id": 7, "ack": 1, "faults": 0, "used_lines": 0, "used_bytes": 0},
         "a 28-byte CONFIGURE with codec 1 and tile_id != 0 is a valid codec-1 job: no tile is needed, tile_id is "
         "not checked (the host never sends it: it sends the 20-byte form for codec 1)"),
        ("credits_whole_payload", [h12, P.encode(P.Configure(**{**cfg, "first_line": 100}), seq=0),
                                   P.encode(big, seq=1)],
         [{"type": "HelloReply"}, {"type": "TileStatus"}],
         {"state": "ACTIVE", "job_id": 7, "ack": 2, "faults": 0, "used_lines": big.count, "used_bytes": big.nbytes},
         f"a LINES frame is charged len(payload) = 12-byte block header + code stream ({big.nbytes} bytes here), not "
         f"the 16 framing bytes; used_lines = HelloReply.buffer_lines - free_lines, used_bytes = "
         f"HelloReply.buffer_bytes - free_bytes"),
        ("credits_dropped_leading_lines", [h12, P.encode(P.Configure(**cfg), seq=0), P.encode(b10, seq=1),
                                           P.encode(b5, seq=2)],
         [{"type": "HelloReply"}, {"type": "TileStatus"}],
         {"state": "ACTIVE", "job_id": 7, "ack": 3, "faults": 0, "used_lines": 15,
          "used_bytes": b10.nbytes + b5.nbytes},
         f"lines 0..9, then a block of lines 5..14: its 5 leading lines are dropped, it is charged its 5 kept lines "
         f"and its whole payload ({b5.nbytes} bytes)"),
        ("credits_all_dropped", [h12, P.encode(P.Configure(**cfg), seq=0), P.encode(b10, seq=1),
                                 P.encode(b10, seq=2)],
         [{"type": "HelloReply"}, {"type": "TileStatus"}],
         {"state": "ACTIVE", "job_id": 7, "ack": 3, "faults": 0, "used_lines": 10, "used_bytes": b10.nbytes},
         "the same block twice (with a new seq): all its lines are dropped and it is charged nothing"),
    ]
    out = []
    for name, frames, replies, status, note in C:
        c = {"name": name, "frames": [f.hex() for f in frames], "replies": replies}
        if status is not None:
            c["status"] = status
        c["note"] = note
        out.append(c)
    return {"doc": "a driver just powered up (no HELLO yet, expected 0, the arm standing still) that receives these "
                   "frames in order sends exactly these frames other than STATUS, in this order (fields given are "
                   "exact; others are the driver's own), and its STATUS after the last frame is taken reports "
                   "status (state by name, faults as a number; used_lines = HelloReply.buffer_lines - free_lines, "
                   "used_bytes = HelloReply.buffer_bytes - free_bytes)", "cases": out}


# ------------------------------------------------------------------------------------------ idle_status.json
def idle_status() -> dict:
    """Protocol 1.2: the periodic STATUS a driver sends, by its version, the last HELLO's version and its state
    (PROTOCOL.md 3, Idle STATUS period); and the host's periods to match."""
    fast, slow = 50, int(P.IDLE_STATUS_S * 1000)
    idle = {int(s) for s in P.IDLE_STATUS_STATES}
    cases = []
    for drv in ((1, 1), (1, 2)):
        for hello in ((1, 1), (1, 2)):
            for st in sorted(P.State.NAMES):
                slow_ok = drv >= (1, 2) and hello >= (1, 2) and st in idle
                cases.append({"driver": f"{drv[0]}.{drv[1]}", "hello": f"{hello[0]}.{hello[1]}",
                              "state": P.State.NAMES[st], "status_period_ms": slow if slow_ok else fast})
    return {"doc": "protocol 1.2 idle STATUS period: the period of the driver's periodic STATUS (it still sends "
                   "one at once after each poll that took sequenced frames, after HELLO and ABORT, on a NAK and on "
                   "every state change); power-up = no HELLO yet = 50 ms; the host's heartbeat period and "
                   "driver-lost timeout while the driver reports such a state and nothing is unacked",
            "idle_states": [P.State.NAMES[s] for s in sorted(idle)],
            "host": {"heartbeat_ms": 100, "driver_lost_ms": 1000, "idle_heartbeat_ms": slow,
                     "idle_driver_lost_ms": int(P.IDLE_LOST_S * 1000)},
            "cases": cases}


FILES = {"messages.json": messages, "lines.json": lines, "codec2.json": codec2, "bad_blocks.json": bad_blocks,
         "bad_frames.json": bad_frames, "driver_errors.json": driver_errors, "idle_status.json": idle_status,
         "driver_replies.json": driver_replies}


def render() -> dict[str, str]:
    return {name: dump(fn()) for name, fn in FILES.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="compare instead of writing; exit 1 on any difference")
    ap.add_argument("--out", type=Path, default=HERE, help="folder to write (default: this one)")
    a = ap.parse_args(argv)
    diff = []
    for name, text in render().items():
        path = a.out / name
        if a.check:
            if not path.is_file() or path.read_text() != text:
                diff.append(name)
        else:
            path.write_text(text)
    if diff:
        print("vectors differ from make_vectors.py: " + ", ".join(diff) + " (run it without --check, review the "
              "diff and commit it)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
