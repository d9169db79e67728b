"""The numba loops behind :mod:`posenet_euler.layers.compiled`, imported only when a layer first
needs them (numba stays optional). Module-level functions, because numba caches those across
processes: the cache key of a closure holds its dispatcher objects, which differ in every process,
so closures recompiled on every start (5 s before the first forward).
"""
from __future__ import annotations

import math

import numba
import numpy as np


def jit(fn):
    """nogil (the work is split over threads), no bounds checks, IEEE arithmetic without fast-math
    (Caffe's rounding), error_model "numpy": IEEE division with no zero check, whose branch kept
    the loops scalar. Cached beside this file, or in numba's user cache, when writable."""
    opts = dict(nogil=True, boundscheck=False, fastmath=False, error_model="numpy")
    try:
        return numba.njit(cache=True, **opts)(fn)
    except RuntimeError:          # no writable cache folder: compile in every process
        return numba.njit(cache=False, **opts)(fn)


@jit
def pool_geometry(oh_n, ow_n, kh, kw, sh, sw):
    """Scratch layout of a plane: ``sw`` column phases, each (hp, wh), and the output grid q
    of row length sh * wh (q = oh * sh * wh + ow; columns ow >= OW are scratch)."""
    wh = ow_n - 1 + (kw + sw - 1) // sw
    hp = (oh_n - 1) * sh + kh
    nq = (oh_n - 1) * sh * wh + ow_n
    return wh, hp, nq


@jit
def split_phases(row, xs, r, wh, sw):
    """xs[t, r + c] = row[sw * c + t]; stride 2 as one loop over both phases (an interleaved
    access group, which LLVM vectorises with shuffles)."""
    if sw == 2:
        for c in range(wh):
            xs[0, r + c] = row[2 * c]
            xs[1, r + c] = row[2 * c + 1]
    else:
        for t in range(sw):
            for c in range(wh):
                xs[t, r + c] = row[sw * c + t]


@jit
def join_phases(xs, row, r, wh, sw):
    """The inverse of split_phases."""
    if sw == 2:
        for c in range(wh):
            row[2 * c] = xs[0, r + c]
            row[2 * c + 1] = xs[1, r + c]
    else:
        for t in range(sw):
            for c in range(wh):
                row[sw * c + t] = xs[t, r + c]


@jit
def _scan(src, ys, ms, off, nq):
    """One window element of every output: a strictly greater value wins (ties keep the first,
    NaN never wins), and its offset goes with it."""
    for q in range(nq):
        v = src[q]
        gt = v > ys[q]
        ys[q] = v if gt else ys[q]
        ms[q] = off if gt else ms[q]


@jit
def _scatter(dst, gq, mf, off, nq):
    """One window element of every output: its top diff is added where it was the winner."""
    for q in range(nq):
        d = dst[q]
        dst[q] = d + gq[q] if mf[q] == off else d


