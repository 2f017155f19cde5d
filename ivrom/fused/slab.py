"""Compositing one view's slabs with the fused loops: Li et al. 2008, eqs. (16)–(20), tile by
tile, classifying each tile's voxel rows as it goes (:mod:`ivrom.compositing` is the NumPy
engine's).

The intermediate image's rows are cut into tiles of ``TILE`` rows, which one worker per thread
takes round-robin with its own preallocated scratch (``TILE + 1`` voxel rows of 9 channels);
each pixel belongs to one tile, so the image does not depend on the thread count. Within a tile
each pixel row runs as a few branch-free loops over its pixels (the mode tests sit outside
them), which the compiler vectorizes.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numba
import numpy as np
from numba import njit, prange
from tqdm import tqdm

from ivrom.classification import TransferTable
from ivrom.compositing import SlabModel, ViewTerms
from ivrom.fused.fastmath import LOCK, TINY, exp, f32, f32_signed, set_threads
from ivrom.fused.light import DUMMY2, DUMMY3, LightBuffers
from ivrom.fused.terms import (
    TermArgs,
    in_slab_emission_at,
    indirect_alpha_at,
    indirect_weight_at,
    opacity_at,
    shading_at,
    slab_emission_behind,
    slab_emission_front,
    slab_emission_paper_at,
)
from ivrom.fused.transfer import table_args, transfer_at
from ivrom.fused.volume import AxisVolume, load_rows
from ivrom.shearwarp import ImagePlane, box_union, bracket, bracket_linear

__all__ = ["composite_fused"]

#: Intermediate-image rows per parallel tile (their voxel rows are classified once per tile).
TILE = 16

# Shadow modes and light sources, as integers for the compiled loops.
_SHADOW = {"none": 0, "exact": 1, "paper": 2}
_LIGHT_NONE, _LIGHT_BUFFER, _LIGHT_VOLUME = 0, 1, 2

# The compiled loops take flat named tuples: numba's parallel loops accept no nested ones.

#: What a view composites, for the compiled loops: the terms composited (``direct``, ``shaded``,
#: ``has_ind``); the light source (``_LIGHT_*``) and shadow mode (``_SHADOW``); ``use_rows``:
#: skip transparent runs; ``behind``: back to front; ``swap``: the volume is held ``[j, k, i]``;
#: ``nj``, ``ni`` the slice size; ``neg_ds`` = −Δs_v (world units); ``rho`` the light's path
#: over the view's through a slab; ``ratio`` = σ_i / σ_t; ``et`` the early-termination threshold.
ViewArgs = namedtuple(
    "ViewArgs",
    "direct shaded has_ind light shadow use_rows behind swap nj ni neg_ds rho ratio et",
)

#: One slab: layout slices ``a0``, ``a1`` and the weight ``w`` of ``a1``; its pixels rows
#: ``lo..hi``, columns ``a_lo..a_hi`` (exclusive); pixel ``(b, a)`` samples voxel position
#: ``(b + y0 + fy, a + x0 + fx)``. Its front and back faces, where a light volume's depth is
#: read (:func:`ivrom.light.depth_window`): slices ``f0``, ``f1`` (``b0``, ``b1`` at the back)
#: with weights ``1 − fw``, ``fw`` (which may extrapolate), at voxel position ``(b + fy0 +
#: ffy, a + fx0 + ffx)``.
SlabArgs = namedtuple(
    "SlabArgs",
    "a0 a1 w lo hi a_lo a_hi y0 x0 fy fx f0 f1 fy0 fx0 fw ffy ffx b0 b1 by0 bx0 bw bfy bfx",
)

#: The light a slab receives. Interleaved buffer: its optical depth ``T`` and eq. (20)'s factor
#: ``F``, pixel ``(b, a)`` reading ``T`` at ``(b + ly, a + lx) + (lfy, lfx)`` and ``F`` from its
#: region's origin ``(f_b0, f_a0)``. Light volume: the padded depth ``LD`` read at the slab's
#: faces, the padded indirect factor ``LI`` with the colours.
LightArgs = namedtuple("LightArgs", "T F ly lx f_b0 f_a0 lfy lfx LD LI")


@njit(cache=True, inline="always", error_model="numpy")
def _fill_row(S, r, vr, X, TA, V, j_in, c_lo, ncols, wk, first, f_kj):
    """Classify one voxel row into the scratch ``S`` (9, rows, cols) at row ``r``: σ_t (0 in
    the pad), direct colour ``albedo · S`` (eqs. 8, 10) and indirect colour ``albedo · w_I``
    (eq. 12), for voxel columns ``c_lo + q``; ``first``: write, else blend in with weight ``wk``.

    ``vr`` (5, ≥ cols + 2): the row's values from column ``c_lo − 1`` on, edge-clamped, then the
    rows at ``k − 1``, ``k + 1``, ``j − 1``, ``j + 1``; ``f_kj``: their central difference
    factors (one-sided at the ends, as ``np.gradient``). Pad columns take the edge voxel's
    colours (set by the caller).
    """
    u = np.float32(1.0) - wk
    f_k, f_j = f_kj
    ni = V.ni
    inv_hi = TA.inv_hi
    v0, vkm, vkp, vjm, vjp = vr[0], vr[1], vr[2], vr[3], vr[4]
    bends = X.tab[4] != 0
    shaded = V.shaded
    for q in range(ncols):
        i = c_lo + q
        val = v0[q + 1]
        sg, ar, ag, ab = transfer_at(val, X, bends)
        if not (j_in and 0 <= i < ni):
            sg = np.float32(0.0)
        shade = np.float32(1.0)
        if shaded:
            f_i = inv_hi * (np.float32(0.5) if 0 < i < ni - 1 else np.float32(1.0))
            gk = (vkp[q + 1] - vkm[q + 1]) * f_k
            gj = (vjp[q + 1] - vjm[q + 1]) * f_j
            gi = (v0[q + 2] - v0[q]) * f_i
            shade = shading_at(gk, gj, gi, TA)
        wi = indirect_weight_at(val, TA)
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
def _row_span(row_cols, sl, j_lo, j_hi, nj):
    """First and last non-zero column over voxel rows ``j_lo..j_hi`` of the slab's slices;
    (−1, −1) when all are empty."""
    c_lo, c_hi = 1 << 30, -1
    for j in range(max(j_lo, 0), min(j_hi, nj - 1) + 1):
        lo = row_cols[sl.a0, j, 0]
        if lo >= 0:
            c_lo = min(c_lo, lo)
            c_hi = max(c_hi, row_cols[sl.a0, j, 1])
        if sl.w > 0:
            lo = row_cols[sl.a1, j, 0]
            if lo >= 0:
                c_lo = min(c_lo, lo)
                c_hi = max(c_hi, row_cols[sl.a1, j, 1])
    if c_hi < 0:
        return -1, -1
    return c_lo, c_hi


@njit(cache=True, inline="always", error_model="numpy")
def _classify_tile(S, R, va, sl, X, TA, V, L, j_base, nrows, c_lo, ncols):
    """The tile's voxel rows ``j_base ..`` classified into ``S`` over columns ``c_lo ..``, the
    light volume's indirect factor in channel 8."""
    nj, ni = V.nj, V.ni
    wk = np.float32(sl.w)
    one = np.float32(1.0)
    vr = R[0:5]
    f_k, f_j = TA.inv_hk, TA.inv_hj
    has_li = V.light == _LIGHT_VOLUME and V.has_ind
    for r in range(nrows):
        j = j_base + r
        jc = min(max(j, 0), nj - 1)
        j_in = 0 <= j < nj
        # The slab's slice a0, then (between slices) a1 blended in with weight w.
        for which in range(2 if wk > 0 else 1):
            a = sl.a0 if which == 0 else sl.a1
            fk, fj = load_rows(vr, va, V.swap, a, jc, c_lo, ncols + 2, V.shaded)
            _fill_row(S, r, vr, X, TA, V, j_in, c_lo, ncols, wk, which == 0, (fk * f_k, fj * f_j))
        # Pad columns take the edge voxel's colours (σ_t stays 0).
        if c_lo < 0:
            for c in range(1, 7):
                S[c, r, 0] = S[c, r, 1]
        if c_lo + ncols - 1 >= ni:
            for c in range(1, 7):
                S[c, r, ncols - 1] = S[c, r, ncols - 2]
        if V.light == _LIGHT_VOLUME:
            for q in range(ncols):
                i = min(max(c_lo + q, -1), ni) + 1
                li = f32(L.LI[sl.a0, j + 1, i]) if has_li else np.float32(0.0)
                if wk > 0 and has_li:
                    li = li * (one - wk) + f32(L.LI[sl.a1, j + 1, i]) * wk
                S[8, r, q] = li


