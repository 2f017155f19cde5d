"""Compositing one view's slabs with the fused loops: Li et al. 2008, eqs. (16)–(20), in one
compiled call per frame (:mod:`ivrom.compositing` is the NumPy engine's).

The intermediate image's rows are cut into tiles of ``TILE`` rows; a tile's voxel rows are
decoded from the classified volume (:mod:`ivrom.fused.classified`: its seen voxels, shaded by
the view's table of normal codes) or classified from the scalar values (the exact path), into a
worker's preallocated scratch (``TILE + 1`` voxel rows of 9 channels), then each pixel row runs
as a few branch-free loops over its open pixels. Each pixel belongs to one tile per slab, so the
image does not depend on the thread count.

The frame is one compiled call: without an interleaved light buffer each worker takes whole
tiles through every slab (its rows stay in cache, one parallel region per frame); with one, the
slabs run in order, each a few parallel passes (the light's attenuation on its plane, eq. (20)'s
factor, the tiles, the light's update), since every slab's light depends on the slab before it.

Skipping (Lacroute 1994): a slab touches only its non-zero box, each pixel row only the columns
its voxel rows hold σ_t > 0 in, each decoded row only its runs of seen voxels; and each pixel row
keeps the runs of its rays still open (at most ``OPEN_RUNS``; the last one absorbs the rest), so
pixels whose ray has fallen below the early-termination threshold are skipped wherever they lie
in the row. Such rays receive exactly nothing (a stopped ray's transmittance is zero), so the
image is the same as compositing them.
"""

from __future__ import annotations

from collections import namedtuple

import numba
import numpy as np
from numba import njit, prange
from tqdm import tqdm

from ivrom.classification import TransferTable
from ivrom.compositing import LIGHT_FIELD_EMISSION, SlabModel, ViewTerms
from ivrom.fused.classified import GRADIENT_LEVELS, NO_SEEN, ClassifiedVolume, seen_args
from ivrom.fused.fastmath import LOCK, TINY, exp, f32, f32_signed, set_threads
from ivrom.fused.light import (
    DUMMY2,
    LightBuffers,
    LightSlab,
    att_tile,
    end_row,
    factor_row,
)
from ivrom.fused.normals import shading_table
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
from ivrom.fused.volume import AxisVolume, load_rows, vrow
from ivrom.shearwarp import ImagePlane, brackets, slab_walk

__all__ = ["GRADIENT_SCALE", "SlabArgs", "composite_fused", "slab_args_at", "slab_table"]

#: Intermediate-image rows per parallel tile (their voxel rows are classified once per tile).
TILE = 16
#: Runs of open rays kept per intermediate-image row.
OPEN_RUNS = 8
#: The classified volume's stored gradient times this is ``|∇v| / max|∇v|``.
GRADIENT_SCALE = 1.0 / GRADIENT_LEVELS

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
    "direct shaded has_ind light shadow use_rows behind swap nj ni neg_ds rho ratio et field",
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
#: faces, the padded indirect factor ``LI`` with the colours. A light field (``ViewArgs.field``):
#: its padded RGB ``LJ`` (nk, 3, nj + 2, ni + 2), read at the voxels.
LightArgs = namedtuple("LightArgs", "T F ly lx f_b0 f_a0 lfy lfx LD LI LJ")

#: The slabs one compiled call composites: :func:`slab_table`'s tables ``SI`` (Q, 27) and
#: ``SF`` (Q, 13), and ``order`` the rows to composite, in compositing order (with a progress
#: bar, a frame is several calls, each a part of the frame's order).
Slabs = namedtuple("Slabs", "SI SF order")

#: The frame's buffers (:func:`_work`), allocated once so that no worker allocates inside the
#: frame. Per worker: ``scratch`` (workers, 9, TILE + 1, cols), a tile's classified voxel rows
#: (and the light plane's attenuation, :func:`att_tile`), ``rows`` (workers, 10, cols), a pixel
#: row's optics and weights, ``cols ≥ ni + 4``, and ``tmp`` (workers, 3 · OPEN_RUNS) for
#: :func:`_reopen`. Per pixel row: its open runs ``alive`` (Hi, OPEN_RUNS, 2) and their count
#: ``n_alive`` (Hi,).
WorkArgs = namedtuple("WorkArgs", "scratch rows alive n_alive tmp")

