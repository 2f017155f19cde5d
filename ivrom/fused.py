"""The fused engine: IVROM's per-slab work as compiled loops (numba).

The NumPy engine (:mod:`ivrom.compositing` with the layouts of :mod:`ivrom.classification`)
spends ~90 whole-window array passes per slab, each through memory. Here a slab is composited
tile by tile: a tile's voxel rows are classified into a small scratch buffer, then each pixel
row runs as a few short loops whose intermediates stay in cache. Classification itself moves
into the loop: a slab's σ_t, albedo, gradient and shading (Li et al. 2008, eqs. 8, 10, 15) are
computed from the scalar values as the slab is composited, so each principal axis needs only
the volume itself, laid out so that its slices' rows are contiguous (:class:`AxisVolume`),
instead of ~14–28 bytes of classified channels per voxel. The image is the NumPy engine's to
float32 rounding (``tests/test_fused.py``).

Threads: the rows of the intermediate image are cut into tiles of ``TILE`` rows, which one
worker per thread takes round-robin with its own preallocated scratch (``TILE + 1`` voxel rows
of 9 channels); each pixel belongs to one tile, so the image does not depend on the thread
count.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numba
import numpy as np
from numba import njit, prange
from numba.extending import overload

from ivrom.classification import TransferTable
from ivrom.compositing import ViewTerms
from ivrom.frames import VolumeGeometry
from ivrom.light import MAX_DEPTH, LightVolume, _bracket, _union, bracket_linear
from ivrom.shearwarp import ImagePlane, factorize, sample_positions

__all__ = [
    "AxisVolume",
    "axis_volume",
    "composite_fused",
    "gradient_peak",
    "light_volume_fused",
    "pad_layout",
    "set_threads",
]

#: Intermediate-image rows per parallel tile (their voxel rows are classified once per tile).
TILE = 16

# Shadow modes and light sources, as integers for the compiled loops.
_SHADOW = {"none": 0, "exact": 1, "paper": 2}
_LIGHT_NONE, _LIGHT_BUFFER, _LIGHT_VOLUME = 0, 1, 2

# numba's default threading layer must not be entered from two Python threads at once.
_LOCK = threading.Lock()


def set_threads(n: int) -> None:
    """Worker threads for the compiled loops (capped at numba's pool size)."""
    numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))


# -- float16 storage as raw bits (numba has no float16 arithmetic on the CPU) ---------------
def _f32(x):
    """A stored value as float32: float16 bits (uint16) are decoded, float32 passes."""


@overload(_f32)
def _f32_impl(x):
    from numba.core import types

    if isinstance(x, types.Integer):

        def decode(x):
            # As ivrom.classification.as_float32: the 15 exponent-and-mantissa bits shifted into
            # float32's places are the value times 2^-112 (non-negative data: no sign bit).
            u = np.uint32(x) & np.uint32(0x7FFF)
            return np.uint32(u << np.uint32(13)).view(np.float32) * np.float32(2.0**112)

        return decode
    return lambda x: np.float32(x)


def _f32_signed(x):
    """:func:`_f32` for data that may be negative (extrapolated optical depths)."""


@overload(_f32_signed)
def _f32_signed_impl(x):
    from numba.core import types

    if isinstance(x, types.Integer):

        def decode(x):
            u = np.uint32(x)
            mag = np.uint32((u & np.uint32(0x7FFF)) << np.uint32(13)).view(np.float32)
            v = mag * np.float32(2.0**112)
            return -v if (u & np.uint32(0x8000)) != 0 else v

        return decode
    return lambda x: np.float32(x)


@njit(cache=True, inline="always", error_model="numpy")
def _f16_bits(x):
    """float32 → float16 bits, round half to even, as ``ivrom.classification.as_storage``."""
    u = np.float32(x).view(np.uint32)
    sign = np.uint32((u >> np.uint32(16)) & np.uint32(0x8000))
    a = np.uint32(u & np.uint32(0x7FFFFFFF))
    mag = a.view(np.float32)
    h = np.int64(a) + 0x0FFF + ((np.int64(a) >> 13) & 1)
    hi = (h >> 13) - (112 << 10)
    hi = min(max(hi, 0), 0x7C00)
    # Below 2^-14: the subnormal m · 2^-24, m = round-half-even(x · 2^24); a select, not a
    # branch, so the loops around it vectorize.
    sub = np.int64(np.rint(mag * np.float32(2.0**24)))
    tiny = (0 < hi < 0x0400) or (mag > 0 and hi == 0)
    hi = sub if tiny else hi
    return np.uint16(hi) | np.uint16(sign)


def _store(dst, k, j, i, x):
    """``dst[k, j, i] = x``, float16 bits (uint16) encoded, float32 as it is."""


@overload(_store)
def _store_impl(dst, k, j, i, x):
    from numba.core import types

    if isinstance(dst.dtype, types.Integer):

        def put(dst, k, j, i, x):
            dst[k, j, i] = _f16_bits(x)

        return put

    def put32(dst, k, j, i, x):
        dst[k, j, i] = np.float32(x)

    return put32


# -- exp and expm1, inlined ----------------------------------------------------------------
@njit(cache=True, inline="always", error_model="numpy")
def _exp_parts(x):
    """``(2^k, expm1(r))`` with ``x = k ln 2 + r``, ``|r| ≤ ln 2 / 2``: float32 exp and expm1
    to ~1.5 ulp in a few multiplications, where numba's libm calls cost 3–7 ns a value.

    Cody–Waite reduction (ln 2 split in a 13-bit head and a tail, so ``k ln2_hi`` is exact)
    and the Taylor series of expm1 to ``r^7/7!`` (remainder below 2e-8 relative at ``|r| ≤
    0.347``). ``x`` is clamped to [−41, 88]: ``e^{−41} ≈ 1.6e-18`` is :data:`TINY`, and
    products stay clear of underflow (see :data:`TINY`).
    """
    x = min(max(x, np.float32(-41.0)), np.float32(88.0))
    k = np.float32(np.rint(x * np.float32(1.4426950408889634)))
    r = x - k * np.float32(0.693145751953125)
    r = r - k * np.float32(1.428606765330187e-06)
    p = np.float32(1.0 / 5040.0)
    p = p * r + np.float32(1.0 / 720.0)
    p = p * r + np.float32(1.0 / 120.0)
    p = p * r + np.float32(1.0 / 24.0)
    p = p * r + np.float32(1.0 / 6.0)
    p = p * r + np.float32(0.5)
    p = p * r * r + r
    two_k = np.uint32((np.int32(k) + 127) << 23).view(np.float32)
    return two_k, p


@njit(cache=True, inline="always", error_model="numpy")
def _exp(x):
    """``e^x`` (float32)."""
    t, p = _exp_parts(x)
    return t * (np.float32(1.0) + p)


@njit(cache=True, inline="always", error_model="numpy")
def _expm1(x):
    """``e^x − 1`` (float32), accurate for small ``|x|``: ``2^k expm1(r) + (2^k − 1)``."""
    t, p = _exp_parts(x)
    return t * p + (t - np.float32(1.0))


