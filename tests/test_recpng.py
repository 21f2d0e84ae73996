"""The record pictures' PNG writer (helixhost.wire.recpng), shared by the host's sliced/ and the simulated
driver's printed/: any PNG reader gets the pixels back, the text chunk the host's exclusions generation uses
is there, and the same pixels give the same bytes (what the demo's report compares first)."""
from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from helixhost.wire.recpng import encode_grey_png, write_grey_png


def test_pixels_and_text_read_back_with_pil(tmp_path):
    rng = np.random.default_rng(7)
    img = np.full((860, 7154), 255, np.uint8)
    img[100:300, 2000:2600] = rng.choice(np.array([0, 85, 170], np.uint8), size=(200, 600))
    p = tmp_path / "rev_00003.png"
    write_grey_png(p, img, {"helixhost-exclusions": "2"})
    with Image.open(p) as im:
        assert im.mode == "L" and im.size == (7154, 860)
        assert im.text == {"helixhost-exclusions": "2"}
        assert np.array_equal(np.asarray(im), img)
    assert encode_grey_png(img) == encode_grey_png(img.copy())
    other = img.copy()
    other[150, 2100] ^= 0xFF
    assert encode_grey_png(other) != encode_grey_png(img)
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(encode_grey_png(img[:1, :1])))), img[:1, :1])


@pytest.mark.parametrize("bad", [np.zeros((4, 4), np.uint16), np.zeros((4, 4, 3), np.uint8), np.zeros((0, 5), np.uint8)])
def test_refuses_what_is_not_a_greyscale_picture(bad):
    with pytest.raises(ValueError, match="uint8"):
        encode_grey_png(bad)