#: One worker's share of :data:`WorkArgs`: its ``S`` (9, TILE + 1, cols), ``R`` (10, cols) and
#: ``tmp`` (3 · OPEN_RUNS,), and the shared ``alive``, ``n_alive``, which need no copy: a pixel
#: row lies in one tile per slab, so one worker at a time updates its runs.
Scratch = namedtuple("Scratch", "S R alive n_alive tmp")

# Columns of slab_table's integer (SI) and float32 (SF) tables: the SlabArgs fields, the slab's
# non-zero box (r0, r1, c0, c1) and, for an interleaved light buffer, the box's window on the
# light plane (origin ob, oa; shift fractions cfy, cfx), the view's shift over the light's
# (ly, lx; lfy, lfx) and eq. (20)'s region (f_b0, f_a0); EMPTY: nothing to composite.
_SI = (
    "a0 a1 lo hi a_lo a_hi y0 x0 f0 f1 fy0 fx0 b0 b1 by0 bx0 "
    "r0 r1 c0 c1 ob oa ly lx f_b0 f_a0 empty"
).split()
_SF = "w fy fx fw ffy ffx bw bfy bfx cfy cfx lfy lfx".split()
_R0, _R1, _C0, _C1, _OB, _OA, _LY, _LX, _FB0, _FA0, _EMPTY = range(16, 27)
_CFY, _CFX, _LFY, _LFX = range(9, 13)


@njit(cache=True, inline="always", error_model="numpy")
def _slab_at(SI, SF, q):
    """Row ``q`` of :func:`slab_table`'s tables as :data:`SlabArgs`."""
    i, f = SI[q], SF[q]
    return SlabArgs(
        i[0], i[1], f[0], i[2], i[3], i[4], i[5], i[6], i[7], f[1], f[2],
        i[8], i[9], i[10], i[11], f[3], f[4], f[5], i[12], i[13], i[14], i[15], f[6], f[7], f[8],
    )  # fmt: skip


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
def _classify_tile(S, R, va, sl, X, TA, V, j_base, nrows, c_lo, ncols):
    """The tile's voxel rows ``j_base ..`` classified into ``S`` over columns ``c_lo ..`` from
    the scalar values (the exact path)."""
    nj, ni = V.nj, V.ni
    wk = np.float32(sl.w)
    vr = R[0:5]
    f_k, f_j = TA.inv_hk, TA.inv_hj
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


@njit(cache=True, inline="always", error_model="numpy")
def _decode_run(S, r, seen, sht, run, X, TA, V, j_in, first, wk, bends):
    """``run = (at, q0, n)``: ``n`` seen voxels from ``at`` into scratch row ``r`` from column
    ``q0``: σ_t (0 outside the slice's rows), direct colour ``albedo · S`` with ``S = 1 + w_D
    (p_D − 1)`` from the view's table ``sht`` of normal codes (eqs. 8, 10), indirect colour
    ``albedo · w_I`` (eq. 12); written when ``first``, else added with weight ``wk``."""
    at, q0, n = run
    one = np.float32(1.0)
    for m in range(n):
        val = seen.values[at + m]
        sg, ar, ag, ab = transfer_at(val, X, bends)
        if not j_in:
            sg = np.float32(0.0)
        shade = one
        if V.shaded:
            w_d = min(np.float32(seen.gradient[at + m]) * TA.c_w, one)
            shade = sht[seen.normals[at + m]] * w_d + one
        q = q0 + m
        if first:
            S[0, r, q] = sg
        else:
            S[0, r, q] += sg * wk
        if V.direct:
            if first:
                S[1, r, q] = ar * shade
                S[2, r, q] = ag * shade
                S[3, r, q] = ab * shade
            else:
                S[1, r, q] += ar * shade * wk
                S[2, r, q] += ag * shade * wk
                S[3, r, q] += ab * shade * wk
        if V.has_ind:
            wi = indirect_weight_at(val, TA)
            if first:
                S[4, r, q] = ar * wi
                S[5, r, q] = ag * wi
                S[6, r, q] = ab * wi
            else:
                S[4, r, q] += ar * wi * wk
                S[5, r, q] += ag * wi * wk
                S[6, r, q] += ab * wi * wk


