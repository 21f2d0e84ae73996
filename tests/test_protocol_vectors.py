"""Golden vectors and the message table: the host codec and the simulated driver (which shares the codec)
must agree with firmware_protocol/ byte for byte."""
from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import yaml

from helixhost import protocol as P

FP = Path(__file__).resolve().parents[1] / "firmware_protocol"
TABLE = yaml.safe_load((FP / "messages.yaml").read_text())
VEC = json.loads((FP / "vectors" / "messages.json").read_text())["vectors"]
LINES = json.loads((FP / "vectors" / "lines.json").read_text())["cases"]
BAD = json.loads((FP / "vectors" / "bad_frames.json").read_text())["streams"]
FMT = {"u8": "B", "u16": "H", "u32": "I", "i32": "i"}
BY_NAME = {m["name"]: m for m in TABLE["messages"]}


def table_encode(name: str, fields: dict, seq: int, ack: int) -> bytes:
    """An encoder written from messages.yaml alone (independent of helixhost.protocol)."""
    m = BY_NAME[name]
    ext = m.get("extension")
    use_ext = ext is not None and any(f["name"] in fields for f in ext["fields"])
    payload = bytearray(ext["size"] if use_ext else m["size"])
    for f in m["fields"] + (ext["fields"] if use_ext else []):
        struct.pack_into("<" + FMT[f["type"]], payload, f["offset"], fields[f["name"]])
    if "tail" in m:
        v = fields[m["tail"]["name"]]
        payload += bytes.fromhex(v) if m["tail"]["type"] == "bytes" else v.encode()
    flags = 1 if m["sequenced"] else 0
    head = struct.pack("<BBHHH", int(m["id"], 16), flags, seq, ack, len(payload))
    body = head + struct.pack("<H", zlib.crc32(head) & 0xFFFF) + bytes(payload)
    return bytes([0xA5, 0x5A]) + body + struct.pack("<I", zlib.crc32(body))


def test_table_matches_codec():
    assert {int(m["id"], 16) for m in TABLE["messages"]} == set(P.MESSAGE_TYPES)
    for m in TABLE["messages"]:
        cls = P.MESSAGE_TYPES[int(m["id"], 16)]
        assert cls.__name__ == m["name"] and cls.SEQUENCED == m["sequenced"]
        assert [f["name"] for f in m["fields"]] == list(cls.FIELDS)
        assert cls.FMT.size == m["size"]
        assert m["direction"] == ("host->driver" if cls.TYPE < 0x80 else "driver->host")
    assert TABLE["constants"]["MAX_PAYLOAD"] == P.MAX_PAYLOAD
    assert {k: v for k, v in TABLE["states"].items()} == {v: k for k, v in P.State.NAMES.items()}


def test_every_message_type_has_a_vector():
    assert {v["type"] for v in VEC} == {c.__name__ for c in P.MESSAGE_TYPES.values()}


@pytest.mark.parametrize("v", VEC, ids=lambda v: v["name"])
def test_vector_decode_encode(v):
    frame = bytes.fromhex(v["hex"])
    out = P.FrameDecoder().feed(frame)
    assert len(out) == 1
    m = out[0]
    assert type(m).__name__ == v["type"] and m.seq == v["seq"] and m.ack == v["ack"]
    for k, val in v["fields"].items():
        got = getattr(m, k)
        assert (got.hex() if isinstance(got, bytes) else got) == val, k
    assert P.encode(m) == frame
    assert table_encode(v["type"], v["fields"], v["seq"], v["ack"]) == frame


@pytest.mark.parametrize("c", LINES, ids=lambda c: c["name"])
def test_line_vectors(c):
    lv = np.array(c["levels"], np.uint8)
    if c.get("encoded_by_host", True):
        blocks = P.encode_line_blocks(c["first_line"], lv, c["bits_per_pixel"])
        assert len(blocks) == 1 and blocks[0].payload.hex() == c["payload_hex"]
    dec = P.decode_line_block(bytes.fromhex(c["payload_hex"]), c["nozzles"], c["bits_per_pixel"])
    assert (dec == lv).all()


@pytest.mark.parametrize("s", BAD, ids=lambda s: s["name"])
def test_bad_frame_vectors(s):
    dec = P.FrameDecoder()
    out = dec.feed(bytes.fromhex(s["hex"]))
    assert [type(m).__name__ for m in out] == [e["type"] for e in s["expect"]]
    for m, e in zip(out, s["expect"]):
        for k, val in e["fields"].items():
            assert getattr(m, k) == val
    assert dec.stats == s["stats"]           # every counter, as PROTOCOL.md section 2 defines them


async def test_simulated_driver_answers_the_vectors(tmp_path):
    """The sim takes the golden CONFIGURE and LINES frames off a socket and reports them in a Status."""
    import asyncio
    from helixsim.clock import SimClock, ConstantVelocityEncoder
    from helixsim.inkjet import InkjetSim
    sim = InkjetSim(SimClock(1.0), ConstantVelocityEncoder(0.0, start_turns=-1.0))
    port = await sim.serve_tcp("127.0.0.1", 0)
    r, w = await asyncio.open_connection("127.0.0.1", port)
    try:
        vec = {v["name"]: v for v in VEC}
        lines = P.FrameDecoder().feed(bytes.fromhex(vec["lines"]["hex"]))[0]
        cfg = P.Configure(job_id=9, first_line=100, last_line=200, lines_per_rev=1000, nozzles=16, bits_per_pixel=2)
        w.write(bytes.fromhex(vec["hello"]["hex"]) + P.encode(cfg, seq=0) + P.encode(lines, seq=1))
        await w.drain()
        dec = P.FrameDecoder()
        got = []
        loop = asyncio.get_running_loop()
        t_end = loop.time() + 5
        while loop.time() < t_end:
            got += dec.feed(await asyncio.wait_for(r.read(4096), 5))
            sts = [m for m in got if isinstance(m, P.Status) and m.ack == 2]
            if sts:
                break
        rep = [m for m in got if isinstance(m, P.HelloReply)]
        assert rep and rep[0].nonce == vec["hello"]["fields"]["nonce"]
        assert sts[-1].job_id == 9 and sts[-1].buffered_end == 100 + lines.count
        assert sts[-1].free_bytes == sim.buffer_bytes - lines.nbytes
    finally:
        w.close()
        await sim.close()