# -- classification in the loop --------------------------------------------------------------
@njit(cache=True, inline="always", error_model="numpy")
def _transfer(v, tab, base, slope, kink, xp, fp, bends=True):
    """σ_t and RGB albedo at value ``v``: the piecewise-linear transfer function of
    :func:`ivrom.classification.evaluate_transfer`, without its per-value branch.

    ``tab = (lo, hi, 1/step, step, mode)`` (float32); ``base``, ``slope`` (nb + 1, 4) per bin;
    ``bends``: apply the bends (callers pass ``tab[4] != 0`` read before their loops, so that
    the test is loop-invariant);
    a bin holding one control point at ``split`` bends there: ``kink[b] = (split, Δslope × 4)``
    adds ``Δslope · max(t − split, 0)``; ``mode`` 0: no bin bends. ``xp``, ``fp`` (the control
    points) are carried for the callers' signatures. Data-dependent branches here would stop the
    loops around it from vectorizing.
    """
    lo, top, inv_step, step = tab[0], tab[1], tab[2], tab[3]
    t = min(max(np.float32(v), lo), top) - lo
    t = t * inv_step
    bf = np.floor(t)
    b = np.int64(bf)
    t = (t - bf) * step
    s = slope[b, 0] * t + base[b, 0]
    r = slope[b, 1] * t + base[b, 1]
    g = slope[b, 2] * t + base[b, 2]
    bl = slope[b, 3] * t + base[b, 3]
    if bends:
        over = max(t - kink[b, 0], np.float32(0.0))
        s += kink[b, 1] * over
        r += kink[b, 2] * over
        g += kink[b, 3] * over
        bl += kink[b, 4] * over
    return s, r, g, bl


#: Values below this are flushed to zero (or held there): a float32 product that underflows
#: costs ~100× a normal one on x86 (a microcode assist), and nothing this small changes an
#: image. Its square (1e-36) is still a normal float32.
TINY = np.float32(1e-18)


@njit(cache=True, inline="always", error_model="numpy")
def _powi(x, n_int):
    """``x**n`` for an integer ``0 ≤ n < 2048`` by binary exponentiation over a fixed 11 bits
    (the products of :func:`ivrom.classification.power`, in its order; a fixed trip count, so
    the loops around it vectorize). Powers are held at ≥ :data:`TINY` (no subnormals), an
    absolute change below 1e-18."""
    result = np.float32(1.0)
    base = x
    for bit in range(11):
        if (n_int >> bit) & 1:
            result = max(result * base, TINY)
        base = max(base * base, TINY)
    return result


@njit(cache=True, inline="always", error_model="numpy")
def _copy_clamped(dst, src, start):
    """``dst[q] = src[clip(start + q, 0, len(src) − 1)]``: a contiguous copy in the middle,
    the edge values repeated outside."""
    n, m = dst.size, src.size
    qa = min(max(-start, 0), n)
    qb = max(min(m - start, n), qa)
    for q in range(qa):
        dst[q] = src[0]
    dst[qa:qb] = src[start + qa : start + qb]
    for q in range(qb, n):
        dst[q] = src[m - 1]


@njit(cache=True, inline="always", error_model="numpy")
def _fill_row(S, r, wk, first, vr, c_lo, ncols, ni, j_in, tables, sh, n_int, ind, f_k, f_j, shaded):
    """Classify one voxel row into the scratch ``S`` (9, rows, cols) at row ``r``: σ_t (0 in
    the pad), direct colour ``albedo · S`` (eqs. 8, 10) and indirect colour ``albedo · w_I``,
    for voxel columns ``c_lo + q``; ``first``: write, else blend in with weight ``wk``.

    ``vr`` (5, ≥ cols + 2): the row's values from column ``c_lo − 1`` on, edge-clamped, then the
    rows at ``k − 1``, ``k + 1``, ``j − 1``, ``j + 1``; ``f_k``, ``f_j``: their central
    difference factors (one-sided at the ends, as ``np.gradient``). Pad columns take the edge
    voxel's colours (set by the caller).
    """
    tab, base, slope, kink, xp, fp = tables
    u = np.float32(1.0) - wk
    l_k, l_j, l_i, h_k, h_j, h_i = sh[2], sh[3], sh[4], sh[5], sh[6], sh[7]
    c_w, inv_hi = sh[1], sh[10]
    v_lo, v_scale = ind[1], ind[2]
    v0, vkm, vkp, vjm, vjp = vr[0], vr[1], vr[2], vr[3], vr[4]
    bends = tab[4] != 0
    for q in range(ncols):
        i = c_lo + q
        val = v0[q + 1]
        sg, ar, ag, ab = _transfer(val, tab, base, slope, kink, xp, fp, bends)
        if not (j_in and 0 <= i < ni):
            sg = np.float32(0.0)
        shade = np.float32(1.0)
        if shaded:
            f_i = inv_hi * (np.float32(0.5) if 0 < i < ni - 1 else np.float32(1.0))
            gk = (vkp[q + 1] - vkm[q + 1]) * f_k
            gj = (vjp[q + 1] - vjm[q + 1]) * f_j
            gi = (v0[q + 2] - v0[q]) * f_i
            rr = np.float32(math.sqrt(gk * gk + gj * gj + gi * gi))
            w = min(rr * c_w, np.float32(1.0))
            inv = np.float32(1.0) / max(rr, TINY)
            gl = abs(gk * l_k + gj * l_j + gi * l_i) * inv
            gh = abs(gk * h_k + gj * h_j + gi * h_i) * inv
            if n_int >= 0:
                ph = _powi(gh, n_int)
            else:
                ph = np.float32(math.pow(gh, sh[11]))
            # Li et al. 2008, eqs. (8) and (10): S = (1 − w) + w (|N·ω'| + |N·h|^n).
            shade = (gl + ph - np.float32(1.0)) * w + np.float32(1.0)
        wi = min(max((val - v_lo) * v_scale, np.float32(0.0)), np.float32(1.0))
        if first:
            S[0, r, q] = sg
            S[1, r, q] = ar * shade
            S[2, r, q] = ag * shade
            S[3, r, q] = ab * shade
            S[4, r, q] = ar * wi
            S[5, r, q] = ag * wi
            S[6, r, q] = ab * wi
        else:
            S[0, r, q] = S[0, r, q] * u + sg * wk
            S[1, r, q] = S[1, r, q] * u + ar * shade * wk
            S[2, r, q] = S[2, r, q] * u + ag * shade * wk
            S[3, r, q] = S[3, r, q] * u + ab * shade * wk
            S[4, r, q] = S[4, r, q] * u + ar * wi * wk
            S[5, r, q] = S[5, r, q] * u + ag * wi * wk
            S[6, r, q] = S[6, r, q] * u + ab * wi * wk


@njit(cache=True, inline="always", error_model="numpy")
def _vshape(va, swap):
    """``(nk, nj, ni)`` of a volume held as ``[k, j, i]`` or, with ``swap``, ``[j, k, i]``."""
    if swap:
        return va.shape[1], va.shape[0], va.shape[2]
    return va.shape[0], va.shape[1], va.shape[2]


@njit(cache=True, inline="always", error_model="numpy")
def _vrow(va, swap, k, j):
    """Row ``(k, j)`` of the volume: a C-contiguous view either way (see :class:`AxisVolume`)."""
    if swap:
        return va[j, k]
    return va[k, j]


