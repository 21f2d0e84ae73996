"""``helixhost record verify-marks JOB``: read each part's mark back from what the driver fired.

Sources, the driver's own first:

* a driver record folder (``printed/rev_NNNNN.png``, one per revolution, as ``helixsim --record DIR`` writes
  it and a driver's log would: x = line k, y = 0 at the outermost nozzle, grey = 255 - 85 * level);
* the host's side: the sliced pictures the workers encoded (``print.record_dir/sliced``), cut at the last
  line the driver confirmed fired (the job's journal / ``last_line``).

The printed face is rebuilt from those samples by the geometry contract (``geometry.marks.read_face``) and
decoded by libdmtx (``pylibdmtx``), a code base apart from the encoder (zxing-cpp's writer).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["printed_source", "verify_marks"]


def printed_source(folder: Path, L: int, N: int, last_line: int | None = None):
    """``printed(n)`` -> bool (L, N) printed samples of revolution n from ``folder/rev_NNNNN.png`` (None
    when that revolution has no picture); lines after ``last_line`` count as not fired."""
    from PIL import Image
    folder = Path(folder)
    cache: dict = {}

    def printed(n: int):
        if n in cache:
            return cache[n]
        p = folder / f"rev_{n:05d}.png"
        out = None
        if p.is_file():
            img = np.asarray(Image.open(p))
            if img.shape != (N, L):
                raise ValueError(f"{p} is {img.shape[1]} x {img.shape[0]} pixels, not L x N = {L} x {N} of this "
                                 f"machine: a record of another machine or job")
            out = np.ascontiguousarray(img[::-1].T < 255)
            if last_line is not None:
                k_end = int(last_line) - n * L + 1
                if k_end <= 0:
                    out = None
                elif k_end < L:
                    out[k_end:] = False
        cache[n] = out
        return out
    return printed


def verify_marks(job: dict, serials: dict, machine, model_path, printed) -> list[dict]:
    """Every marked part of ``job``: ``{part, serial, decoded, ok, excluded_from_line?, message}``.
    ``model_path``: the job's model file; ``printed``: a :func:`printed_source`."""
    from ...geometry.marks import decode_face, plan_marks, read_face
    from ...geometry.model import prepare
    from ..exclusion import exclusions_of
    pm = prepare(str(model_path), machine, **({"units": u} if (u := (job.get("options") or {}).get("units"))
                                              and not str(model_path).lower().endswith((".yaml", ".yml")) else {}))
    texts = {int(p["part"]): p["serial"] for p in serials["parts"]}
    excluded = dict((p, a) for p, a in exclusions_of(job))
    out = []
    for plan in plan_marks(pm.parts, pm.part_meshes, machine, texts):
        face = read_face(plan, machine, printed)
        row = {"part": plan.part, "serial": plan.text, "decoded": None, "ok": False}
        if np.isnan(face).all():
            row["message"] = "nothing of the mark's face was fired"
        else:
            row["decoded"] = decode_face(face, plan)
            row["ok"] = row["decoded"] == plan.text
            row["message"] = ("read back: matches the serial" if row["ok"] else
                              "no Data Matrix found on the rebuilt face" if row["decoded"] is None else
                              f"read {row['decoded']!r}, not the serial")
        if plan.part in excluded:
            row["excluded_from_line"] = excluded[plan.part]
        out.append(row)
    return out