@njit(cache=True, inline="always", error_model="numpy")
def _decode_tile(S, seen, sht, sl, X, TA, V, j_base, nrows, c_lo, ncols):
    """The tile's voxel rows ``j_base ..`` over columns ``c_lo ..`` from the classified volume:
    what :func:`_classify_tile` computes, wherever a sample can see it (the other voxels are
    left at 0: their samples are transparent, see :mod:`ivrom.fused.classified`)."""
    nj, ni = V.nj, V.ni
    wk = np.float32(sl.w)
    u = np.float32(1.0) - wk
    bends = X.tab[4] != 0
    n_ch = 7 if V.has_ind else 4
    c_hi = c_lo + ncols
    for r in range(nrows):
        j = j_base + r
        jc = min(max(j, 0), nj - 1)
        j_in = 0 <= j < nj
        for c in range(n_ch):
            S[c, r, :ncols] = np.float32(0.0)
        # The slab's slice a0, then (between slices) a1 blended in with weight w.
        for which in range(2 if wk > 0 else 1):
            a = sl.a0 if which == 0 else sl.a1
            if which == 1:
                for c in range(n_ch):
                    row = S[c, r, :ncols]
                    for q in range(ncols):
                        row[q] *= u
            s = a * nj + jc
            at = seen.line_start[s]
            for ri in range(seen.run_start[s], seen.run_start[s + 1]):
                i0, i1 = seen.runs[ri, 0], seen.runs[ri, 1]
                lo, hi = max(i0, c_lo), min(i1, c_hi)
                if lo < hi:
                    run = (at + lo - i0, lo - c_lo, hi - lo)
                    _decode_run(S, r, seen, sht, run, X, TA, V, j_in, which == 0, wk, bends)
                at += i1 - i0
        # Pad columns take the edge voxel's colours (σ_t stays 0).
        if c_lo < 0:
            for c in range(1, n_ch):
                S[c, r, 0] = S[c, r, 1]
        if c_hi - 1 >= ni:
            for c in range(1, n_ch):
                S[c, r, ncols - 1] = S[c, r, ncols - 2]


@njit(cache=True, inline="always", error_model="numpy")
def _field_colour(S, r, q, X, bends, val, LJ, a, jc, i, blend):
    """Voxel ``(a, jc, i)`` of value ``val``: ``albedo · J`` into scratch channels 4–6 at
    ``(r, q)``, written (``blend`` 0) or added with weight ``blend``."""
    _sg, ar, ag, ab = transfer_at(val, X, bends)
    for c, alb in ((0, ar), (1, ag), (2, ab)):
        x = alb * f32(LJ[a, c, jc + 1, i + 1])
        if blend == 0:
            S[4 + c, r, q] = x
        else:
            S[4 + c, r, q] += x * blend


@njit(cache=True, inline="always", error_model="numpy")
def _field_colours(S, src, LJ, sl, X, V, j_base, nrows, c_lo, ncols):
    """A light field's indirect colour ``albedo · J`` (Kniss et al. 2003's form, the NumPy
    engine's :data:`~ivrom.compositing.LIGHT_FIELD_EMISSION`) at the tile's voxels in scratch
    channels 4–6, blended between the slab's slices as the other colours are; from the
    classified volume's seen voxels (0 elsewhere: their samples are transparent) or from the
    scalar volume."""
    va, swap, seen, classified = src
    nj, ni = V.nj, V.ni
    wk = np.float32(sl.w)
    u = np.float32(1.0) - wk
    bends = X.tab[4] != 0
    c_hi = c_lo + ncols
    for r in range(nrows):
        jc = min(max(j_base + r, 0), nj - 1)
        for c in range(4, 7):
            S[c, r, :ncols] = np.float32(0.0)
        for which in range(2 if wk > 0 else 1):
            a = sl.a0 if which == 0 else sl.a1
            blend = np.float32(0.0) if which == 0 else wk
            if which == 1:
                for c in range(4, 7):
                    row = S[c, r, :ncols]
                    for q in range(ncols):
                        row[q] *= u
            if classified:
                s = a * nj + jc
                at = seen.line_start[s]
                for ri in range(seen.run_start[s], seen.run_start[s + 1]):
                    i0, i1 = seen.runs[ri, 0], seen.runs[ri, 1]
                    for i in range(max(i0, c_lo), min(i1, c_hi)):
                        val = seen.values[at + i - i0]
                        _field_colour(S, r, i - c_lo, X, bends, val, LJ, a, jc, i, blend)
                    at += i1 - i0
            else:
                row_v = vrow(va, swap, a, jc)
                for q in range(ncols):
                    i = min(max(c_lo + q, 0), ni - 1)
                    _field_colour(S, r, q, X, bends, row_v[i], LJ, a, jc, i, blend)
        # Pad columns take the edge voxel's colours, as the other colours do.
        if c_lo < 0:
            for c in range(4, 7):
                S[c, r, 0] = S[c, r, 1]
        if c_hi - 1 >= ni:
            for c in range(4, 7):
                S[c, r, ncols - 1] = S[c, r, ncols - 2]