@njit(cache=True, inline="always", error_model="numpy")
def _load_rows(vr, va, swap, ak, jc, c_lo, n, shaded):
    """``_fill_row``'s ``vr`` (its first ``n`` columns) for slice ``ak``, row ``jc``, and its
    difference factors."""
    nk, nj, _ni = _vshape(va, swap)
    start = c_lo - 1
    _copy_clamped(vr[0, :n], _vrow(va, swap, ak, jc), start)
    f_k = np.float32(0.0 if nk < 2 else (0.5 if 0 < ak < nk - 1 else 1.0))
    f_j = np.float32(0.0 if nj < 2 else (0.5 if 0 < jc < nj - 1 else 1.0))
    if shaded:
        _copy_clamped(vr[1, :n], _vrow(va, swap, max(ak - 1, 0), jc), start)
        _copy_clamped(vr[2, :n], _vrow(va, swap, min(ak + 1, nk - 1), jc), start)
        _copy_clamped(vr[3, :n], _vrow(va, swap, ak, max(jc - 1, 0)), start)
        _copy_clamped(vr[4, :n], _vrow(va, swap, ak, min(jc + 1, nj - 1)), start)
    return f_k, f_j


# -- the view's slabs ------------------------------------------------------------------------
@njit(cache=True, inline="always", error_model="numpy")
def _row_span(row_cols, a0, a1, w, j_lo, j_hi, nj):
    """First and last non-zero column over voxel rows ``j_lo..j_hi`` of slices ``a0`` (and
    ``a1`` when ``w > 0``); (−1, −1) when all are empty."""
    c_lo, c_hi = 1 << 30, -1
    for j in range(max(j_lo, 0), min(j_hi, nj - 1) + 1):
        lo = row_cols[a0, j, 0]
        if lo >= 0:
            c_lo = min(c_lo, lo)
            c_hi = max(c_hi, row_cols[a0, j, 1])
        if w > 0:
            lo = row_cols[a1, j, 0]
            if lo >= 0:
                c_lo = min(c_lo, lo)
                c_hi = max(c_hi, row_cols[a1, j, 1])
    if c_hi < 0:
        return -1, -1
    return c_lo, c_hi


@njit(parallel=True, cache=True, error_model="numpy")
def _composite_slab(
    out,
    va,
    ak,
    w,
    row_cols,
    win,
    shift,
    frac,
    tab,
    base,
    slope,
    kink,
    xp,
    fp,
    sh,
    n_int,
    ind,
    flags,
    model,
    T,
    F,
    lshift,
    lfrac,
    LD,
    LI,
    lvk,
    lvw,
    scratch,
    rows,
):
    """Composite one slab into ``out`` (7, Hi, Wi): Li et al. 2008, eqs. (16)–(20).

    ``ak = (a0, a1)`` layout slices and ``w`` the weight of ``a1``; ``win = (lo, hi, a_lo,
    a_hi)`` pixels; ``shift = (y0, x0)``, ``frac = (fy, fx)``: pixel ``(b, a)`` samples voxel
    position ``(b + y0 + fy, a + x0 + fx)``. ``flags = (direct, light, use_rows, behind,
    swap)`` (``swap``: ``va`` is held ``[j, k, i]``);
    ``model = (−Δs_v, ρ, shadow, σ_i/σ_t, early termination)``. The light: the buffer ``T`` and
    indirect factor ``F`` read at ``(b + ly, a + lx) + lfrac`` (``lshift = (ly, lx, F_b0,
    F_a0)``), or the light volume: its optical depth ``LD`` read at the slab's front and back
    faces (``lvk = (a0, a1, y0, x0)`` per face, ``lvw = (w, fy, fx)`` per face, as
    :func:`ivrom.light.depth_window`) and its indirect factor ``LI`` interpolated with the
    colours.

    Each pixel row runs as a few branch-free loops over its pixels (the mode tests sit outside
    them), which the compiler vectorizes. ``scratch`` (workers, 9, TILE + 1, cols) and ``rows``
    (workers, 10, cols) are each worker's buffers, ``cols ≥ ni + 4``.
    """
    lo, hi, a_lo, a_hi = win[0], win[1], win[2], win[3]
    y0, x0 = shift[0], shift[1]
    fy, fx = frac[0], frac[1]
    lfy, lfx = lfrac[0], lfrac[1]
    swap = flags[4] != 0
    _nk, nj, ni = _vshape(va, swap)
    a0, a1 = ak[0], ak[1]
    direct, light, use_rows, behind = flags[0] != 0, flags[1], flags[2] != 0, flags[3] != 0
    neg_ds, rho, shadow, ratio, et = model[0], model[1], int(model[2]), model[3], model[4]
    if behind:
        et = np.float32(0.0)
    has_ind = ind[0] != 0
    shaded = direct and sh[0] != 0
    wk = np.float32(w)
    one = np.float32(1.0)
    tables = (tab, base, slope, kink, xp, fp)
    # sh[8], sh[9]: 1 / h_k and 1 / h_j; _load_rows gives 0.5, 1 or 0 per position.
    n_tiles = (hi - lo + TILE - 1) // TILE
    n_workers = scratch.shape[0]
    # One worker per thread, each with its own preallocated scratch (allocating per tile
    # costs page faults), taking tiles round-robin.
    for wkr in prange(n_workers):
        S_all, R = scratch[wkr], rows[wkr]
        for t in range(wkr, n_tiles, n_workers):
            b_lo = lo + t * TILE
            b_hi = min(b_lo + TILE, hi)
            # Voxel rows b + y0 and b + y0 + 1 (unpadded) for the tile's pixel rows.
            j_base = b_lo + y0
            nrows = b_hi - b_lo + 1
            # Pixel a reads voxel columns a + x0 and a + x0 + 1: c_lo..c_hi inclusive.
            c_lo, c_hi = a_lo + x0, a_hi + x0
            if use_rows:
                s_lo, s_hi = _row_span(row_cols, a0, a1, w, j_base, j_base + nrows - 1, nj)
                if s_hi < 0:
                    continue
                c_lo, c_hi = max(c_lo, s_lo - 1), min(c_hi, s_hi + 1)
                if c_lo >= c_hi:
                    continue
            ncols = c_hi - c_lo + 1
            # Whole C-contiguous buffers: views of part of them would lose the unit stride the
            # compiler needs to vectorize.
            S = S_all
            vr = R[0:5]
            f_k = sh[8]
            f_j = sh[9]
            for r in range(nrows):
                j = j_base + r
                jc = min(max(j, 0), nj - 1)
                j_in = 0 <= j < nj
                # The slab's slice a0, then (between slices) a1 blended in with weight w.
                for which in range(2 if wk > 0 else 1):
                    a = a0 if which == 0 else a1
                    fk, fj = _load_rows(vr, va, swap, a, jc, c_lo, ncols + 2, shaded)
                    _fill_row(
                        S,
                        r,
                        wk,
                        which == 0,
                        vr,
                        c_lo,
                        ncols,
                        ni,
                        j_in,
                        tables,
                        sh,
                        n_int,
                        ind,
                        fk * f_k,
                        fj * f_j,
                        shaded,
                    )
                # Pad columns take the edge voxel's colours (σ_t stays 0).
                if c_lo < 0:
                    for c in range(1, 7):
                        S[c, r, 0] = S[c, r, 1]
                if c_hi >= ni:
                    for c in range(1, 7):
                        S[c, r, ncols - 1] = S[c, r, ncols - 2]
                if light == _LIGHT_VOLUME:
                    for q in range(ncols):
                        i = min(max(c_lo + q, -1), ni) + 1
                        li = _f32(LI[a0, j + 1, i]) if has_ind else np.float32(0.0)
                        if wk > 0 and has_ind:
                            li = li * (one - wk) + _f32(LI[a1, j + 1, i]) * wk
                        S[8, r, q] = li
            nt, trans, alpha, tvs, wgt = R[5], R[6], R[7], R[8], R[9]
            gy = one - fy
            gx = one - fx
            for b in range(b_lo, b_hi):
                p_lo, p_hi = a_lo, a_hi
                if use_rows:
                    s_lo, s_hi = _row_span(row_cols, a0, a1, w, b + y0, b + y0 + 1, nj)
                    if s_hi < 0:
                        continue
                    p_lo, p_hi = max(p_lo, s_lo - 1 - x0), min(p_hi, s_hi - x0 + 1)
                n = p_hi - p_lo
                if n <= 0:
                    continue
                rr = b - b_lo
                q0 = p_lo + x0 - c_lo
                # Row views: every index below is a loop counter, so loads are contiguous.
                s0, s1 = S[0, rr, q0 : q0 + n + 1], S[0, rr + 1, q0 : q0 + n + 1]
                tv_row = out[6, b, p_lo:p_hi]
                for m in range(n):
                    top = s0[m] * gy + s1[m] * fy
                    bot = s0[m + 1] * gy + s1[m + 1] * fy
                    neg_tau = (top * gx + bot * fx) * neg_ds
                    two_k, pm = _exp_parts(neg_tau)
                    nt[m] = neg_tau
                    trans[m] = two_k * (one + pm)
                    # α = 1 − e^{−τ}, from the same reduction (accurate for small τ).
                    alpha[m] = -(two_k * pm + (two_k - one))
                    tv = tv_row[m]
                    # A stopped ray gets exactly zero transmittance (see ivrom.compositing).
                    tvs[m] = tv if tv >= et else np.float32(0.0)
                if direct:
                    if shadow != 0 and light == _LIGHT_BUFFER:
                        ly, lx = b + lshift[0], p_lo + lshift[1]
                        t0, t1 = T[ly, lx : lx + n + 1], T[ly + 1, lx : lx + n + 1]
                        for m in range(n):
                            top = t0[m] * (one - lfy) + t1[m] * lfy
                            bot = t0[m + 1] * (one - lfy) + t1[m + 1] * lfy
                            wgt[m] = _exp(-(top * (one - lfx) + bot * lfx))
                    if shadow == 0:
                        for m in range(n):
                            wgt[m] = alpha[m]
                    elif light == _LIGHT_VOLUME:
                        tf, tb = R[0], R[1]
                        _depth_row(tf, LD, lvk[0:4], lvw[0:3], b, p_lo, n)
                        _depth_row(tb, LD, lvk[4:8], lvw[3:6], b, p_lo, n)
                        if shadow == 2:
                            # Li et al. 2008, eq. (16) as printed: lit by the light at its front.
                            for m in range(n):
                                wgt[m] = _exp(-max(tf[m], np.float32(0.0))) * alpha[m]
                        else:
                            # docs/design.md §2 (ivrom.light.in_slab_emission).
                            for m in range(n):
                                t_f = max(tf[m], np.float32(0.0))
                                tau_v = -nt[m]
                                x = tau_v + (max(tb[m], np.float32(0.0)) - t_f)
                                if abs(x) < np.float32(1e-4):
                                    phi = one - np.float32(0.5) * x
                                else:
                                    phi = -_expm1(-x) / x
                                wgt[m] = _exp(-t_f) * tau_v * phi
                    elif shadow == 2:
                        # Li et al. 2008, eq. (16) as printed: the slab lit by the light before it.
                        for m in range(n):
                            wgt[m] *= alpha[m]
                    elif not behind:
                        # docs/design.md §2: (1 − e^{−(1 + ρ)τ}) / (1 + ρ), attenuated in-slab.
                        c_rho = np.float32(-1.0) / (one + rho)
                        for m in range(n):
                            wgt[m] *= _expm1(nt[m] * (one + rho)) * c_rho
                    elif abs(one - rho) < 1e-6:
                        for m in range(n):
                            wgt[m] *= -nt[m] * _exp(nt[m])
                    else:
                        # τ (e^{−ρτ} − e^{−τ}) / (1 − ρ) = e^{−ρτ} (1 − e^{−(1 − ρ)τ}) / (1 − ρ).
                        gap = one - rho
                        for m in range(n):
                            wgt[m] *= _exp(rho * nt[m]) * -_expm1(gap * nt[m]) / gap
                    if not behind:
                        for m in range(n):
                            wgt[m] *= tvs[m]
                    for c in range(3):
                        _row_emit(
                            out[c, b, p_lo:p_hi],
                            S[1 + c, rr, q0 : q0 + n + 1],
                            S[1 + c, rr + 1, q0 : q0 + n + 1],
                            fy,
                            fx,
                            wgt,
                            trans,
                            n,
                            behind,
                        )
                if has_ind:
                    if light == _LIGHT_BUFFER:
                        ly = b + lshift[0] - lshift[2]
                        lx = p_lo + lshift[1] - lshift[3]
                        _row_bil(
                            wgt, F[ly, lx : lx + n + 1], F[ly + 1, lx : lx + n + 1], lfy, lfx, n
                        )
                    else:
                        _row_bil(
                            wgt, S[8, rr, q0 : q0 + n + 1], S[8, rr + 1, q0 : q0 + n + 1], fy, fx, n
                        )
                    # Li et al. 2008, eq. (20): α_now^I C_now^I (1 − O_pre^D) I_post^I I_a^I.
                    for m in range(n):
                        wgt[m] *= -_expm1(nt[m] * ratio)
                    if not behind:
                        for m in range(n):
                            wgt[m] *= tvs[m]
                    for c in range(3):
                        _row_emit(
                            out[3 + c, b, p_lo:p_hi],
                            S[4 + c, rr, q0 : q0 + n + 1],
                            S[4 + c, rr + 1, q0 : q0 + n + 1],
                            fy,
                            fx,
                            wgt,
                            trans,
                            n,
                            behind,
                        )
                for m in range(n):
                    t_new = tvs[m] * trans[m]
                    tv_row[m] = t_new if t_new >= TINY else np.float32(0.0)