@njit(cache=True, inline="always", error_model="numpy")
def _depth_row(dst, LD, s0, s1, y0, x0, w1, fy, fx, b, p_lo, n):
    """``dst[m]``: the light volume's optical depth (padded ``LD``) seen by pixel ``(b, p_lo +
    m)`` at one face of the slab: slices ``s0``, ``s1`` with weights ``1 − w1``, ``w1``, at voxel
    position ``(b + y0 + fy, a + x0 + fx)``, indices clamped to the pad
    (:func:`ivrom.light.depth_window`)."""
    one = np.float32(1.0)
    nj2, ni2 = LD.shape[1], LD.shape[2]
    w0 = one - w1
    r0 = min(max(b + y0 + 1, 0), nj2 - 1)
    r1 = min(max(b + y0 + 2, 0), nj2 - 1)
    for m in range(n):
        c = p_lo + m + x0 + 1
        c0 = min(max(c, 0), ni2 - 1)
        c1 = min(max(c + 1, 0), ni2 - 1)
        acc = np.float32(0.0)
        for s, ws in ((s0, w0), (s1, w1)):
            top = f32_signed(LD[s, r0, c0]) * (one - fy) + f32_signed(LD[s, r1, c0]) * fy
            bot = f32_signed(LD[s, r0, c1]) * (one - fy) + f32_signed(LD[s, r1, c1]) * fy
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