@njit(cache=True, inline="always", error_model="numpy")
def _light_volume_channel(S, L, sl, V, j_base, nrows, c_lo, ncols):
    """The light volume's indirect factor at the tile's voxels, in scratch channel 8."""
    ni = V.ni
    wk = np.float32(sl.w)
    has_li = V.has_ind
    for r in range(nrows):
        j = j_base + r
        for q in range(ncols):
            i = min(max(c_lo + q, -1), ni) + 1
            li = f32(L.LI[sl.a0, j + 1, i]) if has_li else np.float32(0.0)
            if wk > 0 and has_li:
                li = li * (np.float32(1.0) - wk) + f32(L.LI[sl.a1, j + 1, i]) * wk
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
    """``α_now^I I_post^I I_a^I`` per unit colour on the row (R[9]): Li et al. 2008, eq. (20);
    a light field's colour is weighted by the slab's opacity ``α_v`` alone."""
    nt, wgt = R[5], R[9]
    if V.field:
        alpha = R[7]
        for m in range(n):
            wgt[m] = alpha[m]
        return
    if V.light == _LIGHT_BUFFER:
        ly = b + L.ly - L.f_b0
        lx = p_lo + L.lx - L.f_a0
        _row_bil(wgt, L.F[ly, lx : lx + n + 1], L.F[ly + 1, lx : lx + n + 1], L.lfy, L.lfx, n)
    else:
        _row_bil(wgt, S[8, rr, q0 : q0 + n + 1], S[8, rr + 1, q0 : q0 + n + 1], sl.fy, sl.fx, n)
    for m in range(n):
        wgt[m] *= indirect_alpha_at(nt[m], V.ratio)


@njit(cache=True, inline="always", error_model="numpy")
def _composite_span(out, S, R, sl, V, L, b, rr, c_lo, p_lo, p_hi):
    """Composite pixels ``p_lo..p_hi`` of row ``b`` (tile row ``rr``, scratch columns from
    ``c_lo``); returns how many of their rays fell below the early-termination threshold."""
    n = p_hi - p_lo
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
            if not (V.has_ind or V.field):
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
    closed = 0
    et = V.et
    for m in range(n):
        t_new = tvs[m] * trans[m]
        t_new = t_new if t_new >= TINY else np.float32(0.0)
        tv_row[m] = t_new
        closed += 1 if (tvs[m] > 0) & (t_new < et) else 0
    return closed


@njit(cache=True, inline="always", error_model="numpy")
def _keep_run(alive, b, n, s, e):
    """Append the open run ``s..e`` to row ``b``'s (``n`` so far); past ``OPEN_RUNS`` the last
    run grows over the gap instead (its closed rays then receive nothing, as before)."""
    k = alive.shape[1]
    if n < k:
        alive[b, n, 0] = s
        alive[b, n, 1] = e
        return n + 1
    alive[b, k - 1, 1] = e
    return n


@njit(cache=True, inline="always", error_model="numpy")
def _reopen(trow, alive, n_alive, b, et, tmp):
    """Row ``b``'s open runs again, after rays closed in the runs ``tmp[r] > 0`` flags: each such
    run is split around its rays below ``et`` (Lacroute's run links, kept as a short list)."""
    k = alive.shape[1]
    n_old = n_alive[b]
    for r in range(n_old):
        tmp[k + 2 * r] = alive[b, r, 0]
        tmp[k + 2 * r + 1] = alive[b, r, 1]
    n = 0
    for r in range(n_old):
        s, e = tmp[k + 2 * r], tmp[k + 2 * r + 1]
        if tmp[r] == 0:
            n = _keep_run(alive, b, n, s, e)
            continue
        p = s
        while p < e:
            while p < e and trow[p] < et:
                p += 1
            if p >= e:
                break
            q = p + 1
            while q < e and trow[q] >= et:
                q += 1
            n = _keep_run(alive, b, n, p, q)
            p = q
    n_alive[b] = n


