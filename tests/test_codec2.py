"""Codec 2 (protocol 1.1): coverage runs on the driver's drop tile.

The driver computes ``tile[A mod P]`` on covered nozzles and 0 elsewhere; these tests check that this is
exactly what ``FiringPlanner`` produces for real slicer runs (helix-mini: the built-in propeller, a box, a
machine with nozzle-outs and hard seams), that the vectors in firmware_protocol/ hold, and that broken
streams are refused with a ProtocolError, never anything else.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml
from hypothesis import given, settings, strategies as st

from helixhost import builtin
from helixhost import protocol as P
from helixhost.datapath import FiringPlanner
from helixhost.machine import Machine
from helixhost.slicer import HelixSlicer

FP = Path(__file__).resolve().parents[1] / "firmware_protocol"
VEC = {v["name"]: v for v in json.loads((FP / "vectors" / "messages.json").read_text())["vectors"]}


@pytest.fixture(scope="module")
def mini():
    m = Machine.load("helix-mini")
    return m, FiringPlanner(m)


def variant(**changes) -> Machine:
    d = yaml.safe_load(open(Machine.load("helix-mini").source))
    d.update(changes)
    return Machine.from_dict(d, source="<helix-mini variant>")


def driver_levels(blocks, tile, N, bpp):
    """What the driver fires for these blocks, in order; checks they tile the lines without gaps."""
    out, nxt = [], blocks[0].first_line
    for b in blocks:
        assert b.codec == P.CODEC_TILE and b.first_line == nxt
        assert b.nbytes <= P.DEFAULT_PAYLOAD and b.count <= P.BLOCK_MAX_LINES
        wire = P.FrameDecoder().feed(P.encode(b, seq=1))[0]          # through a real frame
        out.append(P.decode_block(wire.payload, N, bpp, tile))
        nxt = b.last_line + 1
    return np.concatenate(out)


def box(m, size=(20.0, 14.0, 6.0)):
    mesh = trimesh.creation.box(extents=size)
    r_mid = 0.5 * (m.r_min_mm + m.r_max_mm)
    mesh.apply_translation([r_mid, 0.0, -mesh.bounds[0, 2]])
    return mesh


def check_revolutions(m, planner, slicer, revs, chunk=4096):
    L, N, bpp = m.lines_per_rev, m.num_nozzles, m.bits_per_pixel
    covered = 0
    for n in revs:
        want = planner.firing(slicer, n)
        runs = slicer.runs(n)
        # whole revolution in one call, and the print loop's chunks (same bytes fired)
        got = driver_levels(P.encode_run_blocks(n * L, runs, N, bpp), planner.tile, N, bpp)
        assert got.shape == want.shape and np.array_equal(got, want), f"revolution {n}"
        parts = []
        for k0 in range(0, L, chunk):
            k1 = min(L, k0 + chunk)
            parts.append(driver_levels(P.encode_run_blocks(n * L + k0, runs, N, bpp, k0, k1), planner.tile, N, bpp))
        assert np.array_equal(np.concatenate(parts), want)
        covered += int(np.count_nonzero(want))
    assert covered > 1000, "the revolutions picked must print something"


def test_propeller_blocks_fire_what_the_planner_fires(mini):
    m, planner = mini
    s = HelixSlicer(builtin.propeller(m), m)
    rr = s.revolutions
    check_revolutions(m, planner, s, [rr[1], rr[len(rr) // 5], rr[len(rr) // 2], rr[-2]])


def test_box_blocks_fire_what_the_planner_fires_and_are_small(mini):
    m, planner = mini
    s = HelixSlicer(box(m), m)
    rr = s.revolutions
    n = rr[len(rr) // 2]
    check_revolutions(m, planner, s, [rr[0], n])
    L, N, bpp = m.lines_per_rev, m.num_nozzles, m.bits_per_pixel
    c2 = sum(b.nbytes for b in P.encode_run_blocks(n * L, s.runs(n), N, bpp))
    c1 = sum(b.nbytes for _, lv in planner.revolution(s, n) for b in P.encode_line_blocks(n * L, lv, bpp))
    # a solid section costs its edges with codec 2, its dither with codec 1
    assert c2 * 10 < c1, (c2, c1)


def test_nozzle_outs_and_hard_seams(mini):
    m = variant(nozzles_out=[3, 200, 431, 600], seam_policy="hard")
    planner = FiringPlanner(m)
    assert not planner.tile[:, [3, 200, 431, 600]].any()
    s = HelixSlicer(box(m, (50.0, 20.0, 4.0)), m)
    rr = s.revolutions
    check_revolutions(m, planner, s, [rr[len(rr) // 2]], chunk=1000)


def test_period_wrap_and_negative_lines():
    """Row = A mod P (floor): a block crossing a period boundary, and negative absolute lines."""
    rng = np.random.default_rng(3)
    N, Pn = 37, 16
    tile = rng.integers(0, 4, (Pn, N)).astype(np.uint8)
    K = 50
    offsets = np.arange(K + 1)
    start = rng.integers(0, 10, K)
    stop = start + rng.integers(1, 20, K)
    for first in (-23, 5, 2 ** 31 - K):
        got = driver_levels(P.encode_run_blocks(first, (offsets, start, stop), N, 2, max_lines=7), tile, N, 2)
        for i in range(K):
            want = np.zeros(N, np.uint8)
            want[start[i]:stop[i]] = tile[(first + i) % Pn, start[i]:stop[i]]
            assert np.array_equal(got[i], want), (first, i)


@st.composite
def csr_runs(draw):
    N = draw(st.integers(1, 300))
    K = draw(st.integers(1, 120))
    offs, S, E = [0], [], []
    mode = draw(st.sampled_from(["jitter", "random"]))
    prev = []
    for _ in range(K):
        if mode == "jitter" and prev and draw(st.booleans()):
            cur = []
            x = 0
            for s, e in prev:
                s2 = max(x, s + draw(st.integers(-9, 9)))
                e2 = min(N, max(s2 + 1, e + draw(st.integers(-9, 9))))
                if s2 < e2 <= N:
                    cur.append((s2, e2))
                    x = e2 + 1
        else:
            cur = []
            x = 0
            for _ in range(draw(st.integers(0, 4))):
                s = x + draw(st.integers(0, 40))
                e = s + draw(st.integers(0, 40))      # empty runs allowed (the slicer may emit them)
                if e > N:
                    break
                cur.append((s, e))
                x = e
        prev = [(s, e) for s, e in cur if e > s]
        for s, e in cur:
            S.append(s)
            E.append(e)
        offs.append(len(S))
    return N, (np.array(offs), np.array(S, np.int64), np.array(E, np.int64))


def dense(N, runs):
    offs, S, E = runs
    cov = np.zeros((len(offs) - 1, N), bool)
    for k in range(len(offs) - 1):
        for i in range(offs[k], offs[k + 1]):
            cov[k, S[i]:E[i]] = True
    return cov


@settings(max_examples=150, deadline=None)
@given(csr_runs(), st.sampled_from([(P.DEFAULT_PAYLOAD, P.BLOCK_MAX_LINES), (40, 9), (64, 3)]))
def test_runs_round_trip(case, limits):
    N, runs = case
    blocks = P.encode_run_blocks(777, runs, N, 2, max_payload=limits[0], max_lines=limits[1])
    cov = np.zeros((0, N), bool)
    for b in blocks:
        first, offs, S, E = P.decode_run_block(b.payload, N, 2)
        assert first == b.first_line and len(offs) == b.count + 1
        assert b.nbytes <= limits[0] and b.count <= limits[1]
        cov = np.vstack([cov, dense(N, (offs, S, E))])
    assert np.array_equal(cov, dense(N, runs))


@settings(max_examples=60, deadline=None)
@given(csr_runs(), st.data())
def test_corrupt_streams_raise_protocol_error_only(case, data):
    N, runs = case
    b = P.encode_run_blocks(0, runs, N, 2)[0]
    raw = bytearray(b.payload)
    cut = data.draw(st.integers(P.BLOCK_HEADER_LEN, len(raw) - 1)) if len(raw) > P.BLOCK_HEADER_LEN else None
    if cut is not None:
        with pytest.raises(P.ProtocolError):
            P.decode_run_block(bytes(raw[:cut]), N, 2)       # every truncation is caught
    i = data.draw(st.integers(0, len(raw) - 1))
    raw[i] ^= 1 << data.draw(st.integers(0, 7))
    try:
        first, offs, S, E = P.decode_run_block(bytes(raw), N, 2)
    except P.ProtocolError:
        return
    # a flip that still decodes (the frame CRC catches it on the wire) must still be a valid run list
    assert np.all((S >= 0) & (E <= N) & (E > S))


def test_encoder_refuses_bad_runs_with_the_line():
    offs = np.array([0, 1, 3])
    with pytest.raises(P.ProtocolError, match="line 1: runs 0:5 and 3:9 overlap"):
        P.encode_run_blocks(0, (offs, np.array([0, 0, 3]), np.array([4, 5, 9])), 10, 2)
    with pytest.raises(P.ProtocolError, match="outside 0:10"):
        P.encode_run_blocks(0, (offs, np.array([0, 0, 6]), np.array([4, 5, 11])), 10, 2)
    with pytest.raises(P.ProtocolError, match="codec 2 needs a tile"):
        P.decode_block(P.encode_run_blocks(0, (offs, np.array([0, 0, 6]), np.array([4, 5, 9])), 10, 2)[0], 10, 2)


def test_vectors_codec2_and_tile():
    v = VEC["lines_codec2"]
    blk = P.FrameDecoder().feed(bytes.fromhex(v["hex"]))[0]
    first, offs, S, E = P.decode_run_block(blk, 40, 2)
    lines = [[(int(a), int(b)) for a, b in zip(S[offs[k]:offs[k + 1]], E[offs[k]:offs[k + 1]])] for k in range(7)]
    assert first == 100 and lines == [[(2, 6)], [(2, 6)], [(3, 7)], [], [(0, 3), (5, 8)], [(0, 3), (6, 8)],
                                      [(0, 1), (30, 40)]]
    re = P.encode_run_blocks(100, (offs, S, E), 40, 2)
    assert len(re) == 1 and P.encode(re[0], seq=v["seq"]).hex() == v["hex"]
    # the tile vectors: 3 x 8 at 2 bpp, uploaded in 4-byte chunks
    tile = np.array([[0, 1, 2, 3, 3, 2, 1, 0], [1, 1, 1, 1, 0, 0, 0, 0], [3, 0, 0, 3, 0, 3, 3, 0]], np.uint8)
    msgs = P.tile_messages(P.tile_id_of(tile, 2), tile, 2, max_payload=12)
    assert P.encode(msgs[0], seq=10).hex() == VEC["tile_begin"]["hex"]
    assert P.encode(msgs[1], seq=11).hex() == VEC["tile_data"]["hex"]
    assert P.encode(msgs[-1], seq=14).hex() == VEC["tile_end"]["hex"]
    data = b"".join(m.data for m in msgs[1:-1])
    assert msgs[0].total_bytes == len(data) == 12
    assert np.array_equal(P.unpack_tile(data, 3, 8, 2), tile)
    # the tile id changes with any level
    t2 = tile.copy()
    t2[2, 7] = 1
    assert P.tile_id_of(t2, 2) != P.tile_id_of(tile, 2)


def test_configure_forms():
    c1 = P.Configure(job_id=1, first_line=0, last_line=9, lines_per_rev=10, nozzles=8)
    assert len(P.encode(c1)) == P.OVERHEAD + 20                       # byte-identical to 1.0
    c2 = P.Configure(job_id=1, first_line=0, last_line=9, lines_per_rev=10, nozzles=8, codec=2, tile_id=5)
    got = P.FrameDecoder().feed(P.encode(c2, seq=3))[0]
    assert len(P.encode(c2)) == P.OVERHEAD + 28 and got.codec == 2 and got.tile_id == 5 and got.seq == 3
    old = P.FrameDecoder().feed(P.encode(c1))[0]
    assert old.codec == P.CODEC_DRLE and old.tile_id == 0