@njit(cache=True, inline="always", error_model="numpy")
def _row_optics(R, s0, s1, tv_row, sl, V, n):
    """The row's ``−τ`` (R[5]), transmittance (R[6]) and opacity (R[7]) through the slab, eq.
    (15), and the transmittance in front of it (R[8]), zero for a stopped ray."""
    nt, trans, alpha, tvs = R[5], R[6], R[7], R[8]
    fy, fx = sl.fy, sl.fx
    gy = np.float32(1.0) - fy
    gx = np.float32(1.0) - fx
    for m in range(n):
        top = s0[m] * gy + s1[m] * fy
        bot = s0[m + 1] * gy + s1[m + 1] * fy
        neg_tau = (top * gx + bot * fx) * V.neg_ds
        nt[m] = neg_tau
        trans[m], alpha[m] = opacity_at(neg_tau)
        tv = tv_row[m]
        # A stopped ray gets exactly zero transmittance (see ivrom.compositing).
        tvs[m] = tv if tv >= V.et else np.float32(0.0)


@njit(cache=True, inline="always", error_model="numpy")
def _direct_weight(R, sl, V, L, b, p_lo, n):
    """``α_now^D I_pre^D`` per unit colour on the row (R[9]): Li et al. 2008, eq. (16), exact
    (docs/design.md §2) or as printed, lit by the light buffer or the light volume."""
    nt, alpha, wgt = R[5], R[7], R[9]
    tf, tb = R[0], R[1]
    if V.shadow == 0 or V.light == _LIGHT_NONE:
        for m in range(n):
            wgt[m] = alpha[m]
    elif V.light == _LIGHT_VOLUME:
        _depth_row(tf, L.LD, sl.f0, sl.f1, sl.fy0, sl.fx0, sl.fw, sl.ffy, sl.ffx, b, p_lo, n)
        if V.shadow == 2:
            for m in range(n):
                wgt[m] = slab_emission_paper_at(alpha[m], tf[m])
        else:
            _depth_row(tb, L.LD, sl.b0, sl.b1, sl.by0, sl.bx0, sl.bw, sl.bfy, sl.bfx, b, p_lo, n)
            for m in range(n):
                wgt[m] = in_slab_emission_at(-nt[m], tf[m], tb[m])
    else:
        ly, lx = b + L.ly, p_lo + L.lx
        _row_bil(tf, L.T[ly, lx : lx + n + 1], L.T[ly + 1, lx : lx + n + 1], L.lfy, L.lfx, n)
        rho = V.rho
        if V.shadow == 2:
            for m in range(n):
                wgt[m] = slab_emission_paper_at(alpha[m], tf[m])
        elif not V.behind:
            for m in range(n):
                wgt[m] = exp(-tf[m]) * slab_emission_front(nt[m], rho)
        else:
            for m in range(n):
                wgt[m] = exp(-tf[m]) * slab_emission_behind(nt[m], rho)