@njit(cache=True, inline="always", error_model="numpy")
def _composite_row(out, W, row_cols, sl, V, L, b, rr, c_lo):
    """Composite pixel row ``b`` (tile row ``rr``, scratch columns from ``c_lo`` of the worker's
    :data:`Scratch` ``W``) over its runs of open rays that can see the slab's non-zero voxels,
    and update those runs."""
    alive, n_alive, tmp = W.alive, W.n_alive, W.tmp
    p_lo, p_hi = sl.a_lo, sl.a_hi
    if V.use_rows:
        s_lo, s_hi = _row_span(row_cols, sl, b + sl.y0, b + sl.y0 + 1, V.nj)
        if s_hi < 0:
            return
        p_lo, p_hi = max(p_lo, s_lo - 1 - sl.x0), min(p_hi, s_hi - sl.x0 + 1)
    shut = 0
    for r in range(n_alive[b]):
        lo, hi = max(p_lo, alive[b, r, 0]), min(p_hi, alive[b, r, 1])
        closed = 0
        if lo < hi:
            closed = _composite_span(out, W.S, W.R, sl, V, L, b, rr, c_lo, lo, hi)
        tmp[r] = closed
        shut += closed
    if shut > 0:
        _reopen(out[6, b], alive, n_alive, b, V.et, tmp)


@njit(cache=True, error_model="numpy")
def _composite_tile(out, src, sht, row_cols, sl, X, TA, V, L, W, b_lo, b_hi):
    """Composite pixel rows ``b_lo..b_hi`` of one slab with one worker's :data:`Scratch` ``W``;
    rows whose rays are all closed are skipped before anything is classified.

    ``src = (va, swap, seen, classified)``: the scalar volume or the classified volume's seen
    voxels (:func:`ivrom.fused.classified.seen_args`), ``sht`` the view's shading table.
    """
    S, R, alive, n_alive = W.S, W.R, W.alive, W.n_alive
    nj = V.nj
    p_min, p_max = 1 << 30, -1
    for b in range(b_lo, b_hi):
        n = n_alive[b]
        if n > 0:
            p_min = min(p_min, alive[b, 0, 0])
            p_max = max(p_max, alive[b, n - 1, 1])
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
    ncols = c_hi - c_lo + 1
    va, _swap, seen, classified = src
    if classified:
        _decode_tile(S, seen, sht, sl, X, TA, V, j_base, nrows, c_lo, ncols)
    else:
        _classify_tile(S, R, va, sl, X, TA, V, j_base, nrows, c_lo, ncols)
    if V.field:
        _field_colours(S, src, L.LJ, sl, X, V, j_base, nrows, c_lo, ncols)
    elif V.light == _LIGHT_VOLUME:
        _light_volume_channel(S, L, sl, V, j_base, nrows, c_lo, ncols)
    for b in range(b_lo, b_hi):
        _composite_row(out, W, row_cols, sl, V, L, b, b - b_lo, c_lo)


@njit(parallel=True, cache=True, error_model="numpy")
def _frame_tiles(out, va, seen, classified, sht, row_cols, slabs, X, TA, V, L, work):
    """Composite :data:`Slabs` ``slabs`` into ``out`` (7, Hi, Wi) without an interleaved light
    buffer: Li et al. 2008, eqs. (16)–(20). One worker per thread takes tiles of ``TILE`` rows
    round-robin and carries each through every slab, so its rows stay in cache.

    ``va``, ``seen``, ``classified``: :func:`_composite_tile`'s ``src`` (``va`` held as
    ``V.swap`` says); ``L``: the light volume's :data:`LightArgs` (its buffer fields unused);
    ``work``: :data:`WorkArgs`.
    """
    SI, SF, order = slabs
    scratch, rows, alive, n_alive, tmp = work
    swap = V.swap
    n_tiles = (out.shape[1] + TILE - 1) // TILE
    n_workers = scratch.shape[0]
    for wkr in prange(n_workers):
        for t in range(wkr, n_tiles, n_workers):
            for qi in range(order.size):
                q = order[qi]
                if SI[q, _EMPTY]:
                    continue
                sl = _slab_at(SI, SF, q)
                b_lo, b_hi = max(t * TILE, sl.lo), min((t + 1) * TILE, sl.hi)
                if b_lo < b_hi:
                    at = (va, swap, seen, classified)
                    W = Scratch(scratch[wkr], rows[wkr], alive, n_alive, tmp[wkr])
                    _composite_tile(out, at, sht, row_cols, sl, X, TA, V, L, W, b_lo, b_hi)