@njit(cache=True, inline="always", error_model="numpy")
def _depth_row(dst, LD, k, wt, b, p_lo, n):
    """``dst[m]``: the light volume's optical depth (padded ``LD``) seen by pixel ``(b, p_lo + m)``
    at one face of the slab: slices ``k[0], k[1]`` with weights ``1 − wt[0], wt[0]`` (which may
    extrapolate), bilinear at voxel position ``(b + k[2], p + k[3]) + (wt[1], wt[2])``, indices
    clamped to the pad (:func:`ivrom.light.depth_window`)."""
    one = np.float32(1.0)
    nj2, ni2 = LD.shape[1], LD.shape[2]
    w1 = wt[0]
    w0 = one - w1
    fy, fx = wt[1], wt[2]
    r0 = min(max(b + k[2] + 1, 0), nj2 - 1)
    r1 = min(max(b + k[2] + 2, 0), nj2 - 1)
    for m in range(n):
        c = p_lo + m + k[3] + 1
        c0 = min(max(c, 0), ni2 - 1)
        c1 = min(max(c + 1, 0), ni2 - 1)
        acc = np.float32(0.0)
        for s, ws in ((k[0], w0), (k[1], w1)):
            top = _f32_signed(LD[s, r0, c0]) * (one - fy) + _f32_signed(LD[s, r1, c0]) * fy
            bot = _f32_signed(LD[s, r0, c1]) * (one - fy) + _f32_signed(LD[s, r1, c1]) * fy
            acc += ws * (top * (one - fx) + bot * fx)
        dst[m] = acc