@njit(cache=True, inline="always", error_model="numpy")
def _indirect_weight(R, S, sl, V, L, b, p_lo, rr, q0, n):
    """``α_now^I I_post^I I_a^I`` per unit colour on the row (R[9]): Li et al. 2008, eq. (20)."""
    nt, wgt = R[5], R[9]
    if V.light == _LIGHT_BUFFER:
        ly = b + L.ly - L.f_b0
        lx = p_lo + L.lx - L.f_a0
        _row_bil(wgt, L.F[ly, lx : lx + n + 1], L.F[ly + 1, lx : lx + n + 1], L.lfy, L.lfx, n)
    else:
        _row_bil(wgt, S[8, rr, q0 : q0 + n + 1], S[8, rr + 1, q0 : q0 + n + 1], sl.fy, sl.fx, n)
    for m in range(n):
        wgt[m] *= indirect_alpha_at(nt[m], V.ratio)


@njit(cache=True, inline="always", error_model="numpy")
def _composite_row(out, S, R, row_cols, sl, V, L, b, rr, c_lo, alive):
    """Composite pixel row ``b`` (tile row ``rr``, scratch columns from ``c_lo``) over its rays
    still open (``alive[b]``), and trim the closed ones from the ends of that span."""
    p_lo, p_hi = max(sl.a_lo, alive[b, 0]), min(sl.a_hi, alive[b, 1])
    if V.use_rows:
        s_lo, s_hi = _row_span(row_cols, sl, b + sl.y0, b + sl.y0 + 1, V.nj)
        if s_hi < 0:
            return
        p_lo, p_hi = max(p_lo, s_lo - 1 - sl.x0), min(p_hi, s_hi - sl.x0 + 1)
    n = p_hi - p_lo
    if n <= 0:
        return
    q0 = p_lo + sl.x0 - c_lo
    tv_row = out[6, b, p_lo:p_hi]
    # Row views: every index below is a loop counter, so loads are contiguous.
    _row_optics(R, S[0, rr, q0 : q0 + n + 1], S[0, rr + 1, q0 : q0 + n + 1], tv_row, sl, V, n)
    trans, tvs, wgt = R[6], R[8], R[9]
    for term in range(2):
        if term == 0:
            if not V.direct:
                continue
            _direct_weight(R, sl, V, L, b, p_lo, n)
        else:
            if not V.has_ind:
                continue
            _indirect_weight(R, S, sl, V, L, b, p_lo, rr, q0, n)
        if not V.behind:
            for m in range(n):
                wgt[m] *= tvs[m]
        for c in range(3):
            _row_emit(
                out[3 * term + c, b, p_lo:p_hi],
                S[1 + 3 * term + c, rr, q0 : q0 + n + 1],
                S[1 + 3 * term + c, rr + 1, q0 : q0 + n + 1],
                sl.fy,
                sl.fx,
                wgt,
                trans,
                n,
                V.behind,
            )
    for m in range(n):
        t_new = tvs[m] * trans[m]
        tv_row[m] = t_new if t_new >= TINY else np.float32(0.0)
    if V.et > 0:
        # Lacroute's opaque runs at the ends of the row: a ray below the threshold receives
        # nothing any more (its transmittance only falls), so its pixel is never read again.
        row = out[6, b]
        lo, hi = alive[b, 0], alive[b, 1]
        while lo < hi and row[lo] < V.et:
            lo += 1
        while hi > lo and row[hi - 1] < V.et:
            hi -= 1
        alive[b, 0], alive[b, 1] = lo, hi