@njit(parallel=True, cache=True, error_model="numpy")
def _frame_interleaved(out, va, seen, classified, sht, row_cols, slabs, X, TA, V, LB, work):
    """Composite :data:`Slabs` ``slabs`` into ``out`` lit by the interleaved light buffer (eqs.
    16–20), slab after slab: the slab's attenuation on the light plane (:func:`att_tile`), eq.
    (20)'s factor (:func:`factor_row`), its tiles, then the buffers' update (:func:`end_row`),
    each a parallel pass. ``LB = (T, I_cur, att_T, att_I, F, neg_ds, ratio, post, LD, LI, LJ)``: the
    buffers and whole-plane scratch (:meth:`LightBuffers.planes`); the others as
    :func:`_frame_tiles`'."""
    SI, SF, order = slabs
    T, I_cur, att_T, att_I, F, neg_ds, ratio, post, LD, LI, LJ = LB
    scratch, rows, alive, n_alive, tmp = work
    swap = V.swap
    n_workers = scratch.shape[0]
    indirect = I_cur.shape[0] > 1
    for qi in range(order.size):
        q = order[qi]
        if SI[q, _EMPTY]:
            continue
        sl = _slab_at(SI, SF, q)
        i, f = SI[q], SF[q]
        ls = LightSlab(sl.a0, sl.a1, sl.w, i[_R0], i[_C0], f[_CFY], f[_CFX], V.nj, V.ni)
        window = (i[_R1] - i[_R0] + 2, i[_C1] - i[_C0] + 2)
        origin = (i[_OB], i[_OA])
        n_light = (window[0] + TILE - 1) // TILE
        for wkr in prange(n_workers):
            for t in range(wkr, n_light, n_workers):
                at = (va, swap, seen, classified)
                att_tile(att_T, att_I, at, ls, X, neg_ds, ratio, scratch[wkr], t, window)
        region = (i[_FB0], i[_FA0], sl.hi - sl.lo + 1, sl.a_hi - sl.a_lo + 1)
        if indirect:
            for wkr in prange(n_workers):
                for r in range(wkr, region[2], n_workers):
                    factor_row(I_cur, att_I, origin, window, region, post, F, r)
        L = LightArgs(T, F, i[_LY], i[_LX], i[_FB0], i[_FA0], f[_LFY], f[_LFX], LD, LI, LJ)
        n_tiles = (sl.hi - sl.lo + TILE - 1) // TILE
        for wkr in prange(n_workers):
            for t in range(wkr, n_tiles, n_workers):
                b_lo = sl.lo + t * TILE
                b_hi = min(b_lo + TILE, sl.hi)
                at = (va, swap, seen, classified)
                W = Scratch(scratch[wkr], rows[wkr], alive, n_alive, tmp[wkr])
                _composite_tile(out, at, sht, row_cols, sl, X, TA, V, L, W, b_lo, b_hi)
        for wkr in prange(n_workers):
            for r in range(wkr, window[0], n_workers):
                end_row(T, I_cur, att_T, att_I, origin, window, r, indirect)


def _light_arg(arr, like=None, dims: int = 3):
    """A light-volume channel for the compiled loops: float16 as its bits; a missing one as a
    dummy (``dims`` axes) of ``like``'s dtype, so that the pair has one of two types (one
    compiled kernel each)."""
    if arr is None:
        return np.zeros((1,) * dims, dtype=np.float32 if like is None else like.dtype)
    return arr.view(np.uint16) if arr.dtype == np.float16 else arr


def _term_args(vol, terms: ViewTerms) -> TermArgs:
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