@njit(cache=True, inline="always", error_model="numpy")
def _row_bil(dst, r0, r1, fy, fx, n):
    """``dst[m]`` = bilinear of rows ``r0``, ``r1`` at ``m + (fy, fx)``."""
    one = np.float32(1.0)
    for m in range(n):
        top = r0[m] * (one - fy) + r1[m] * fy
        bot = r0[m + 1] * (one - fy) + r1[m + 1] * fy
        dst[m] = top * (one - fx) + bot * fx


@njit(cache=True, inline="always", error_model="numpy")
def _row_emit(acc, r0, r1, fy, fx, wgt, trans, n, behind):
    """``acc += C · wgt`` front to back (eqs. 16–17), or ``acc ← C · wgt + acc · e^{−τ}``
    back to front (the over operator), ``C`` the colour interpolated from rows ``r0``, ``r1``."""
    one = np.float32(1.0)
    if behind:
        for m in range(n):
            top = r0[m] * (one - fy) + r1[m] * fy
            bot = r0[m + 1] * (one - fy) + r1[m + 1] * fy
            acc[m] = acc[m] * trans[m] + (top * (one - fx) + bot * fx) * wgt[m]
    else:
        for m in range(n):
            top = r0[m] * (one - fy) + r1[m] * fy
            bot = r0[m + 1] * (one - fy) + r1[m + 1] * fy
            acc[m] += (top * (one - fx) + bot * fx) * wgt[m]


# -- the light buffers -----------------------------------------------------------------------
@njit(parallel=True, cache=True, error_model="numpy")
def _light_begin(
    va, swap, ak, w, box, lfrac, tab, base, slope, kink, xp, fp, neg_ds, ratio, att_T, att_I
):
    """A slab's attenuation on the light plane over its box (eqs. 18–19): its optical depth
    along the light ``att_T = σ Δs_l`` (the direct buffer holds optical depth) and
    ``att_I = e^{−σ_i Δs_l}``, σ resampled at the light's shift as
    :func:`ivrom.shearwarp.resample_slice` does. Light pixel ``(t, s)`` of the window samples
    voxel position ``(r0 − 1 + t + fy, c0 − 1 + s + fx)``."""
    _nk, nj, ni = _vshape(va, swap)
    r0, c0 = box[0], box[2]
    h, wd = att_T.shape
    fy, fx = lfrac[0], lfrac[1]
    gy, gx = np.float32(1.0) - fy, np.float32(1.0) - fx
    wk = np.float32(w)
    bends = tab[4] != 0
    indirect = att_I.shape[0] > 1
    n_tiles = (h + TILE - 1) // TILE
    for t in prange(n_tiles):
        t_lo = t * TILE
        t_hi = min(t_lo + TILE, h)
        nrows = t_hi - t_lo + 1
        S = np.zeros((nrows, wd + 1), dtype=np.float32)
        vals = np.empty(wd + 1, dtype=np.float32)
        for r in range(nrows):
            j = r0 - 1 + t_lo + r
            if not 0 <= j < nj:
                continue
            srow = S[r]
            for which in range(2 if wk > 0 else 1):
                _copy_clamped(vals, _vrow(va, swap, ak[which], j), c0 - 1)
                for q in range(wd + 1):
                    i = c0 - 1 + q
                    sg = _transfer(vals[q], tab, base, slope, kink, xp, fp, bends)[0]
                    sg = sg if 0 <= i < ni else np.float32(0.0)
                    if wk <= 0:
                        srow[q] = sg
                    elif which == 0:
                        srow[q] = sg * (np.float32(1.0) - wk)
                    else:
                        srow[q] += sg * wk
        for r in range(t_lo, t_hi):
            s0, s1 = S[r - t_lo], S[r - t_lo + 1]
            at = att_T[r]
            for q in range(wd):
                top = s0[q] * gy + s1[q] * fy
                bot = s0[q + 1] * gy + s1[q + 1] * fy
                at[q] = (top * gx + bot * fx) * -neg_ds
            if indirect:
                ai = att_I[r]
                for q in range(wd):
                    ai[q] = _exp(at[q] * -ratio)


@njit(parallel=True, cache=True, error_model="numpy")
def _indirect_factor(I_cur, att_I, origin, region, post, F):
    """Eq. (20)'s light factor ``I_post · I_a`` (or ``I_a``) on the light-plane ``region =
    (b0, a0, h, w)`` into ``F`` (h, w): ``I_a`` averages ``I_post`` at the pixel with ``I_cur``
    there and at its four neighbours (:func:`ivrom.light.six_mean`), ``I_post = I_cur · att_I``
    where the slab lies (its window at ``origin``)."""
    b0, a0, h, wd = region[0], region[1], region[2], region[3]
    ob, oa = origin[0], origin[1]
    hh, ww = att_I.shape
    sixth = np.float32(1.0 / 6.0)
    for r in prange(h):
        y = b0 + r
        for q in range(wd):
            x = a0 + q
            cur = I_cur[y, x]
            i_post = cur
            if 0 <= y - ob < hh and 0 <= x - oa < ww:
                i_post = cur * att_I[y - ob, x - oa]
            i_a = (
                i_post + cur + I_cur[y - 1, x] + I_cur[y + 1, x] + I_cur[y, x - 1] + I_cur[y, x + 1]
            ) * sixth
            F[r, q] = i_a * i_post if post else i_a


@njit(parallel=True, cache=True, error_model="numpy")
def _light_end(T, I_cur, att_T, att_I, origin):
    """Attenuate the buffers by the slab (eqs. 18–19): the direct buffer's optical depth grows
    by the slab's, the indirect buffer is multiplied by its attenuation."""
    ob, oa = origin[0], origin[1]
    h, wd = att_T.shape
    indirect = att_I.shape[0] > 1
    for r in prange(h):
        t_row = T[ob + r, oa : oa + wd]
        for q in range(wd):
            t_row[q] += att_T[r, q]
        if indirect:
            i_row = I_cur[ob + r, oa : oa + wd]
            for q in range(wd):
                v = i_row[q] * att_I[r, q]
                i_row[q] = v if v >= TINY else np.float32(0.0)


@njit(parallel=True, cache=True, error_model="numpy")
def _store_light(
    va,
    swap,
    ak,
    T,
    F,
    read,
    frac,
    depth,
    tab,
    base,
    slope,
    kink,
    xp,
    fp,
    has_ind,
    k,
    direct,
    indirect,
):
    """Light-volume slice ``k``: the optical depth ``T`` read at voxel ``(j, i)`` + ``read``
    (+ ``frac``), plus ``σ depth`` into the voxel (``depth`` = 0 for eq. 16's ``I_pre``), and the
    indirect factor ``F`` (its region starts at pixel ``read``)."""
    _nk, nj, ni = _vshape(va, swap)
    ry, rx = read[0], read[1]
    fy, fx = frac[0], frac[1]
    bends = tab[4] != 0
    for j in prange(nj):
        row = _vrow(va, swap, ak, j)
        t0, t1 = T[j + ry, rx : rx + ni + 1], T[j + ry + 1, rx : rx + ni + 1]
        for i in range(ni):
            top = t0[i] * (np.float32(1.0) - fy) + t1[i] * fy
            bot = t0[i + 1] * (np.float32(1.0) - fy) + t1[i + 1] * fy
            tau = top * (np.float32(1.0) - fx) + bot * fx
            if depth > 0:
                sg = _transfer(row[i], tab, base, slope, kink, xp, fp, bends)[0]
                tau += sg * depth
            _store(direct, k, j, i, min(tau, np.float32(MAX_DEPTH)))
        if has_ind:
            f0, f1 = F[j], F[j + 1]
            for i in range(ni):
                top = f0[i] * (np.float32(1.0) - fy) + f1[i] * fy
                bot = f0[i + 1] * (np.float32(1.0) - fy) + f1[i + 1] * fy
                _store(indirect, k, j, i, top * (np.float32(1.0) - fx) + bot * fx)