@njit(cache=True, error_model="numpy")
def _composite_tile(out, va, row_cols, sl, X, TA, V, L, S, R, t, alive):
    """Composite tile ``t`` of the slab's pixel rows with one worker's scratch ``S``, ``R``;
    a tile whose rays are all closed is skipped before it is classified."""
    nj = V.nj
    b_lo = sl.lo + t * TILE
    b_hi = min(b_lo + TILE, sl.hi)
    p_min, p_max = 1 << 30, -1
    for b in range(b_lo, b_hi):
        if alive[b, 0] < alive[b, 1]:
            p_min = min(p_min, alive[b, 0])
            p_max = max(p_max, alive[b, 1])
    if p_max < 0:
        return
    # Voxel rows b + y0 and b + y0 + 1 (unpadded) for the tile's pixel rows.
    j_base = b_lo + sl.y0
    nrows = b_hi - b_lo + 1
    # Pixel a reads voxel columns a + x0 and a + x0 + 1: c_lo..c_hi inclusive.
    c_lo, c_hi = max(sl.a_lo, p_min) + sl.x0, min(sl.a_hi, p_max) + sl.x0
    if V.use_rows:
        s_lo, s_hi = _row_span(row_cols, sl, j_base, j_base + nrows - 1, nj)
        if s_hi < 0:
            return
        c_lo, c_hi = max(c_lo, s_lo - 1), min(c_hi, s_hi + 1)
    if c_lo >= c_hi:
        return
    _classify_tile(S, R, va, sl, X, TA, V, L, j_base, nrows, c_lo, c_hi - c_lo + 1)
    for b in range(b_lo, b_hi):
        _composite_row(out, S, R, row_cols, sl, V, L, b, b - b_lo, c_lo, alive)


@njit(parallel=True, cache=True, error_model="numpy")
def _composite_slab(out, va, row_cols, sl, X, TA, V, L, scratch, rows, alive):
    """Composite one slab into ``out`` (7, Hi, Wi): Li et al. 2008, eqs. (16)–(20).

    ``scratch`` (workers, 9, TILE + 1, cols) and ``rows`` (workers, 10, cols) are each worker's
    buffers, ``cols ≥ ni + 4``; one worker per thread takes tiles round-robin (allocating per
    tile costs page faults). ``alive`` (Hi, 2): per pixel row, the span of rays still open.
    """
    n_tiles = (sl.hi - sl.lo + TILE - 1) // TILE
    n_workers = scratch.shape[0]
    for wkr in prange(n_workers):
        for t in range(wkr, n_tiles, n_workers):
            _composite_tile(out, va, row_cols, sl, X, TA, V, L, scratch[wkr], rows[wkr], t, alive)


def _light_arg(arr, like=None):
    """A light-volume channel for the compiled loops: float16 as its bits; a missing one as a
    dummy of ``like``'s dtype, so that the pair has one of two types (one compiled kernel
    each)."""
    if arr is None:
        return DUMMY3 if like is None else np.zeros((1, 1, 1), dtype=like.dtype)
    return arr.view(np.uint16) if arr.dtype == np.float16 else arr