@jit
def max_pool_fwd(x, y, m, kh, kw, sh, sw, ph, pw, neg, none, p0, p1):
    """Planes p0..p1 of x (P, H, W) -> y (P, OH, OW) and the winners m (P, nq): Caffe's MAX.

    Each plane is copied into a scratch padded with ``neg`` (never a winner: Caffe's windows
    start at -FLT_MAX and take a strictly greater value only) and split into ``sw`` column
    phases, so that window element (i, j) of every output sits at one fixed offset from q:
    the loop over q is long, contiguous and branch-free, which LLVM vectorises. Window
    elements are visited in Caffe's order (rows, then columns), so ties keep the first.
    """
    hgt, wid = x.shape[1], x.shape[2]
    oh_n, ow_n = y.shape[1], y.shape[2]
    wh, hp, nq = pool_geometry(oh_n, ow_n, kh, kw, sh, sw)
    xs = np.empty((sw, hp * wh + kw), x.dtype)
    ys = np.empty(nq, y.dtype)
    ms = np.empty(nq, y.dtype)          # the winners as floats: see the scan below
    row = np.full(sw * wh, neg, x.dtype)
    hin = min(hgt, hp - ph)
    win = min(wid, sw * wh - pw)
    for p in range(p0, p1):
        xs[:] = neg
        if sw == 1:
            for h in range(hin):
                r = (h + ph) * wh + pw
                for w in range(win):
                    xs[0, r + w] = x[p, h, w]
        else:
            for h in range(hin):
                for w in range(win):
                    row[pw + w] = x[p, h, w]
                split_phases(row, xs, (h + ph) * wh, wh, sw)
        ys[:] = neg
        ms[:] = none
        # The winner's offset is kept in a float scratch of the values' width, and only then
        # narrowed to m's byte (or int32): with the byte select in this loop LLVM kept it scalar
        # (vmovss / vucomiss, 4.6 ns a window element on the AMD EPYC of 2026-12-21).
        for i in range(kh):
            for j in range(kw):
                off = ms.dtype.type(i * kw + j)
                src = xs[j % sw, i * wh + j // sw:]
                _scan(src, ys, ms, off, nq)
        mp = m[p]
        for q in range(nq):
            mp[q] = ms[q]
        for oh in range(oh_n):
            r = oh * sh * wh
            for ow in range(ow_n):
                y[p, oh, ow] = ys[r + ow]


@jit
def max_pool_bwd(gy, m, gx, kh, kw, sh, sw, ph, pw, none, p0, p1):
    """gx (P, H, W) from gy (P, OH, OW) and the winners m: each top diff is added to its
    winner. Window elements are visited in reverse, so every bottom element receives its
    diffs in Caffe's order (by output position) and the float sums are Caffe's."""
    hgt, wid = gx.shape[1], gx.shape[2]
    oh_n, ow_n = gy.shape[1], gy.shape[2]
    wh, hp, nq = pool_geometry(oh_n, ow_n, kh, kw, sh, sw)
    gs = np.empty((sw, hp * wh + kw), gx.dtype)
    gq = np.zeros(nq, gy.dtype)
    mf = np.empty(nq, gx.dtype)         # the winners widened, as in max_pool_fwd
    row = np.empty(sw * wh, gx.dtype)
    hin = min(hgt, hp - ph)
    win = min(wid, sw * wh - pw)
    for p in range(p0, p1):
        gs[:] = 0
        for oh in range(oh_n):
            r = oh * sh * wh
            for ow in range(ow_n):
                gq[r + ow] = gy[p, oh, ow]
        mp = m[p]
        for q in range(nq):
            mf[q] = mp[q]
        for i in range(kh - 1, -1, -1):
            for j in range(kw - 1, -1, -1):
                off = mf.dtype.type(i * kw + j)
                dst = gs[j % sw, i * wh + j // sw:]
                _scatter(dst, gq, mf, off, nq)
        if sw == 1:
            for h in range(hin):
                r = (h + ph) * wh + pw
                for w in range(win):
                    gx[p, h, w] = gs[0, r + w]
        else:
            for h in range(hin):
                join_phases(gs, row, (h + ph) * wh, wh, sw)
                for w in range(win):
                    gx[p, h, w] = row[pw + w]
        for h in range(hin, hgt):               # rows and columns no window reaches
            for w in range(wid):
                gx[p, h, w] = 0
        for h in range(hin):
            for w in range(win, wid):
                gx[p, h, w] = 0


@jit
def neg_pow_row(s, out, n, beta, one):
    """out[:n] = s[:n] ** -beta; the exponent is chosen outside the loops (so each one
    vectorises), ``one`` carries the blob's dtype (a float64 literal would promote)."""
    if beta == 0.75:
        for q in range(n):
            out[q] = one / math.sqrt(s[q] * math.sqrt(s[q]))
    elif beta == 0.5:
        for q in range(n):
            out[q] = one / math.sqrt(s[q])
    elif beta == 1.0:
        for q in range(n):
            out[q] = one / s[q]
    else:
        for q in range(n):
            out[q] = s[q] ** -beta


@jit
def lrn_fwd(x, scale, y, size, a, k, beta, one, blk, i0, i1):
    """Items i0..i1 (sample, block of ``blk`` pixels) of x (N, C, HW): Caffe's
    CrossChannelForward_cpu running sum, then y = x * scale^-beta."""
    chans, npix = x.shape[1], x.shape[2]
    nb = (npix + blk - 1) // blk
    half = (size - 1) // 2
    acc = np.empty(blk, x.dtype)
    pr = np.empty(blk, x.dtype)
    for it in range(i0, i1):
        n, b = it // nb, it % nb
        q0 = b * blk
        q1 = min(npix, q0 + blk)
        nq = q1 - q0
        for q in range(nq):
            acc[q] = k
        for c in range(min(half, chans)):          # the first window's in-range channels
            xr = x[n, c, q0:q1]
            for q in range(nq):
                acc[q] += a * (xr[q] * xr[q])
        for c in range(chans):
            hc = c + half
            if hc < chans:
                xr = x[n, hc, q0:q1]
                for q in range(nq):
                    acc[q] += a * (xr[q] * xr[q])
            tc = c - half - 1
            if tc >= 0:
                xr = x[n, tc, q0:q1]
                for q in range(nq):
                    acc[q] -= a * (xr[q] * xr[q])
            sr = scale[n, c, q0:q1]
            for q in range(nq):
                sr[q] = acc[q]
            neg_pow_row(acc, pr, nq, beta, one)
            xr = x[n, c, q0:q1]
            yr = y[n, c, q0:q1]
            for q in range(nq):
                yr[q] = xr[q] * pr[q]


@jit
def lrn_bwd(x, scale, dy, dx, size, coeff, beta, one, blk, i0, i1):
    """Caffe's CrossChannelBackward_cpu: dx = dy * scale^-beta
    - coeff * x * (window sum of dy * y / scale), y = x * scale^-beta."""
    chans, npix = x.shape[1], x.shape[2]
    nb = (npix + blk - 1) // blk
    half = (size - 1) // 2
    ratio = np.zeros((size, blk), x.dtype)       # rings over the channels of the window
    pows = np.zeros((size, blk), x.dtype)
    acc = np.empty(blk, x.dtype)
    for it in range(i0, i1):
        n, b = it // nb, it % nb
        q0 = b * blk
        q1 = min(npix, q0 + blk)
        nq = q1 - q0
        for q in range(nq):
            acc[q] = 0
        for c in range(-half, chans):
            hc = c + half                          # channel hc enters the window
            if hc < chans:
                rr = ratio[hc % size]
                pp = pows[hc % size]
                sr = scale[n, hc, q0:q1]
                neg_pow_row(sr, pp, nq, beta, one)
                xr = x[n, hc, q0:q1]
                gr = dy[n, hc, q0:q1]
                for q in range(nq):
                    r = gr[q] * (xr[q] * pp[q]) / sr[q]
                    rr[q] = r
                    acc[q] += r
            if c < 0:
                continue
            pp = pows[c % size]
            xr = x[n, c, q0:q1]
            gr = dy[n, c, q0:q1]
            dr = dx[n, c, q0:q1]
            for q in range(nq):
                dr[q] = gr[q] * pp[q] - coeff * (acc[q] * xr[q])
            tc = c - half                          # channel tc leaves the window
            if tc >= 0:
                rr = ratio[tc % size]
                for q in range(nq):
                    acc[q] -= rr[q]