# -- preprocessing ---------------------------------------------------------------------------
@njit(parallel=True, cache=True, error_model="numpy")
def _occupancy(va, swap, tab, base, slope, kink, xp, fp, row_cols, bounds):
    """Per slice and row, the first and last column with σ_t > 0, and each slice's box."""
    nk, nj, ni = _vshape(va, swap)
    bends = tab[4] != 0
    for k in prange(nk):
        r0, r1, cmin, cmax = -1, -1, 1 << 30, -1
        for j in range(nj):
            row = _vrow(va, swap, k, j)
            first, last = -1, -1
            for i in range(ni):
                if _transfer(row[i], tab, base, slope, kink, xp, fp, bends)[0] > 0:
                    if first < 0:
                        first = i
                    last = i
            row_cols[k, j, 0] = first
            row_cols[k, j, 1] = last
            if first >= 0:
                if r0 < 0:
                    r0 = j
                r1 = j
                cmin = min(cmin, first)
                cmax = max(cmax, last)
        if r0 >= 0:
            bounds[k, 0] = r0
            bounds[k, 1] = r1
            bounds[k, 2] = cmin
            bounds[k, 3] = cmax


@njit(parallel=True, cache=True, error_model="numpy")
def _grad_peak_sq(v, inv_h):
    """max |∇v|² over the volume (central differences, one-sided at the borders), row by row
    with :func:`_load_rows`."""
    nz, ny, nx = v.shape
    best = np.zeros(nz, dtype=np.float32)
    for z in prange(nz):
        vr = np.empty((5, nx + 2), dtype=np.float32)
        m = np.float32(0.0)
        for y in range(ny):
            f_z, f_y = _load_rows(vr, v, False, z, y, 0, nx + 2, True)
            f_z, f_y = f_z * inv_h[0], f_y * inv_h[1]
            for x in range(nx):
                f_x = inv_h[2] * (np.float32(0.5) if 0 < x < nx - 1 else np.float32(1.0))
                if nx < 2:
                    f_x = np.float32(0.0)
                gz = (vr[2, x + 1] - vr[1, x + 1]) * f_z
                gy = (vr[4, x + 1] - vr[3, x + 1]) * f_y
                gx = (vr[0, x + 2] - vr[0, x]) * f_x
                m = max(m, gx * gx + gy * gy + gz * gz)
        best[z] = m
    return best.max()


@njit(parallel=True, cache=True, error_model="numpy")
def _pad_copy(src, dst):
    """``dst[k, 1 + j, 1 + i] = src[k, j, i]`` for a strided ``src``, edge values repeated into
    the one-voxel pad of ``dst`` (nk, nj + 2, ni + 2). Tiles of 32 × 32 in ``(k, i)``, so that
    whichever of the two is ``src``'s contiguous axis, reads and writes stay in cache lines."""
    nk, nj, ni = src.shape
    for j in prange(nj):
        for k0 in range(0, nk, 32):
            for i0 in range(0, ni, 32):
                for i in range(i0, min(i0 + 32, ni)):
                    for k in range(k0, min(k0 + 32, nk)):
                        dst[k, j + 1, i + 1] = src[k, j, i]
    for k in prange(nk):
        for i in range(1, ni + 1):
            dst[k, 0, i] = dst[k, 1, i]
            dst[k, nj + 1, i] = dst[k, nj, i]
        for j in range(nj + 2):
            dst[k, j, 0] = dst[k, j, 1]
            dst[k, j, ni + 1] = dst[k, j, ni]


def pad_layout(a: np.ndarray) -> np.ndarray:
    """A ``[k, j, i]`` view (any strides; float32 or float16) as a C-contiguous array padded by
    one edge voxel on every side of ``j`` and ``i``: a light volume in a view's layout."""
    nk, nj, ni = a.shape
    f16 = a.dtype == np.float16
    src = a.view(np.uint16) if f16 else a
    dst = np.empty((nk, nj + 2, ni + 2), dtype=src.dtype)
    with _LOCK:
        _pad_copy(src, dst)
    return dst.view(np.float16) if f16 else dst


@njit(parallel=True, cache=True, error_model="numpy")
def _transpose_copy(src, dst):
    """``dst[k, j, i] = src[k, j, i]`` for a strided ``src``, in cache-sized tiles."""
    nk, nj, ni = src.shape
    for k in prange(nk):
        for j0 in range(0, nj, 32):
            for i0 in range(0, ni, 32):
                for j in range(j0, min(j0 + 32, nj)):
                    for i in range(i0, min(i0 + 32, ni)):
                        dst[k, j, i] = src[k, j, i]