def _term_args(vol: AxisVolume, terms: ViewTerms) -> TermArgs:
    """The view's :data:`~ivrom.fused.terms.TermArgs` (fixed types: one compiled kernel)."""
    sh = (0.0,) * 6
    c_w, n, n_int = 0.0, 0.0, -1
    if terms.direct and terms.shading is not None:
        c_w, to_light, to_viewer, n = terms.shading
        h = np.asarray(to_light, float) + np.asarray(to_viewer, float)
        hn = np.linalg.norm(h)
        h = h / hn if hn > 0 else np.zeros(3)
        sh = tuple(to_light[a] for a in vol.world_axes) + tuple(h[a] for a in vol.world_axes)
        n_int = int(n) if n == int(n) and 0 <= n <= 1024 else -1
    inv_h = tuple(1.0 / s for s in vol.spacing_kji)
    v_lo, v_scale = terms.indirect if terms.indirect is not None else (0.0, 0.0)
    f = np.float32
    return TermArgs(
        f(c_w),
        *(f(x) for x in sh),
        *(f(x) for x in inv_h),
        np.int64(n_int),
        f(n),
        f(v_lo),
        f(v_scale),
    )


def _view_args(vol: AxisVolume, terms: ViewTerms, model: SlabModel, light: int) -> ViewArgs:
    """The view's :data:`ViewArgs`."""
    f = np.float32
    _nk, nj, ni = vol.shape
    return ViewArgs(
        direct=bool(terms.direct),
        shaded=bool(terms.direct and terms.shading is not None),
        has_ind=terms.indirect is not None,
        light=np.int64(light),
        shadow=np.int64(_SHADOW[model.shadow] if terms.lit else 0),
        use_rows=bool(terms.empty_space),
        behind=bool(model.from_behind),
        swap=bool(vol.swap),
        nj=np.int64(nj),
        ni=np.int64(ni),
        neg_ds=f(-model.ds_v),
        rho=f(model.rho),
        ratio=f(model.sigma_i_ratio),
        et=f(0.0 if model.from_behind else model.early_termination),
    )


def _faces(kq: float, h: float, nk: int, plane: ImagePlane, flip: bool) -> dict:
    """The slab's front and back faces' fields of :data:`SlabArgs`, where a light volume's
    depth is read."""
    out = ()
    for kf in (kq - 0.5 * h, kq + 0.5 * h):
        b0, b1, wf = bracket_linear(kf, nk)
        cf = plane.c(kf)
        yf, xf = math.floor(cf[0]), math.floor(cf[1])
        s0 = nk - 1 - b0 if flip else b0
        s1 = nk - 1 - b1 if flip else b1
        out += tuple(np.int64(x) for x in (s0, s1, yf, xf))
        out += tuple(np.float32(x) for x in (wf, cf[0] - yf, cf[1] - xf))
    return dict(zip(SlabArgs._fields[11:], out, strict=True))


_NO_FACES = ((np.int64(0),) * 4 + (np.float32(0.0),) * 3) * 2


def _slab_args(c_v, slices, box, size) -> SlabArgs:
    """The slab of layout ``slices = (a0, a1, w)`` with non-zero ``box``, sheared by ``c_v``
    onto an image plane of ``size``."""
    a0, a1, w = slices
    r0, r1, c0, c1 = (int(x) for x in box)
    y0, x0 = math.floor(c_v[0]), math.floor(c_v[1])
    lo, hi = max(0, r0 - 1 - y0), min(size[0], r1 - y0 + 1)
    a_lo, a_hi = max(0, c0 - 1 - x0), min(size[1], c1 - x0 + 1)
    return SlabArgs(
        np.int64(a0),
        np.int64(a1),
        float(w),
        *(np.int64(x) for x in (lo, hi, a_lo, a_hi, y0, x0)),
        np.float32(c_v[0] - y0),
        np.float32(c_v[1] - x0),
        *_NO_FACES,
    )


