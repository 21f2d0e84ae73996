"""Codec 2 (TILE, protocol 1.1): the slicer's coverage runs per line; the driver fires ``tile[A mod P]`` where
covered. :func:`encode_run_blocks` (host), :func:`decode_run_block` / :func:`levels_from_tile` (driver side),
and :func:`decode_block`, the driver's decoder for any codec."""
from __future__ import annotations

import struct

import numpy as np

from .messages import (BLOCK_HEADER_LEN, BLOCK_MAX_LINES, CODEC_TILE, DEFAULT_PAYLOAD, LineBlock,
    MAX_PAYLOAD, NO_LINE, ProtocolError)
from .codec1 import decode_line_block, _block_header, _T_DELTA, _T_LITERAL, _T_REPEAT, _T_ZERO, _check_bpp, _group_items, _split_blocks


# codec-2 line codes (same first-byte layout as codec 1: runs of zero/repeated lines, then coded lines)
C2_REPEAT = 0x00     # 0x00..0x3F: the previous line's coverage again, (H & 0x3F) + 1 times
C2_ZERO = 0x40       # 0x40..0x7F: (H & 0x3F) + 1 lines with no coverage
C2_DELTA = 0x80      # one byte per run of the previous line: (dstart << 4 | dstop) 4-bit two's complement
C2_LITERAL = 0x81    # uvarint run count, then per run: uvarint gap (from the previous run's stop), uvarint length
C2_ESCAPE = 0x88     # DELTA run byte: zigzag uvarint dstart, zigzag uvarint dstop follow (|d| > 7)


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
    data, bpp, first, count = _block_header(block_payload, nozzles, bits_per_pixel, CODEC_TILE,
                                            "codec {codec}, this decoder takes codec {want}")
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