@dataclass(frozen=True)
class AxisVolume:
    """The scalar volume laid out for views along one principal axis: all the fused engine
    keeps per axis.

    Attributes
    ----------
    axis : int
        Principal world axis (0 = x, 1 = y, 2 = z).
    world_axes : tuple of int
        World axes of ``(k, j, i)``.
    v : ndarray, C-contiguous float32
        Scalar values, ``[k, j, i]`` (``k`` increasing with the array index) or, with ``swap``,
        ``[j, k, i]``: both keep each row ``(k, j)`` contiguous along ``i``, so views along y
        read the ``[z, y, x]`` volume itself and only views along x need a transposed copy.
    swap : bool
        ``v`` is held ``[j, k, i]``.
    spacing_kji : tuple of float
        World units per voxel along ``(k, j, i)``.
    bounds : ndarray, shape (nk, 4)
        Non-zero box of each slice, ``(r0, r1, c0, c1)`` inclusive, −1 when empty.
    row_cols : ndarray, shape (nk, nj, 2)
        First and last column with σ_t > 0 in each row (−1 when empty).
    """

    axis: int
    world_axes: tuple[int, int, int]
    v: np.ndarray
    swap: bool
    spacing_kji: tuple[float, float, float]
    bounds: np.ndarray
    row_cols: np.ndarray

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(nk, nj, ni)``."""
        a, b, c = (int(n) for n in self.v.shape)
        return (b, a, c) if self.swap else (a, b, c)


#: Finest bin grid the compiled loops refine a transfer table to (see :func:`_table_args`).
MAX_BINS = 1 << 20


def _table_args(table: TransferTable) -> tuple:
    """The compiled loops' view of a :class:`~ivrom.classification.TransferTable`:
    ``(tab, base, slope, kink, xp, fp)`` (see :func:`_transfer`).

    The bins are the table's, halved until no bin holds two control points (up to
    :data:`MAX_BINS`; closer points than that share a bin's straight chord). A bin holding one
    control point bends there, so the lookup is the piecewise-linear function exactly, with no
    per-value branch.
    """
    nb = table.base.shape[0]
    step = float(table.step)
    lo = float(table.lo)
    xp = np.asarray(table.values, dtype=np.float64)
    fp = np.ascontiguousarray(table.table, dtype=np.float64)
    while True:
        top = lo + nb * step
        inner = xp[(xp > lo) & (xp < top)]
        b_of = np.clip(np.floor((inner - lo) / step).astype(int), 0, nb - 1)
        split = inner - (lo + b_of * step)
        keep = split > 1e-9 * max(1.0, abs(top))
        b_of, split, inner = b_of[keep], split[keep], inner[keep]
        counts = np.bincount(b_of, minlength=nb)
        if not (counts > 1).any() or nb * 2 > MAX_BINS:
            break
        nb, step = nb * 2, step / 2
    edges = lo + np.arange(nb + 1) * step
    at_edges = np.stack([np.interp(edges, xp, fp[:, c]) for c in range(4)], axis=-1)
    base = np.concatenate([at_edges[:-1], at_edges[-1:]])
    slope = np.concatenate([(at_edges[1:] - at_edges[:-1]) / step, np.zeros((1, 4))])
    kink = np.zeros((nb + 1, 5), dtype=np.float64)
    for b, x_c, sp in zip(b_of, inner, split, strict=True):
        if counts[b] > 1:
            continue
        f_c = np.array([np.interp(x_c, xp, fp[:, c]) for c in range(4)])
        s1 = (f_c - at_edges[b]) / sp
        slope[b] = s1
        kink[b, 0] = sp
        kink[b, 1:] = (at_edges[b + 1] - f_c) / (step - sp) - s1
    mode = 1.0 if kink[:, 1:].any() else 0.0
    tab = np.array([lo, lo + nb * step, 1.0 / step, step, mode], dtype=np.float32)
    return (
        tab,
        np.ascontiguousarray(base, dtype=np.float32),
        np.ascontiguousarray(slope, dtype=np.float32),
        np.ascontiguousarray(kink, dtype=np.float32),
        xp,
        fp,
    )


def axis_volume(
    v: np.ndarray, table: TransferTable, spacing_zyx: tuple[float, float, float], axis: int
) -> AxisVolume:
    """Lay ``v`` out for principal world axis ``axis`` and find its non-zero runs."""
    world_axes = (axis, *[w for w in (2, 1, 0) if w != axis])
    perm = tuple(2 - w for w in world_axes)
    v = np.ascontiguousarray(v, dtype=np.float32)
    swap = False
    if axis == 2:
        va = v
    elif axis == 1:
        # [k, j, i] = [y, z, x]: the [z, y, x] volume is [j, k, i].
        va, swap = v, True
    else:
        src = np.transpose(v, perm)
        va = np.empty(src.shape, dtype=np.float32)
        with _LOCK:
            _transpose_copy(src, va)
    nk, nj, _ni = (va.shape[1], va.shape[0], va.shape[2]) if swap else va.shape
    row_cols = np.full((nk, nj, 2), -1, dtype=np.int32)
    bounds = np.full((nk, 4), -1, dtype=np.int64)
    with _LOCK:
        _occupancy(va, swap, *_table_args(table), row_cols, bounds)
    spacing_xyz = tuple(spacing_zyx[::-1])
    return AxisVolume(
        axis=axis,
        world_axes=world_axes,
        v=va,
        swap=swap,
        spacing_kji=tuple(float(spacing_xyz[w]) for w in world_axes),
        bounds=bounds,
        row_cols=row_cols,
    )


def gradient_peak(v: np.ndarray, spacing_zyx: tuple[float, float, float]) -> float:
    """``max |∇v|`` (value units per world unit), as :func:`ivrom.classification.gradient`."""
    inv_h = np.array([1.0 / s for s in spacing_zyx], dtype=np.float32)
    v = np.asarray(v, dtype=np.float32)
    with _LOCK:
        peak_sq = _grad_peak_sq(v, inv_h)
    return float(np.sqrt(np.float32(peak_sq)))


_DUMMY2 = np.zeros((1, 1), dtype=np.float32)
_DUMMY3 = np.zeros((1, 1, 1), dtype=np.float32)


class _Buffers:
    """The interleaved light buffer on the light's plane: ``T`` holds the direct light's optical
    depth (read as ``e^{−T}``; see :class:`ivrom.light.LightPropagator`), ``I_cur`` the
    indirect light."""

    def __init__(self, plane: ImagePlane, ds_l: float, ratio: float, indirect: bool, post: bool):
        self.plane = plane
        self.neg_ds = np.float32(-ds_l)
        self.ratio = np.float32(ratio)
        self.T = np.zeros(plane.size, dtype=np.float32)
        self.indirect = indirect
        self.post = post
        self.I_cur = np.ones(plane.size, dtype=np.float32) if indirect else _DUMMY2
        # Preallocated once: a slab's box-sized temporaries would cost page faults per slab.
        n = plane.size[0] * plane.size[1]
        self._att = np.empty((2 if indirect else 1, n), dtype=np.float32)
        self._F = np.empty(n, dtype=np.float32)

    def begin(self, vol: AxisVolume, targs, a0, a1, w, box, c_l):
        r0, r1, c0, c1 = (int(x) for x in box)
        yl, xl = math.floor(c_l[0]), math.floor(c_l[1])
        frac = np.array([c_l[0] - yl, c_l[1] - xl], dtype=np.float32)
        size = (r1 - r0 + 2, c1 - c0 + 2)
        self.origin = np.array([r0 - 1 - yl, c0 - 1 - xl], dtype=np.int64)
        cells = size[0] * size[1]
        self.att_T = self._att[0, :cells].reshape(size)
        self.att_I = self._att[1, :cells].reshape(size) if self.indirect else _DUMMY2
        _light_begin(
            vol.v,
            vol.swap,
            np.array([a0, a1], dtype=np.int64),
            w,
            np.asarray(box, dtype=np.int64),
            frac,
            *targs,
            self.neg_ds,
            self.ratio,
            self.att_T,
            self.att_I,
        )

    def factor(self, region) -> np.ndarray:
        """Eq. (20)'s factor on ``region = (b0, a0, h, w)`` of the light plane."""
        if not self.indirect:
            return _DUMMY2
        F = self._F[: region[2] * region[3]].reshape(region[2], region[3])
        _indirect_factor(
            self.I_cur, self.att_I, self.origin, np.asarray(region, np.int64), self.post, F
        )
        return F

    def end(self):
        _light_end(self.T, self.I_cur, self.att_T, self.att_I, self.origin)


def _light_arg(arr):
    if arr is None:
        return _DUMMY3
    return arr.view(np.uint16) if arr.dtype == np.float16 else arr


