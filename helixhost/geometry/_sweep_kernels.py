"""numba kernels of helixhost.geometry.sweep_jit (imported only when numba is there; compiled
once into numba's on-disk cache).  The floating-point arithmetic is the slicer's, operation for
operation, without fast-math."""
import numpy as np
from numba import njit


@njit(cache=True, nogil=True, fastmath=False)
def first_at_or_above(zl, z, zstep_inv):
    """searchsorted(zl, z, "left") for the evenly rising z_k: a guess, corrected (exact)."""
    L = len(zl)
    g = (z - zl[0]) * zstep_inv
    if not g > 0.0:
        k = 0
    elif g >= L:
        k = L
    else:
        k = np.int64(g)
    while k < L and zl[k] < z:
        k += 1
    while k > 0 and zl[k - 1] >= z:
        k -= 1
    return k


@njit(cache=True, nogil=True, fastmath=False)
def cut(z0, inv, x0, dx, y0, dy, z):
    """An edge's cut point at height z: the slicer's formula."""
    t = (z - z0) * inv
    return x0 + t * dx, y0 + t * dy


@njit(cache=True, nogil=True, error_model="numpy", fastmath=False)
def rev_keys(faces, f_zmin, f_zmid, f_zmax, f_edges, f_all, f_a0, f_aw, face_lines, z0c, invc, x0c, dxc, y0c, dyc,
             zl, cs, sn, rmin, ang0, U, bucket, b0, binv, G1, FB):
    """One group's revolution, fused: faces -> pieces (the two constant-edge line ranges, the
    hull sector of each, split where it wraps past line 0) -> pairs -> crossing keys, as
    :func:`helixhost.geometry.sweep.pieces` + its kernel; also returns the pair count."""
    L = len(zl)
    nu = len(U)
    nb = len(bucket)
    fmask = (np.int64(1) << FB) - 1
    zstep_inv = (L - 1) / (zl[L - 1] - zl[0]) if L > 1 and zl[L - 1] > zl[0] else 0.0
    scale = L / (2 * np.pi)
    twopi = 2 * np.pi
    cap = 16 * len(faces) + 1024
    out = np.empty(cap, dtype=np.int64)
    m = 0
    pairs = 0
    ang = np.empty(4)
    px = np.empty(4)
    py = np.empty(4)
    rs = np.empty(2, dtype=np.int64)
    re = np.empty(2, dtype=np.int64)
    for fi in range(len(faces)):
        f = faces[fi]
        klo = first_at_or_above(zl, f_zmin[f], zstep_inv)
        kmid = first_at_or_above(zl, f_zmid[f], zstep_inv)
        khi = first_at_or_above(zl, f_zmax[f], zstep_inv)
        for half in range(2):
            if half == 0:
                s0, e0, ea, eb = klo, kmid, f_edges[f, 0], f_edges[f, 1]
            else:
                s0, e0, ea, eb = kmid, khi, f_edges[f, 2], f_edges[f, 3]
            if e0 <= s0:
                continue
            az0, ainv, ax0, adx, ay0, ady = z0c[ea], invc[ea], x0c[ea], dxc[ea], y0c[ea], dyc[ea]
            bz0, binv_, bx0, bdx, by0, bdy = z0c[eb], invc[eb], x0c[eb], dxc[eb], y0c[eb], dyc[eb]
            nr = 1
            rs[0] = s0
            re[0] = e0
            narrow = False                  # a sector (sa, sw) narrower than pi limits the lines
            if not f_all[f] and f_aw[f] * scale <= face_lines:
                # a narrow face: its own sector (from set-up, no arc tangents) is nearly as tight
                sa = f_a0[f]
                sw = f_aw[f]
                narrow = True
            elif not f_all[f]:
                za = zl[s0]
                zb = zl[e0 - 1]
                px[0], py[0] = cut(az0, ainv, ax0, adx, ay0, ady, za)
                px[1], py[1] = cut(az0, ainv, ax0, adx, ay0, ady, zb)
                px[2], py[2] = cut(bz0, binv_, bx0, bdx, by0, bdy, za)
                px[3], py[3] = cut(bz0, binv_, bx0, bdx, by0, bdy, zb)
                rr_min = np.inf
                rr_max = 0.0
                for q in range(4):
                    ang[q] = np.arctan2(py[q], px[q])
                    rr = px[q] * px[q] + py[q] * py[q]
                    rr_min = min(rr_min, rr)
                    rr_max = max(rr_max, rr)
                ang.sort()
                gmax = ang[0] + twopi - ang[3]
                sa = ang[0]
                for q in range(3):
                    gq = ang[q + 1] - ang[q]
                    if gq > gmax:
                        gmax = gq
                        sa = ang[q + 1]
                sw = twopi - gmax
                narrow = not ((sw >= np.pi - 1e-3) or (rr_min <= 1e-12 * max(1.0, rr_max)))
            if narrow:
                a = (sa - ang0) * scale
                ka = np.int64(np.floor(a)) - 1
                kb = np.int64(np.ceil(a + sw * scale)) + 2
                length = kb - ka
                if length < L:              # the sector's lines, split where they wrap past 0
                    ka = ka % L
                    rs[0] = max(s0, ka)
                    re[0] = min(e0, ka + length)
                    rs[1] = max(s0, ka - L)
                    re[1] = min(e0, ka + length - L)
                    nr = 2
            for ri in range(nr):
                k0 = rs[ri]
                k1 = re[ri]
                if k1 <= k0:
                    continue
                pairs += k1 - k0
                if m + (k1 - k0) > cap:
                    cap = 2 * cap + (k1 - k0)
                    grown = np.empty(cap, dtype=np.int64)
                    grown[:m] = out[:m]
                    out = grown
                for k in range(k0, k1):
                    zk = zl[k]
                    c = cs[k]
                    s = sn[k]
                    t = (zk - az0) * ainv
                    xa = ax0 + t * adx
                    ya = ay0 + t * ady
                    t = (zk - bz0) * binv_
                    xb = bx0 + t * bdx
                    yb = by0 + t * bdy
                    ypa = ya * c - xa * s
                    ypb = yb * c - xb * s
                    pos_b = ypb > 0
                    if (ypa > 0) == pos_b:
                        continue
                    xpa = xa * c + ya * s
                    xpb = xb * c + yb * s
                    r = xpa + (xpb - xpa) * (ypa / (ypa - ypb))
                    if not r > rmin:
                        continue
                    # J = #U below r: a bucket's first index, then corrected (exact)
                    bi = np.int64((r - b0) * binv)
                    bi = min(max(bi, 0), nb - 1)
                    J = bucket[bi]
                    while J < nu and U[J] < r:
                        J += 1
                    while J > 0 and U[J - 1] >= r:
                        J -= 1
                    out[m] = ((((k * G1 + J) << 1) + (0 if pos_b else 1)) << FB) | (f & fmask)
                    m += 1
    return out[:m], pairs