def _view_args(vol, terms: ViewTerms, model: SlabModel, light: int) -> ViewArgs:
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
        swap=bool(getattr(vol, "swap", False)),
        nj=np.int64(nj),
        ni=np.int64(ni),
        neg_ds=f(-model.ds_v),
        rho=f(model.rho),
        ratio=f(model.sigma_i_ratio),
        et=f(0.0 if model.from_behind else model.early_termination),
        field=model.indirect is LIGHT_FIELD_EMISSION,
    )


def _shift(plane: ImagePlane, kappa: np.ndarray):
    """:meth:`ImagePlane.c` at every ``κ``: whole pixels ``(y, x)`` and fractions."""
    c_y = plane.shear[0] * kappa - plane.offset[0]
    c_x = plane.shear[1] * kappa - plane.offset[1]
    y, x = np.floor(c_y), np.floor(c_x)
    return (c_y, c_x), (y.astype(np.int64), x.astype(np.int64)), (c_y - y, c_x - x)


def slab_table(vol, terms: ViewTerms, kappa, plane: ImagePlane, model: SlabModel, light_plane):
    """Every slab of the view at once: ``(SI, SF)``, int64 ``(Q, 27)`` and float32 ``(Q, 13)``
    tables of :data:`SlabArgs` with the slab's box and light-plane geometry (see ``_SI``,
    ``_SF``; read with :func:`slab_args_at`), row ``q`` the slab at ``kappa[q]``."""
    nk, nj, ni = vol.shape
    kappa = np.asarray(kappa, dtype=np.float64)
    nq = kappa.size
    SI = np.zeros((nq, len(_SI)), dtype=np.int64)
    SF = np.zeros((nq, len(_SF)), dtype=np.float32)
    col = {n: SI[:, c] for c, n in enumerate(_SI)} | {n: SF[:, c] for c, n in enumerate(_SF)}
    walk = slab_walk(kappa, nk, vol.bounds if terms.empty_space else None, flip=terms.flip)
    col["a0"][:], col["a1"][:], col["w"][:] = walk.a0, walk.a1, walk.w
    if walk.box is not None:
        box = walk.box
    else:
        box = np.broadcast_to(np.array([0, nj - 1, 0, ni - 1]), (nq, 4))
    col["empty"][:] = box[:, 0] < 0
    for c, n in enumerate(("r0", "r1", "c0", "c1")):
        col[n][:] = box[:, c]
    c_v, (y0, x0), (fy, fx) = _shift(plane, kappa)
    col["y0"][:], col["x0"][:], col["fy"][:], col["fx"][:] = y0, x0, fy, fx
    lo = np.maximum(0, box[:, 0] - 1 - y0)
    hi = np.minimum(plane.size[0], box[:, 1] - y0 + 1)
    a_lo = np.maximum(0, box[:, 2] - 1 - x0)
    col["lo"][:], col["hi"][:], col["a_lo"][:] = lo, hi, a_lo
    col["a_hi"][:] = np.minimum(plane.size[1], box[:, 3] - x0 + 1)
    if terms.light is not None and terms.lit and model.shadow != "none":
        # The slab's front and back faces, where the light volume's depth is read.
        for face, kf in (("f", kappa - 0.5 * model.h), ("b", kappa + 0.5 * model.h)):
            s0, s1, wf = brackets(kf, nk, linear=True)
            _c, (yf, xf), (ffy, ffx) = _shift(plane, kf)
            col[f"{face}0"][:] = nk - 1 - s0 if terms.flip else s0
            col[f"{face}1"][:] = nk - 1 - s1 if terms.flip else s1
            names = ("fy0", "fx0", "fw", "ffy", "ffx") if face == "f" else ("by0", "bx0", "bw")
            col[names[0]][:], col[names[1]][:], col[names[2]][:] = yf, xf, wf
            if face == "f":
                col["ffy"][:], col["ffx"][:] = ffy, ffx
            else:
                col["bfy"][:], col["bfx"][:] = ffy, ffx
    if light_plane is not None:
        c_l, (yl, xl), (cfy, cfx) = _shift(light_plane, kappa)
        col["ob"][:], col["oa"][:] = box[:, 0] - 1 - yl, box[:, 2] - 1 - xl
        col["cfy"][:], col["cfx"][:] = cfy, cfx
        rel_y, rel_x = c_v[0] - c_l[0], c_v[1] - c_l[1]
        ly, lx = np.floor(rel_y), np.floor(rel_x)
        col["ly"][:], col["lx"][:] = ly, lx
        col["lfy"][:], col["lfx"][:] = rel_y - ly, rel_x - lx
        col["f_b0"][:], col["f_a0"][:] = lo + ly.astype(np.int64), a_lo + lx.astype(np.int64)
    return SI, SF


