"""``sliced/rev_NNNNN.png`` written so that it always shows what is sent (issue 13: exclusions).

A revolution is produced again after an exclusion (the pipeline re-encodes the revolutions it holds; a
resume or a crash recovery produces the resume revolution afresh), and the new picture must replace the
old one, while a stale producer of the same revolution (an encoding cancelled too late, still running in
another worker) must never overwrite a newer picture.  Each picture carries the number of exclusions that
apply to its revolution (PNG text chunk ``helixhost-exclusions``); a picture replaces the one on disk only
when it has more (or there is none), checked and replaced under a lock file beside the pictures, so two
workers cannot interleave.  Exclusions only ever grow, so more = newer.
"""
from __future__ import annotations

import fcntl
import os
from pathlib import Path

import numpy as np

KEY = "helixhost-exclusions"


def generation(exclusions, n: int, lines_per_rev: int) -> int:
    """How many of the exclusions ``[(part, from_line)]`` reach into revolution ``n``."""
    end = (int(n) + 1) * int(lines_per_rev)
    return sum(1 for _, a in (exclusions or ()) if int(a) < end)


def generation_of(path: Path) -> int:
    """The exclusion count a sliced picture was written with (0 for one written without)."""
    from PIL import Image
    try:
        with Image.open(path) as im:
            return int((getattr(im, "text", None) or im.info).get(KEY, 0))
    except (OSError, ValueError):
        return -1


def write_sliced(path: Path, image: np.ndarray, gen: int = 0) -> bool:
    """Write ``image`` (uint8 greyscale) to ``path`` unless a picture of the same or a later generation is
    there; True when written."""
    from ..wire.recpng import write_grey_png
    path = Path(path)

    def stale() -> bool:
        return path.exists() and (gen == 0 or generation_of(path) >= gen)
    if stale():
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.png")
    write_grey_png(tmp, image, {KEY: str(int(gen))} if gen else None)
    with open(path.parent / ".sliced.lock", "a") as lk:
        fcntl.flock(lk, fcntl.LOCK_EX)
        try:
            if stale():
                tmp.unlink(missing_ok=True)
                return False
            os.replace(tmp, path)
            return True
        finally:
            fcntl.flock(lk, fcntl.LOCK_UN)
