"""Codec 1 (DRLE): drop levels packed at ``bits_per_pixel``, per-line delta/literal skip-copy runs and runs of
empty/repeated lines, in self-contained :class:`LineBlock` messages sized for one frame each.

:func:`encode_line_blocks` is the host's encoder (CPU-heavy: run it in worker processes);
:func:`decode_line_block` is the reference decoder (what the firmware does; the simulator uses it)."""
from __future__ import annotations

import numpy as np

from .messages import (BLOCK_HEADER_LEN, BLOCK_MAX_LINES, CODEC_DRLE, DEFAULT_PAYLOAD, LineBlock,
    MAX_PAYLOAD, NO_LINE, ProtocolError)


# --------------------------------------------------------------------------------------------
# line packing
# --------------------------------------------------------------------------------------------
def line_bytes(nozzles: int, bits_per_pixel: int) -> int:
    """Bytes of one packed line: N*bpp bits padded to a whole 32-bit word."""
    return -(-nozzles * bits_per_pixel // 32) * 4


def _check_bpp(bpp) -> int:
    if bpp not in (1, 2, 4):
        raise ProtocolError(f"bits_per_pixel must be 1, 2 or 4, got {bpp!r}")
    return int(bpp)


def pack_lines(levels: np.ndarray, bits_per_pixel: int) -> np.ndarray:
    """Drop levels uint8 (count, N) -> packed lines uint8 (count, W), W = line_bytes(N, bpp).

    Nozzle j sits in byte ``j*bpp // 8`` at bit ``(j*bpp) % 8`` (LSB first); pad bits are 0.
    Levels must be < 2**bpp (not checked here; see encode_line_blocks).
    """
    bpp = _check_bpp(bits_per_pixel)
    lv = np.asarray(levels, dtype=np.uint8)
    count, n = lv.shape
    per = 8 // bpp
    W = line_bytes(n, bpp)
    npad = W * per
    if npad != n or not lv.flags.c_contiguous:
        p = np.zeros((count, npad), np.uint8)
        p[:, :n] = lv
        lv = p
    if per == 1:
        return lv.reshape(count, W).copy()
    dt = {2: np.uint16, 4: np.uint32, 8: np.uint64}[per]
    x = lv.view(dt).reshape(count, W)
    acc = x.copy()
    sh = 8 - bpp
    for i in range(1, per):
        acc |= x >> dt(i * sh)
    return (acc & dt(0xFF)).astype(np.uint8)


def unpack_lines(packed: np.ndarray, nozzles: int, bits_per_pixel: int) -> np.ndarray:
    """Inverse of :func:`pack_lines`: uint8 (count, W) -> uint8 (count, nozzles)."""
    bpp = _check_bpp(bits_per_pixel)
    p = np.asarray(packed, dtype=np.uint8)
    per = 8 // bpp
    mask = (1 << bpp) - 1
    out = np.empty((p.shape[0], p.shape[1], per), np.uint8)
    for i in range(per):
        out[:, :, i] = (p >> (i * bpp)) & mask
    return out.reshape(p.shape[0], -1)[:, :nozzles]


# --------------------------------------------------------------------------------------------
# line codec (DRLE: per-line delta/literal skip-copy runs + runs of empty/repeated lines)
# --------------------------------------------------------------------------------------------
# line codes
OP_REPEAT = 0x00     # 0x00..0x3F: previous line again, (H & 0x3F) + 1 times
OP_ZERO = 0x40       # 0x40..0x7F: (H & 0x3F) + 1 empty lines
OP_DELTA = 0x80      # skip/copy commands applied to a copy of the previous line, then 0x00
OP_LITERAL = 0x81    # skip/copy commands applied to an empty line, then 0x00
_T_ZERO, _T_REPEAT, _T_DELTA, _T_LITERAL = 0, 1, 2, 3


def _ext_len(v: np.ndarray) -> np.ndarray:
    """Extension bytes of a 4-bit count field holding v (15 = escape: v = 15 + sum of ext bytes)."""
    return np.where(v < 15, 0, (v - 15) // 255 + 1)


def _runs(mask: np.ndarray, c0: int):
    """Literal runs of a (R, W) bool mask, gaps of 1 byte merged.

    Returns (row, start, length, skip, cost) int64 arrays, one entry per run, sorted by (row, start);
    start is relative to the window (byte c0 of the line), skip relative to the end of the previous run
    of the row (first run: from line byte 0). cost = bytes of the command incl. extensions and literals.
    """
    R, W = mask.shape
    m = mask.copy()
    if W >= 3:
        m[:, 1:-1] |= mask[:, :-2] & mask[:, 2:]
    pad = np.zeros((R, W + 2), np.int8)
    pad[:, 1:-1] = m
    d = np.diff(pad, axis=1)                      # (R, W+1)
    st = np.flatnonzero(d == 1)
    en = np.flatnonzero(d == -1)
    row = st // (W + 1)
    start = st % (W + 1)
    length = en % (W + 1) - start
    prev_end = np.empty_like(start)
    if start.size:
        prev_end[0] = -c0
        prev_end[1:] = start[:-1] + length[:-1]
        first = np.ones(start.size, bool)
        first[1:] = row[1:] != row[:-1]
        prev_end[first] = -c0
    skip = start - prev_end
    cost = 1 + _ext_len(skip) + _ext_len(length) + length
    return row, start, length, skip, cost


def _split_blocks(T: np.ndarray, cost: np.ndarray, lcost: np.ndarray, first_abs_line: int,
                  max_payload: int, max_lines: int):
    """Cut coded lines into self-contained blocks of at most ``max_payload`` bytes and ``max_lines`` lines.

    ``T`` (count,) line codes, ``cost`` (count,) bytes of each line as coded, ``lcost`` (count,) bytes of
    each line coded on its own (a block's first line cannot refer to the line before it). Returns
    ``(bstart, bend, Tf)``: first and end line of each block, and the line codes with every block's
    first REPEAT/DELTA line turned LITERAL. Both codecs share this rule.
    """
    count = T.size
    budget = max_payload - BLOCK_HEADER_LEN
    cum = np.zeros(count + 1, np.int64)
    np.cumsum(cost, out=cum[1:])
    starts = []
    s = 0
    while s < count:
        fc = int(lcost[s]) if T[s] in (_T_REPEAT, _T_DELTA) else int(cost[s])
        if fc > budget:
            raise ProtocolError(f"line {first_abs_line + s} codes to {fc} bytes, more than the block budget "
                                f"{budget} (max_payload {max_payload} - {BLOCK_HEADER_LEN}); raise max_payload to "
                                f">= {fc + BLOCK_HEADER_LEN}")
        e = int(np.searchsorted(cum, cum[s + 1] + budget - fc, side="right")) - 1
        e = max(s + 1, min(e, s + max_lines, count))
        starts.append(s)
        s = e
    bstart = np.array(starts, np.int64)
    bend = np.append(bstart[1:], count)
    Tf = T.copy()
    fs = bstart[(T[bstart] == _T_REPEAT) | (T[bstart] == _T_DELTA)]
    Tf[fs] = _T_LITERAL
    return bstart, bend, Tf


def _group_items(Tf: np.ndarray, bstart: np.ndarray):
    """Items of a coded stream: ZERO/REPEAT lines in groups of <= 64, one item per DELTA/LITERAL line.

    Returns ``(items, item_end)``: first line and end line of each item; no item crosses a block start.
    """
    count = Tf.size
    is_run = (Tf == _T_ZERO) | (Tf == _T_REPEAT)
    newseg = np.ones(count, bool)
    newseg[1:] = Tf[1:] != Tf[:-1]
    newseg[bstart] = True
    seg_id = np.cumsum(newseg) - 1
    seg_start = np.flatnonzero(newseg)
    pos_in_seg = np.arange(count) - seg_start[seg_id]
    items = np.flatnonzero(newseg | ~is_run | (pos_in_seg % 64 == 0))
    return items, np.append(items[1:], count)



def encode_line_blocks(first_abs_line: int, levels: np.ndarray, bits_per_pixel: int,
                       max_payload: int = DEFAULT_PAYLOAD, max_lines: int = BLOCK_MAX_LINES) -> list[LineBlock]:
    """Pack and compress drop levels into self-contained line blocks.

    levels: uint8 (count, N), line i is absolute line ``first_abs_line + i``; values < 2**bits_per_pixel.
    Each block's payload (12-byte block header + codes) is <= max_payload bytes and holds <= max_lines
    lines; its first line is coded against an empty line, so every block decodes on its own.
    Vectorised over all lines (numpy); cost is dominated by the non-empty lines.
    """
    bpp = _check_bpp(bits_per_pixel)
    lv = np.asarray(levels)
    if lv.ndim != 2:
        raise ProtocolError(f"levels must be a 2-D array (lines, nozzles), got shape {lv.shape}")
    if lv.dtype != np.uint8:
        raise ProtocolError(f"levels must be uint8 drop levels, got dtype {lv.dtype}")
    count, N = lv.shape
    if N < 1 or N > 65535:
        raise ProtocolError(f"nozzles N={N} out of range 1..65535")
    if not (NO_LINE < first_abs_line and first_abs_line + count - 1 < 2 ** 31):
        raise ProtocolError(f"absolute lines {first_abs_line}..{first_abs_line + count - 1} do not fit int32")
    if not (BLOCK_HEADER_LEN + 8 <= max_payload <= MAX_PAYLOAD):
        raise ProtocolError(f"max_payload {max_payload} out of range {BLOCK_HEADER_LEN + 8}..{MAX_PAYLOAD}")
    max_lines = int(min(max(1, max_lines), 65535))
    if count == 0:
        return []
    W = line_bytes(N, bpp)
    lv = np.ascontiguousarray(lv)
    # -- empty lines, repeated lines ------------------------------------------------------------
    if N % 8 == 0:
        V = lv.view(np.uint64)
    elif N % 4 == 0:
        V = lv.view(np.uint32)
    else:
        V = lv
    nonzero = V.max(axis=1) != 0
    act = np.flatnonzero(nonzero)                 # active (non-empty) lines
    T = np.zeros(count, np.int8)                  # _T_ZERO
    cost = np.ones(count, np.int64)               # upper bound for Z/R lines: 1 byte
    lcost = np.ones(count, np.int64)              # cost when forced literal (block start)
    if act.size:
        sub = lv[act]
        mx = int(sub.max())
        if mx >= (1 << bpp):
            bad = act[np.flatnonzero(sub.max(axis=1) >= (1 << bpp))[0]]
            raise ProtocolError(f"drop level {mx} at absolute line {first_abs_line + int(bad)} exceeds the "
                                f"{bpp}-bit range 0..{(1 << bpp) - 1}; check bits_per_pixel of the machine profile")
        has_prev = np.zeros(act.size, bool)
        has_prev[1:] = act[1:] == act[:-1] + 1
        rep = np.zeros(act.size, bool)
        hp = np.flatnonzero(has_prev)
        if hp.size:
            rep[hp] = (V[act[hp]] == V[act[hp] - 1]).all(axis=1)
        P = pack_lines(sub, bpp)                  # (A, W)
        colany = np.flatnonzero(P.max(axis=0))
        c0, c1 = int(colany[0]), int(colany[-1]) + 1
        Pw = P[:, c0:c1]
        # literal runs for every active line (needed when a block starts on it)
        rL = _runs(Pw != 0, c0)
        costL = np.bincount(rL[0], weights=rL[4], minlength=act.size).astype(np.int64) + 2
        # delta runs for active lines whose previous line is active and different
        dd = np.flatnonzero(has_prev & ~rep)
        costD = np.full(act.size, np.iinfo(np.int64).max // 4, np.int64)
        rD = None
        if dd.size:
            rD = _runs(Pw[dd] != Pw[dd - 1], c0)
            costD[dd] = np.bincount(rD[0], weights=rD[4], minlength=dd.size).astype(np.int64) + 2
        useD = costD < costL
        tA = np.where(rep, _T_REPEAT, np.where(useD, _T_DELTA, _T_LITERAL)).astype(np.int8)
        T[act] = tA
        cA = np.where(rep, 1, np.minimum(costD, costL))
        cost[act] = cA
        lcost[act] = costL
    bstart, bend, Tf = _split_blocks(T, cost, lcost, first_abs_line, max_payload, max_lines)
    items, item_end = _group_items(Tf, bstart)
    nitem = items.size
    itype = Tf[items]
    isize = np.ones(nitem, np.int64)
    # runs of coded lines
    runs_parts = []
    if act.size:
        rowpos = np.full(count, -1, np.int64)
        rowpos[act] = np.arange(act.size)
        coded_lines = items[(itype == _T_DELTA) | (itype == _T_LITERAL)]
        ar = rowpos[coded_lines]                  # active rows of coded lines
        choseD = Tf[coded_lines] == _T_DELTA
        item_of_line = np.full(count, -1, np.int64)
        item_of_line[items] = np.arange(nitem)
        # literal-coded rows
        selL = np.zeros(act.size, bool)
        selL[ar[~choseD]] = True
        kL = selL[rL[0]]
        runs_parts.append((act[rL[0][kL]], rL[1][kL], rL[2][kL], rL[3][kL], rL[4][kL], Pw, rL[0][kL]))
        if rD is not None and choseD.any():
            selD = np.zeros(dd.size, bool)
            dpos = np.full(act.size, -1, np.int64)
            dpos[dd] = np.arange(dd.size)
            selD[dpos[ar[choseD]]] = True
            kD = selD[rD[0]]
            prow = dd[rD[0][kD]]                  # active row index of the line
            runs_parts.append((act[prow], rD[1][kD], rD[2][kD], rD[3][kD], rD[4][kD], Pw, prow))
        isize_lines = np.zeros(count, np.int64)
        for (ln, _st, _le, _sk, cst, _src, _pr) in runs_parts:
            isize_lines += np.bincount(ln, weights=cst, minlength=count).astype(np.int64)
        isize[(itype == _T_DELTA) | (itype == _T_LITERAL)] = 2 + isize_lines[coded_lines]
    ioff = np.zeros(nitem + 1, np.int64)
    np.cumsum(isize, out=ioff[1:])
    out = np.zeros(int(ioff[-1]), np.uint8)
    glen = item_end - items
    hdr = np.where(itype == _T_ZERO, OP_ZERO | (glen - 1),
                   np.where(itype == _T_REPEAT, OP_REPEAT | (glen - 1),
                            np.where(itype == _T_DELTA, OP_DELTA, OP_LITERAL)))
    out[ioff[:-1]] = hdr.astype(np.uint8)
    if runs_parts:
        ln = np.concatenate([p[0] for p in runs_parts])
        st = np.concatenate([p[1] for p in runs_parts])
        le = np.concatenate([p[2] for p in runs_parts])
        sk = np.concatenate([p[3] for p in runs_parts])
        cs = np.concatenate([p[4] for p in runs_parts])
        pr = np.concatenate([p[6] for p in runs_parts])
        order = np.lexsort((st, ln))
        ln, st, le, sk, cs, pr = ln[order], st[order], le[order], sk[order], cs[order], pr[order]
        if ln.size:
            # byte offset of each run: item offset + 1 + exclusive cumsum of costs within the line
            cc = np.cumsum(cs)
            firstrun = np.ones(ln.size, bool)
            firstrun[1:] = ln[1:] != ln[:-1]
            base = np.maximum.accumulate(np.where(firstrun, cc - cs, -1))
            roff = ioff[item_of_line[ln]] + 1 + (cc - cs - base)
            es, el = _ext_len(sk), _ext_len(le)
            out[roff] = ((np.minimum(sk, 15) << 4) | np.minimum(le, 15)).astype(np.uint8)
            for ext, val, at in ((es, sk, roff + 1), (el, le, roff + 1 + es)):
                k = np.flatnonzero(ext)
                if k.size:
                    n_ext = ext[k]
                    tot = int(n_ext.sum())
                    rep_start = np.repeat(at[k], n_ext)
                    within = np.arange(tot) - np.repeat(np.cumsum(n_ext) - n_ext, n_ext)
                    out[rep_start + within] = 255
                    last = at[k] + n_ext - 1
                    out[last] = ((val[k] - 15) - 255 * (n_ext - 1)).astype(np.uint8)
            lit_at = roff + 1 + es + el
            tot = int(le.sum())
            within = np.arange(tot) - np.repeat(np.cumsum(le) - le, le)
            src = np.repeat(pr * Pw.shape[1] + st, le) + within
            out[np.repeat(lit_at, le) + within] = Pw.reshape(-1)[src]
    # -- cut into LineBlocks ----------------------------------------------------------------------
    boff = ioff[np.searchsorted(items, bstart)]
    boff_end = np.append(boff[1:], ioff[-1])
    blocks = []
    raw = out.tobytes()
    for b in range(bstart.size):
        s0, s1 = int(bstart[b]), int(bend[b])
        blocks.append(LineBlock(first_line=int(first_abs_line + s0), count=s1 - s0, nozzles=N,
                                bits_per_pixel=bpp, codec=CODEC_DRLE, data=raw[int(boff[b]):int(boff_end[b])]))
    return blocks


def _read_count(data, pos: int, field_val: int, end: int, what: str):
    v = field_val
    if v == 15:
        while True:
            if pos >= end:
                raise ProtocolError(f"{what}: code stream ends inside a count extension at byte {pos}")
            b = data[pos]
            pos += 1
            v += b
            if b != 255:
                break
    return v, pos


def _block_header(block_payload, nozzles: int, bits_per_pixel: int, want: int, wrong_codec: str):
    """The checks every line-block decoder makes of the 12-byte block header (both codecs):
    -> (data bytes, bpp, first, count); ``wrong_codec`` is formatted with ``codec`` and ``want``."""
    if isinstance(block_payload, LineBlock):
        block_payload = block_payload.payload
    data = bytes(block_payload)
    bpp = _check_bpp(bits_per_pixel)
    if len(data) < BLOCK_HEADER_LEN:
        raise ProtocolError(f"line block: {len(data)} bytes, shorter than its {BLOCK_HEADER_LEN}-byte header")
    first, count, n, b, codec, _ = LineBlock.FMT.unpack_from(data, 0)
    if n != nozzles or b != bpp:
        raise ProtocolError(f"line block at line {first}: coded for {n} nozzles at {b} bpp, the job has "
                            f"{nozzles} nozzles at {bpp} bpp")
    if codec != want:
        raise ProtocolError(f"line block at line {first}: " + wrong_codec.format(codec=codec, want=want))
    if count == 0:
        raise ProtocolError(f"line block at line {first}: count is 0 (a block holds at least one line)")
    return data, bpp, first, count


def decode_line_block(block_payload, nozzles: int, bits_per_pixel: int) -> np.ndarray:
    """Reference decoder: a LINES payload (block header + codes, or a LineBlock) -> uint8 (count, nozzles).

    Raises :class:`ProtocolError` naming the byte offset when the block is inconsistent (wrong N/bpp,
    a command past the end of the line, missing or extra lines, non-zero pad bits, REPEAT/DELTA first).
    """
    data, bpp, first, count = _block_header(block_payload, nozzles, bits_per_pixel, CODEC_DRLE,
                                            "unknown codec {codec} (this decoder knows {want})")
    W = line_bytes(nozzles, bpp)
    out = np.zeros((count, W), np.uint8)
    cur = bytearray(W)
    zero = bytes(W)
    pos, end = BLOCK_HEADER_LEN, len(data)
    i = 0
    have_prev = False
    what = f"line block at line {first}"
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
                out[i:i + m] = np.frombuffer(bytes(cur), np.uint8)
            else:
                cur[:] = zero
                have_prev = True
            i += m
            continue
        if h == OP_DELTA:
            if not have_prev:
                raise ProtocolError(f"{what}: DELTA at byte {pos - 1} with no previous line in this block")
        elif h == OP_LITERAL:
            cur[:] = zero
        else:
            raise ProtocolError(f"{what}: unknown line code 0x{h:02x} at byte {pos - 1}")
        x = 0
        while True:
            if pos >= end:
                raise ProtocolError(f"{what}: code stream ends inside line {first + i}")
            c = data[pos]
            pos += 1
            if c == 0:
                break
            skip, pos = _read_count(data, pos, c >> 4, end, what)
            n_lit, pos = _read_count(data, pos, c & 15, end, what)
            x += skip
            if x + n_lit > W or pos + n_lit > end:
                raise ProtocolError(f"{what}: command at byte {pos} writes bytes {x}..{x + n_lit} of line "
                                    f"{first + i}, which has {W} bytes (or the stream is short)")
            cur[x:x + n_lit] = data[pos:pos + n_lit]
            pos += n_lit
            x += n_lit
        out[i] = np.frombuffer(bytes(cur), np.uint8)
        have_prev = True
        i += 1
    if pos != end:
        raise ProtocolError(f"{what}: {end - pos} bytes left after its {count} lines")
    levels = unpack_lines(out, nozzles, bpp)
    if nozzles * bpp != W * 8:
        per = 8 // bpp
        full = unpack_lines(out, W * per, bpp)
        if full[:, nozzles:].any():
            raise ProtocolError(f"{what}: non-zero pad bits beyond nozzle {nozzles - 1}")
    return levels


def raw_line_bytes(count: int, nozzles: int, bits_per_pixel: int) -> int:
    """Bytes of ``count`` lines packed without compression (the reference for compression ratios)."""
    return count * line_bytes(nozzles, bits_per_pixel)