def _light_args(buffers, light_plane, vol, X, sl: SlabArgs, box, kq, c_v, LD, LI) -> LightArgs:
    """The light the slab receives; with the interleaved buffer, starts the slab in it."""
    T, F = DUMMY2, DUMMY2
    shift, lfrac = (0, 0, 0, 0), (0.0, 0.0)
    if buffers is not None:
        c_l = light_plane.c(kq)
        buffers.begin(vol, X, sl.a0, sl.a1, sl.w, box, c_l)
        rel = (c_v[0] - c_l[0], c_v[1] - c_l[1])
        ly, lx = math.floor(rel[0]), math.floor(rel[1])
        lfrac = (rel[0] - ly, rel[1] - lx)
        region = (
            int(sl.lo) + ly,
            int(sl.a_lo) + lx,
            int(sl.hi - sl.lo) + 1,
            int(sl.a_hi - sl.a_lo) + 1,
        )
        F = buffers.factor(region)
        shift = (ly, lx, region[0], region[1])
        T = buffers.T
    return LightArgs(T, F, *(np.int64(x) for x in shift), *(np.float32(x) for x in lfrac), LD, LI)


def composite_fused(
    vol: AxisVolume,
    table: TransferTable,
    terms: ViewTerms,
    kappa: np.ndarray,
    plane: ImagePlane,
    model: SlabModel,
    buffers: LightBuffers | None = None,
    light_plane: ImagePlane | None = None,
    *,
    threads: int = 1,
    progress: bool = False,
) -> np.ndarray:
    """Composite every slab into the intermediate image (:func:`ivrom.compositing.composite`'s
    contract: ``(7, Hi, Wi)`` float32, direct RGB, indirect RGB, transmittance)."""
    out = np.zeros((7, *plane.size), dtype=np.float32)
    out[6] = 1.0
    nk, nj, ni = vol.shape
    light = _LIGHT_NONE
    if buffers is not None:
        light = _LIGHT_BUFFER
    elif terms.light is not None:
        light = _LIGHT_VOLUME
    X = table_args(table)
    TA = _term_args(vol, terms)
    V = _view_args(vol, terms, model, light)
    LD = _light_arg(terms.light.get("depth") if terms.light else None)
    LI = _light_arg(terms.light.get("indirect") if terms.light else None, LD)
    order = range(kappa.size - 1, -1, -1) if model.from_behind else range(kappa.size)
    full = np.array([0, nj - 1, 0, ni - 1])
    set_threads(threads)
    workers = numba.get_num_threads()
    scratch = np.empty((workers, 9, TILE + 1, ni + 4), dtype=np.float32)
    rows = np.empty((workers, 10, ni + 4), dtype=np.float32)
    alive = np.zeros((plane.size[0], 2), dtype=np.int64)
    alive[:, 1] = plane.size[1]
    with LOCK:
        for q in tqdm(order, desc="slices", disable=not progress, leave=False):
            kq = float(kappa[q])
            k0, k1, w = bracket(kq, nk)
            a0 = nk - 1 - k0 if terms.flip else k0
            a1 = nk - 1 - k1 if terms.flip else k1
            box = full
            if terms.empty_space:
                box = box_union(vol.bounds[a0], vol.bounds[a1]) if w > 0 else vol.bounds[a0]
                if box[0] < 0:
                    continue
            c_v = plane.c(kq)
            sl = _slab_args(c_v, (a0, a1, w), box, plane.size)
            if light == _LIGHT_VOLUME and V.shadow != 0:
                sl = sl._replace(**_faces(kq, model.h, nk, plane, terms.flip))
            L = _light_args(buffers, light_plane, vol, X, sl, box, kq, c_v, LD, LI)
            _composite_slab(out, vol.v, vol.row_cols, sl, X, TA, V, L, scratch, rows, alive)
            if buffers is not None:
                buffers.end()
    return out