def slab_args_at(SI: np.ndarray, SF: np.ndarray, q: int) -> SlabArgs | None:
    """Slab ``q`` of :func:`slab_table` as :data:`SlabArgs` (``None``: empty)."""
    if SI[q, _EMPTY]:
        return None
    i, f = SI[q], SF[q]
    return SlabArgs(
        i[0], i[1], f[0], i[2], i[3], i[4], i[5], i[6], i[7], f[1], f[2],
        i[8], i[9], i[10], i[11], f[3], f[4], f[5], i[12], i[13], i[14], i[15], f[6], f[7], f[8],
    )  # fmt: skip


#: Slabs per compiled call when a progress bar is shown (else the whole frame is one call).
_PROGRESS_SLABS = 16


def _work(workers: int, size: tuple[int, int], ni: int) -> WorkArgs:
    """The frame's :data:`WorkArgs`: every row starts with one open run over the whole image."""
    alive = np.zeros((size[0], OPEN_RUNS, 2), dtype=np.int64)
    alive[:, 0, 1] = size[1]
    return WorkArgs(
        np.empty((workers, 9, TILE + 1, ni + 4), dtype=np.float32),
        np.empty((workers, 10, ni + 4), dtype=np.float32),
        alive,
        np.ones(size[0], dtype=np.int64),
        np.zeros((workers, 3 * OPEN_RUNS), dtype=np.int64),
    )


_NO_SCALAR = np.zeros((1, 1, 1), dtype=np.float32)
_NO_TABLE = np.zeros(1, dtype=np.float32)


def _source(vol, terms: ViewTerms, shaded: bool):
    """What the compiled loops read the slabs from, ``(va, seen, classified)``: the scalar
    volume (held as :data:`ViewArgs`' ``swap`` says) or the classified volume's seen voxels;
    then the view's shading table of normal codes."""
    if isinstance(vol, ClassifiedVolume):
        sht = _NO_TABLE
        if shaded:
            _c, to_light, to_viewer, n = terms.shading
            sht = shading_table(to_light, to_viewer, n)
        return _NO_SCALAR, seen_args(vol), True, sht
    return vol.v, NO_SEEN, False, _NO_TABLE


def composite_fused(
    vol: AxisVolume | ClassifiedVolume,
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
    contract: ``(7, Hi, Wi)`` float32, direct RGB, indirect RGB, transmittance), from the
    classified volume (shading by normal code) or the scalar one (exact shading)."""
    out = np.zeros((7, *plane.size), dtype=np.float32)
    out[6] = 1.0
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
    LJ = _light_arg(terms.light.get("light_rgb") if terms.light else None, dims=4)
    SI, SF = slab_table(vol, terms, kappa, plane, model, light_plane if buffers else None)
    order = np.arange(kappa.size - 1, -1, -1) if model.from_behind else np.arange(kappa.size)
    src = _source(vol, terms, V.shaded)
    set_threads(threads)
    work = _work(numba.get_num_threads(), plane.size, vol.shape[2])
    step = _PROGRESS_SLABS if progress else max(order.size, 1)
    parts = [order[s : s + step] for s in range(0, order.size, step)]
    with LOCK:
        for part in tqdm(parts, desc="slices", disable=not progress, leave=False):
            slabs = Slabs(SI, SF, part)
            if buffers is None:
                L = LightArgs(
                    DUMMY2, DUMMY2, *(np.int64(0),) * 4, *(np.float32(0),) * 2, LD, LI, LJ
                )
                _frame_tiles(out, *src, vol.row_cols, slabs, X, TA, V, L, work)
            else:
                att_T, att_I, F = buffers.planes()
                LB = (buffers.T, buffers.I_cur, att_T, att_I, F, buffers.neg_ds, buffers.ratio)
                LB += (bool(buffers.post), LD, LI, LJ)
                _frame_interleaved(out, *src, vol.row_cols, slabs, X, TA, V, LB, work)
    return out