def composite_fused(
    vol: AxisVolume,
    table: TransferTable,
    slabs: ViewTerms,
    kappa: np.ndarray,
    plane: ImagePlane,
    model,
    buffers: _Buffers | None = None,
    light_plane: ImagePlane | None = None,
    *,
    threads: int = 1,
    progress=None,
) -> np.ndarray:
    """Composite every slab into the intermediate image (:func:`ivrom.compositing.composite`'s
    contract: ``(7, Hi, Wi)`` float32, direct RGB, indirect RGB, transmittance)."""
    out = np.zeros((7, *plane.size), dtype=np.float32)
    out[6] = 1.0
    nk, nj, ni = vol.shape
    targs = _table_args(table)
    sh = np.zeros(12, dtype=np.float32)
    n_int = -1
    if slabs.direct and slabs.shading is not None:
        c, to_light, to_viewer, n = slabs.shading
        h = np.asarray(to_light, float) + np.asarray(to_viewer, float)
        hn = np.linalg.norm(h)
        h = h / hn if hn > 0 else np.zeros(3)
        wa = vol.world_axes
        sh[0] = 1.0
        sh[1] = c
        sh[2:5] = [to_light[a] for a in wa]
        sh[5:8] = [h[a] for a in wa]
        sh[8:11] = [1.0 / s for s in vol.spacing_kji]
        sh[11] = n
        n_int = int(n) if n == int(n) and 0 <= n <= 1024 else -1
    ind = np.zeros(3, dtype=np.float32)
    if slabs.indirect is not None:
        ind[:] = (1.0, slabs.indirect[0], slabs.indirect[1])
    light = _LIGHT_NONE
    if buffers is not None:
        light = _LIGHT_BUFFER
    elif slabs.light is not None:
        light = _LIGHT_VOLUME
    LD = _light_arg(slabs.light.get("depth") if slabs.light else None)
    LI = _light_arg(slabs.light.get("indirect") if slabs.light else None)
    shadow = _SHADOW[model.shadow]
    if not slabs.lit:
        shadow = 0
    mod = np.array(
        [-model.ds_v, model.rho, shadow, model.sigma_i_ratio, model.early_termination],
        dtype=np.float32,
    )
    flags = np.array(
        [slabs.direct, light, slabs.empty_space, model.from_behind, vol.swap], dtype=np.int64
    )
    order = range(kappa.size - 1, -1, -1) if model.from_behind else range(kappa.size)
    full = np.array([0, nj - 1, 0, ni - 1])
    hi_px, wi_px = plane.size
    if progress is None:
        progress = False
    from tqdm import tqdm

    set_threads(threads)
    workers = numba.get_num_threads()
    scratch = np.empty((workers, 9, TILE + 1, ni + 4), dtype=np.float32)
    rows = np.empty((workers, 10, ni + 4), dtype=np.float32)
    with _LOCK:
        for q in tqdm(order, desc="slices", disable=not progress, leave=False):
            kq = float(kappa[q])
            k0, k1, w = _bracket(kq, nk)
            a0 = nk - 1 - k0 if slabs.flip else k0
            a1 = nk - 1 - k1 if slabs.flip else k1
            if slabs.empty_space:
                b = vol.bounds
                box = _union(b[a0], b[a1]) if w > 0 else b[a0]
                if box[0] < 0:
                    continue
            else:
                box = full
            r0, r1, c0, c1 = (int(x) for x in box)
            c_v = plane.c(kq)
            y0, x0 = math.floor(c_v[0]), math.floor(c_v[1])
            lo, hi = max(0, r0 - 1 - y0), min(hi_px, r1 - y0 + 1)
            a_lo, a_hi = max(0, c0 - 1 - x0), min(wi_px, c1 - x0 + 1)
            lshift = np.zeros(4, dtype=np.int64)
            lfrac = np.zeros(2, dtype=np.float32)
            lvk = np.zeros(8, dtype=np.int64)
            lvw = np.zeros(6, dtype=np.float32)
            if light == _LIGHT_VOLUME and shadow != 0:
                for f, kf in enumerate((kq - 0.5 * model.h, kq + 0.5 * model.h)):
                    b0, b1, wf = bracket_linear(kf, nk)
                    cf = plane.c(kf)
                    yf, xf = math.floor(cf[0]), math.floor(cf[1])
                    s0 = nk - 1 - b0 if slabs.flip else b0
                    s1 = nk - 1 - b1 if slabs.flip else b1
                    lvk[4 * f : 4 * f + 4] = (s0, s1, yf, xf)
                    lvw[3 * f : 3 * f + 3] = (wf, cf[0] - yf, cf[1] - xf)
            F = _DUMMY2
            T = _DUMMY2
            if buffers is not None:
                c_l = light_plane.c(kq)
                buffers.begin(vol, targs, a0, a1, w, box, c_l)
                rel = (c_v[0] - c_l[0], c_v[1] - c_l[1])
                ly, lx = math.floor(rel[0]), math.floor(rel[1])
                lfrac[:] = (rel[0] - ly, rel[1] - lx)
                region = (lo + ly, a_lo + lx, hi - lo + 1, a_hi - a_lo + 1)
                F = buffers.factor(region)
                lshift[:] = (ly, lx, region[0], region[1])
                T = buffers.T
            _composite_slab(
                out,
                vol.v,
                np.array([a0, a1], dtype=np.int64),
                w,
                vol.row_cols,
                np.array([lo, hi, a_lo, a_hi], dtype=np.int64),
                np.array([y0, x0], dtype=np.int64),
                np.array([c_v[0] - y0, c_v[1] - x0], dtype=np.float32),
                *targs,
                sh,
                n_int,
                ind,
                flags,
                mod,
                T,
                F,
                lshift,
                lfrac,
                LD,
                LI,
                lvk,
                lvw,
                scratch,
                rows,
            )
            if buffers is not None:
                buffers.end()
    return out


def light_volume_fused(
    vol: AxisVolume,
    table: TransferTable,
    geometry: VolumeGeometry,
    d_l: np.ndarray,
    *,
    sigma_i_ratio: float,
    sample_spacing: float,
    shadow: str,
    indirect: bool,
    indirect_post: bool,
    dtype=np.float32,
    threads: int = 1,
) -> LightVolume:
    """:func:`ivrom.light.light_volume` with the fused loops (``vol`` is the light's axis)."""
    fac = factorize(geometry, d_l)
    nk, nj, ni = fac.shape
    kappa, h = sample_positions(nk, sample_spacing)
    plane = ImagePlane.covering(fac.shear, nj, ni, kappa)
    ds_l = fac.ds_world * h
    buffers = _Buffers(plane, ds_l, sigma_i_ratio, indirect, indirect_post)
    pos = (np.arange(nk) + 0.5) / h
    slab_of = np.clip(np.floor(pos).astype(int), 0, kappa.size - 1)
    depth_in = np.clip(pos - slab_of, 0.0, 1.0)
    store = np.uint16 if dtype == np.float16 else np.float32
    direct = np.empty((nk, nj, ni), dtype=store)
    ind = np.empty((nk, nj, ni), dtype=store) if indirect else np.empty((1, 1, 1), dtype=store)
    targs = _table_args(table)
    set_threads(threads)
    with _LOCK:
        for q, kq in enumerate(kappa):
            k0, k1, w = _bracket(kq, nk)
            a0 = nk - 1 - k0 if fac.flip else k0
            a1 = nk - 1 - k1 if fac.flip else k1
            box = _union(vol.bounds[a0], vol.bounds[a1]) if w > 0 else vol.bounds[a0]
            c = plane.c(kq)
            began = box[0] >= 0
            if began:
                buffers.begin(vol, targs, a0, a1, w, box, c)
            else:
                buffers.origin = np.zeros(2, dtype=np.int64)
                buffers.att_T = _DUMMY2[:0]
                buffers.att_I = _DUMMY2[:0]
            ry, rx = math.floor(-c[0]), math.floor(-c[1])
            frac = np.array([-c[0] - ry, -c[1] - rx], dtype=np.float32)
            F = buffers.factor((ry, rx, nj + 1, ni + 1)) if indirect else _DUMMY2
            for k in np.flatnonzero(slab_of == q):
                ak = nk - 1 - k if fac.flip else k
                depth = np.float32(ds_l * depth_in[k]) if shadow == "exact" else np.float32(0)
                _store_light(
                    vol.v,
                    vol.swap,
                    int(ak),
                    buffers.T,
                    F,
                    np.array([ry, rx], dtype=np.int64),
                    frac,
                    depth,
                    *targs,
                    indirect,
                    int(k),
                    direct,
                    ind,
                )
            if began:
                buffers.end()
    if dtype == np.float16:
        direct = direct.view(np.float16)
        ind = ind.view(np.float16)
    return LightVolume(
        depth=fac.unarrange(direct),
        indirect=fac.unarrange(ind) if indirect else None,
    )