@njit(cache=True, nogil=True)
def runs(key, G1, FB, tabs, firsts):
    """Sorted keys (line, J, entering, face) of one group -> runs (line, start, stop, face) by
    line, unsorted across heads; face = the face of the crossing that closes the run.  Crossings
    with the same (line, J) change the winding of the same samples, so their order does not change
    the runs; leaving ones come first so that a run closes with its own part's face even where
    another part begins within the same gap between nozzles (or between heads)."""
    n = len(key)
    nh = tabs.shape[0]
    cap = n * nh + nh
    fmask = (np.int64(1) << FB) - 1
    line = np.empty(cap, dtype=np.int64)
    a_out = np.empty(cap, dtype=np.int64)
    b_out = np.empty(cap, dtype=np.int64)
    f_out = np.empty(cap, dtype=np.int64)
    m = 0
    i = 0
    while i < n:
        k = (key[i] >> (FB + 1)) // G1
        j = i
        total = 0
        while j < n and (key[j] >> (FB + 1)) // G1 == k:
            total += 1 - 2 * ((key[j] >> FB) & 1)
            j += 1
        # walk outwards: w = winding on the inner side of crossing q (crossings q.. beyond)
        w = total
        jin = -1
        if w > 0:
            jin = 0
        for q in range(i, j):
            sg = 1 - 2 * ((key[q] >> FB) & 1)
            J = (key[q] >> (FB + 1)) - k * G1
            wa = w - sg
            if w <= 0 and wa > 0:
                jin = J
            elif w > 0 and wa <= 0:
                for h in range(nh):
                    a = tabs[h, jin]
                    b = tabs[h, J]
                    if b > a:
                        line[m] = k
                        a_out[m] = a + firsts[h]
                        b_out[m] = b + firsts[h]
                        f_out[m] = key[q] & fmask
                        m += 1
            w = wa
        i = j
    return line[:m], a_out[:m], b_out[:m], f_out[:m]


@njit(cache=True, nogil=True)
def sort_keys(key, G1, FB, L):
    """np.sort(key) for crossing keys: counting sort by line (the key's major part), then an
    insertion sort within each line (a few crossings per line)."""
    n = len(key)
    cnt = np.zeros(L + 1, dtype=np.int64)
    sh = FB + 1
    for i in range(n):
        cnt[(key[i] >> sh) // G1 + 1] += 1
    for k in range(L):
        cnt[k + 1] += cnt[k]
    out = np.empty(n, dtype=np.int64)
    pos = cnt[:L].copy()
    for i in range(n):
        k = (key[i] >> sh) // G1
        out[pos[k]] = key[i]
        pos[k] += 1
    for k in range(L):
        for i in range(cnt[k] + 1, cnt[k + 1]):
            v = out[i]
            j = i - 1
            while j >= cnt[k] and out[j] > v:
                out[j + 1] = out[j]
                j -= 1
            out[j + 1] = v
    return out
