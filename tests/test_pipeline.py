"""The revolution pipeline: worker processes produce exactly the data path's drop levels, in order."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from helixhost.builtin import propeller
from helixhost.datapath import FiringPlanner
from helixhost.machine import Machine
from helixhost.pipeline import PipelineError, RevolutionPipeline, image_to_levels, levels_to_image
from helixhost.protocol import CODEC_TILE, decode_block, decode_line_block
from helixhost.slicer import HelixSlicer


@pytest.fixture(scope="module")
def mini():
    return Machine.load("helix-mini")


@pytest.fixture(scope="module")
def model(mini):
    return propeller(mini)


def _decode(rev, m):
    parts, line = [], rev.first_line
    for b in rev.blocks:
        assert b.first_line == line, "blocks must be contiguous and in order"
        lv = decode_line_block(b, m.num_nozzles, m.bits_per_pixel)
        assert lv.shape == (b.count, m.num_nozzles)
        parts.append(lv)
        line += b.count
    assert line == rev.end_line
    return np.concatenate(parts)


async def test_revolutions_equal_the_data_path(mini, model, tmp_path):
    pipe = RevolutionPipeline(model, mini, workers=2, lookahead_revs=2, record_dir=tmp_path)
    info = await pipe.start()
    try:
        assert info.lines_per_rev == mini.lines_per_rev and len(info.revolutions) > 3
        slicer = HelixSlicer(model, mini)
        assert info.revolutions == slicer.revolutions
        planner = FiringPlanner(mini)
        mid = info.revolutions.start + len(info.revolutions) // 2
        pipe.seek(mid * mini.lines_per_rev)
        seen = []
        for _ in range(3):
            assert len(pipe._queue) <= 2                      # bounded lookahead
            rev = await pipe.next()
            seen.append(rev.n)
            want = planner.firing(slicer, rev.n)
            got = _decode(rev, mini)
            assert np.array_equal(got, want)
            assert rev.drops == int(np.count_nonzero(want))
            assert rev.preview.dtype == np.uint8 and rev.preview.max() == want.max()
            img = np.asarray(Image.open(tmp_path / "sliced" / f"rev_{rev.n:05d}.png"))
            assert img.shape == (mini.num_nozzles, mini.lines_per_rev)
            assert np.array_equal(image_to_levels(img, mini.bits_per_pixel), want)
        assert seen == [mid, mid + 1, mid + 2]
        assert (tmp_path / "model.stl").is_file()
    finally:
        await pipe.aclose()


async def test_seek_mid_revolution_and_end(mini, model):
    pipe = RevolutionPipeline(model, mini, workers=1, lookahead_revs=1)
    info = await pipe.start()
    try:
        L = mini.lines_per_rev
        n = info.revolutions.stop - 1
        start = n * L + 1234
        pipe.seek(start)
        rev = await pipe.next()
        assert rev.n == n and rev.first_line == start and rev.blocks[0].first_line == start
        full = FiringPlanner(mini).firing(HelixSlicer(model, mini), n)
        assert np.array_equal(_decode(rev, mini), full[1234:])
        assert await pipe.next() is None and pipe.exhausted
        with pytest.raises(PipelineError, match="outside the job"):
            pipe.seek(info.last_line + 5)
    finally:
        await pipe.aclose()


def _decode_tile(rev, m, tile):
    parts, line = [], rev.first_line
    for b in rev.blocks:
        assert b.first_line == line and b.codec == CODEC_TILE, "codec-2 blocks, contiguous and in order"
        parts.append(decode_block(b, m.num_nozzles, m.bits_per_pixel, tile))
        line += b.count
    assert line == rev.end_line
    return np.concatenate(parts)


async def test_codec2_revolutions_fire_the_data_path_and_record_levels(mini, model, tmp_path):
    pipe = RevolutionPipeline(model, mini, workers=1, lookahead_revs=2, record_dir=tmp_path, codec=2)
    info = await pipe.start()
    try:
        slicer, planner = HelixSlicer(model, mini), FiringPlanner(mini)
        mid = info.revolutions.start + len(info.revolutions) // 2
        pipe.seek(mid * mini.lines_per_rev)
        for _ in range(2):
            rev = await pipe.next()
            want = planner.firing(slicer, rev.n)
            assert rev.codec == 2
            assert np.array_equal(_decode_tile(rev, mini, planner.tile), want)
            assert rev.drops == int(np.count_nonzero(want))            # levels exist only for the record
            img = np.asarray(Image.open(tmp_path / "sliced" / f"rev_{rev.n:05d}.png"))
            assert np.array_equal(image_to_levels(img, mini.bits_per_pixel), want)
            # the preview is the coverage: the same cells as the levels' preview would light
            assert rev.preview.shape == (128, min(720, mini.lines_per_rev)) and rev.preview.max() == want.max()
            assert rev.encoded_bytes == sum(b.nbytes for b in rev.blocks) > 0
    finally:
        await pipe.aclose()


async def test_codec2_resume_mid_revolution_without_levels(mini, model):
    pipe = RevolutionPipeline(model, mini, workers=1, lookahead_revs=1, codec=2)
    info = await pipe.start()
    try:
        L = mini.lines_per_rev
        n = info.revolutions.start + len(info.revolutions) // 2
        start = n * L + 1234
        pipe.seek(start)
        rev = await pipe.next()
        assert rev.n == n and rev.first_line == start and rev.blocks[0].first_line == start
        planner = FiringPlanner(mini)
        full = planner.firing(HelixSlicer(model, mini), n)
        assert np.array_equal(_decode_tile(rev, mini, planner.tile), full[1234:])
        off, st, sp = HelixSlicer(model, mini).runs(n)
        assert rev.drops is None                     # no record dir: no levels computed on this path
        assert rev.covered == int((sp[off[1234]:] - st[off[1234]:]).sum()) > 0
        nxt = await pipe.next()
        assert nxt.n == n + 1 and nxt.first_line == (n + 1) * L
    finally:
        await pipe.aclose()


def test_codec_must_be_1_or_2(mini, model):
    with pytest.raises(ValueError, match="codec must be 1"):
        RevolutionPipeline(model, mini, codec=3)


def test_image_format_round_trip():
    rng = np.random.default_rng(1)
    lv = rng.integers(0, 4, size=(50, 20), dtype=np.uint8)
    img = levels_to_image(lv, 2)
    assert img.shape == (20, 50)
    assert img[19 - 3, 7] == 255 - lv[7, 3] * 85             # y = 0 at the outermost nozzle, 0 = white
    assert np.array_equal(image_to_levels(img, 2), lv)


async def test_bad_model_is_a_clear_error(mini, tmp_path):
    bad = tmp_path / "broken.stl"
    bad.write_bytes(b"solid nothing\nendsolid\n")
    pipe = RevolutionPipeline(bad, mini, workers=1, lookahead_revs=1)
    try:
        with pytest.raises(PipelineError, match="cannot be sliced"):
            await pipe.start()
    finally:
        await pipe.aclose()
