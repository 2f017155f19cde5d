"""Classification: per-voxel optical properties from the scalar field (Li et al. 2008, §4 (1)–(2)).

Everything here runs once per volume and transfer function, before any view: pre-classified
Shear-Warp resamples these per-voxel quantities, exactly as Mitsuba's gridvolumes interpolate
the same σ_t and albedo grids (docs/design.md §1).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from ivrom.equations import transfer as transfer_equation
from ivrom.errors import InputError
from ivrom.shearwarp import slice_axes
from ivrom.transfer import Transfer

__all__ = [
    "AxisLayout",
    "Classified",
    "TransferTable",
    "as_float32",
    "as_storage",
    "build_layout",
    "classify",
    "gradient",
    "indirect_weight",
    "power",
    "slice_shading",
    "transfer_table",
]

STORAGE = {"float32": np.float32, "float16": np.float16}


@dataclass(frozen=True)
class Classified:
    """Per-voxel optical properties, arrays ``[z, y, x]`` (float32).

    Attributes
    ----------
    sigma_t : ndarray, shape (nz, ny, nx)
        Extinction, 1 / world unit.
    albedo : ndarray, shape (nz, ny, nx, 3)
        Single-scattering albedo, linear sRGB.
    sigma_i : ndarray, shape (nz, ny, nx)
        IVROM's indirect attenuation τ_i, 1 / world unit.
    """

    sigma_t: np.ndarray
    albedo: np.ndarray
    sigma_i: np.ndarray


def classify(v: np.ndarray, transfer: Transfer) -> Classified:
    """Apply the piecewise-linear transfer function per voxel (clamped beyond the end points).

    Parameters
    ----------
    v : ndarray, shape (nz, ny, nx)
        Scalar values.
    transfer : Transfer
        Control points ``values`` with ``sigma_t`` (1 / world unit) and ``albedo`` (RGB).
    """
    s, a = transfer_equation(transfer.values, transfer.sigma_t, transfer.albedo, v)
    sigma_t = s.astype(np.float32)
    albedo = a.astype(np.float32)
    sigma_i = (sigma_t * np.float32(transfer.sigma_i_ratio)).astype(np.float32)
    return Classified(sigma_t=sigma_t, albedo=albedo, sigma_i=sigma_i)


def gradient(v: np.ndarray, spacing_zyx: tuple[float, float, float]) -> np.ndarray:
    """Central-difference gradient in world units (one-sided at the border).

    Returns
    -------
    ndarray, shape (nz, ny, nx, 3), float32
        ``(∂v/∂x, ∂v/∂y, ∂v/∂z)``: world ``(x, y, z)`` order, value units per world unit.
    """
    sz, sy, sx = spacing_zyx
    axes = [ax for ax in range(3) if v.shape[ax] > 1]
    comps = [np.zeros(v.shape, dtype=np.float32) for _ in range(3)]
    if axes:
        grads = np.gradient(v.astype(np.float32), *[(sz, sy, sx)[a] for a in axes], axis=axes)
        if len(axes) == 1:
            grads = [grads]
        for a, g in zip(axes, grads, strict=True):
            comps[2 - a] = g.astype(np.float32)
    return np.stack(comps, axis=-1)


def indirect_weight(v: np.ndarray, v_lo: float, v_scale: float) -> np.ndarray:
    """``w_I = clip((v − v_lo) · v_scale, 0, 1)``, float32: the weight of Li et al. 2008,
    eq. (12)'s indirect source ``S_I = w_I R p_I``; reference
    :func:`ivrom.equations.indirect_weight` (``v_scale = w_indirect / v_span``)."""
    w = np.subtract(v, np.float32(v_lo), dtype=np.float32)
    w *= np.float32(v_scale)
    np.clip(w, 0.0, 1.0, out=w)
    return w


def as_float32(a: np.ndarray, *, signed: bool = True) -> np.ndarray:
    """A float16 or float32 array as float32 (float32 is returned as it is).

    NumPy's float16 casts cost ~1 ns an element here, twelve times a float32 multiplication;
    this decodes the bits instead, exactly for every finite value: the 15 exponent-and-mantissa
    bits shifted into float32's positions are the value times ``2^-112`` (float16 subnormals
    become float32 subnormals), so one multiplication by ``2^112`` finishes it. ``signed=False``
    (non-negative data) skips the sign bit, which is ~3× faster still.
    """
    if a.dtype != np.float16:
        return a
    u = a.view(np.uint16).astype(np.uint32)
    if signed:
        sign = u & np.uint32(0x8000)
        sign <<= 16
        u &= np.uint32(0x7FFF)
    u <<= 13
    f = u.view(np.float32)
    f *= np.float32(2.0**112)
    if signed:
        u |= sign
    return f


def as_storage(x: np.ndarray, dtype, *, dim: bool = False) -> np.ndarray:
    """``x`` (float32) in the storage dtype.

    With ``dim=True`` (data often below 2^-14: light in shadow, small gradients) float16 is
    encoded with integer operations, bit for bit what ``astype(float16)`` gives (round half to
    even, subnormals, overflow to inf), at ~3-5 ns an element: NumPy's cast costs ~2-4 ns for
    values in float16's normal range but 70-100 ns below it.
    """
    x = np.asarray(x)
    if dtype != np.float16 or x.dtype == np.float16 or not dim:
        return x.astype(dtype, copy=False)
    # C order: the subnormals are patched through a flat view, which a copy would swallow.
    x = np.ascontiguousarray(x, dtype=np.float32)
    u = x.view(np.uint32)
    sign = (u >> 16) & np.uint32(0x8000)
    a = u & np.uint32(0x7FFFFFFF)
    mag = a.view(np.float32)
    # Normal range: round to nearest even at bit 13, then rebias the exponent (127 − 15 = 112).
    h = a + np.uint32(0x0FFF)
    h += (a >> 13) & np.uint32(1)
    h >>= 13
    h = h.view(np.int32)
    h -= 112 << 10
    np.clip(h, 0, 0x7C00, out=h)  # zero (and only zero) goes below 0
    # Below 2^-14: float16 subnormals m · 2^-24 with m = round-half-even(x · 2^24); such values
    # are rare except in dim light, so they are found first and encoded apart.
    tiny = np.flatnonzero((h < 0x0400) & (h > 0) | ((mag > 0) & (h == 0)))
    if tiny.size:
        flat = h.reshape(-1)
        flat[tiny] = np.rint(mag.reshape(-1)[tiny] * np.float32(2.0**24)).astype(np.int32)
    out = h.astype(np.uint16)
    out |= sign.astype(np.uint16)
    return out.view(np.float16)


def power(x: np.ndarray, n: float) -> np.ndarray:
    """``x**n`` for ``x ≥ 0``: binary exponentiation for integer ``n`` (float32 ``powf`` costs
    ~80 ns an element here, five multiplications ~2 ns for ``n = 20``), ``np.power`` otherwise.
    Agrees with ``np.power`` to a few ulp."""
    x = np.asarray(x, dtype=np.float32)
    if n != int(n) or n < 0 or n > 1024:
        return np.power(x, np.float32(n))
    m = int(n)
    if m == 0:
        return np.ones_like(x)
    result = None
    base = x
    while True:
        if m & 1:
            result = base.copy() if result is None else np.multiply(result, base, out=result)
        m >>= 1
        if not m:
            return result
        base = base * base


def slice_shading(
    grad: np.ndarray,
    weight_scale: float,
    to_light: np.ndarray,
    to_viewer: np.ndarray,
    specular_exponent: float,
) -> np.ndarray:
    """Eq. (10)'s shading factor on one window of a slice, from stored scaled gradients.

    Li et al. 2008, eqs. (8) and (10) with the weight ``w_D`` (:func:`ivrom.equations.shading`),
    the NumPy engine's one implementation, rearranged for in-place ufuncs on a window:
    ``w = min(|g| c, 1)``, ``S = 1 + w (|n·ω'| + |n·h|^n − 1)``.

    Parameters
    ----------
    grad : ndarray, shape (3, h, w)
        ``∇v / scale`` in world ``(x, y, z)`` order (float16 or float32).
    weight_scale : float
        ``c = w_direct · scale / max|∇v|``, so that ``w = min(|g| c, 1)`` is ``w_D``.
    to_light, to_viewer : ndarray, shape (3,)
        Unit vectors ω' and ω.

    Returns
    -------
    ndarray, shape (h, w), float32
    """
    h = np.asarray(to_light, dtype=float) + np.asarray(to_viewer, dtype=float)
    hn = np.linalg.norm(h)
    h = h / hn if hn > 0 else np.zeros(3)
    g = as_float32(grad)
    gl = _dot3(g, to_light)
    gh = _dot3(g, h)
    r = np.multiply(g[0], g[0])
    r += np.square(g[1])
    r += np.square(g[2])
    np.sqrt(r, out=r)
    w = np.multiply(r, np.float32(weight_scale))
    np.minimum(w, np.float32(1.0), out=w)
    # Where the gradient vanishes w = 0 and both dot products are 0: the factor is 1.
    np.maximum(r, np.float32(1e-30), out=r)
    np.reciprocal(r, out=r)
    np.abs(gl, out=gl)
    gl *= r
    np.abs(gh, out=gh)
    gh *= r
    gl += power(gh, specular_exponent)
    gl -= np.float32(1.0)
    gl *= w
    gl += np.float32(1.0)
    return gl


def _dot3(g: np.ndarray, d: np.ndarray) -> np.ndarray:
    out = np.multiply(g[0], np.float32(d[0]))
    for c in (1, 2):
        if d[c] != 0:
            out += g[c] * np.float32(d[c])
    return out


@dataclass(frozen=True)
class TransferTable:
    """A piecewise-linear transfer function as per-bin linear pieces, for fast evaluation.

    ``np.interp`` costs ~22 ns a value here; a table lookup costs a few. Bins of width ``step``
    start at ``lo``; on a bin holding no control point strictly inside, the function is linear:
    ``f = base[b] + slope[b] (v − lo − b·step)``. Bins with a control point inside (``mixed``)
    are evaluated by ``np.interp``. Integer control points get unit bins on integers, so no bin
    is mixed for 12-bit data.

    Attributes
    ----------
    values, table : ndarray
        The control points ``(P,)`` and their channel values ``(P, C)`` (σ_t, then RGB albedo).
    """

    values: np.ndarray
    table: np.ndarray
    lo: float
    step: float
    base: np.ndarray
    slope: np.ndarray
    mixed: np.ndarray
    any_mixed: bool

    def __post_init__(self):
        object.__setattr__(self, "records", _records(self))


def transfer_table(transfer: Transfer) -> TransferTable:
    """Per-bin tables for σ_t and the albedo of ``transfer`` (see :class:`TransferTable`)."""
    xp = np.asarray(transfer.values, dtype=np.float64)
    fp = np.column_stack(
        [np.asarray(transfer.sigma_t, dtype=np.float64), np.asarray(transfer.albedo, dtype=float)]
    )
    lo, hi = float(xp[0]), float(xp[-1])
    span = hi - lo
    integral = bool(np.all(xp == np.round(xp))) and span <= 1 << 16
    if span <= 0:
        nb, step = 1, 1.0
    elif integral:
        nb, step = int(span), 1.0
    else:
        nb = 4096
        step = span / nb
    edges = lo + np.arange(nb + 1) * step
    at_edges = np.stack([np.interp(edges, xp, fp[:, c]) for c in range(fp.shape[1])], axis=-1)
    base = at_edges[:-1].astype(np.float32)
    slope = ((at_edges[1:] - at_edges[:-1]) / step).astype(np.float32)
    inner = xp[(xp > lo) & (xp < hi)]
    b_of = np.floor((inner - lo) / step).astype(int)
    mixed = np.zeros(nb, dtype=bool)
    on_edge = np.isclose(inner, lo + b_of * step, rtol=0, atol=1e-9 * max(1.0, abs(hi)))
    mixed[np.clip(b_of[~on_edge], 0, nb - 1)] = True
    # The scene's rules keep these finite; a table that is not would make NaN pixels.
    if not (np.isfinite(base).all() and np.isfinite(slope).all()):
        raise InputError("transfer function: its float32 tables overflow; space transfer.values")
    return TransferTable(
        values=xp,
        table=fp,
        lo=lo,
        step=step,
        base=base,
        slope=slope,
        mixed=mixed,
        any_mixed=bool(mixed.any()),
    )


def evaluate_transfer(table: TransferTable, v: np.ndarray) -> np.ndarray:
    """σ_t and albedo at the values ``v`` (any shape): ``(*v.shape, 4)`` float32, the
    piecewise-linear function clamped at its end points, as :func:`classify` computes it
    (reference :func:`ivrom.equations.transfer`)."""
    nb, n_ch = table.base.shape
    hi = table.lo + nb * table.step
    t = np.clip(v, np.float32(table.lo), np.float32(hi), dtype=np.float32).reshape(-1)
    if table.lo != 0.0:
        t -= np.float32(table.lo)
    if table.step != 1.0:
        t *= np.float32(1.0 / table.step)
    bf = np.floor(t)
    b = bf.astype(np.int32)
    t -= bf
    if table.step != 1.0:
        t *= np.float32(table.step)
    # One gather of a 16-byte record per value (the four channels' base, then their slopes) costs
    # about what one 4-byte gather does; four gathers would cost four times as much. The tables
    # have one more bin than needed, so v at the top end (b = nb) needs no clamp.
    base, slope = table.records
    rows = slope[b].view(np.float32).reshape(-1, n_ch)
    rows *= t[:, None]
    rows += base[b].view(np.float32).reshape(-1, n_ch)
    if table.any_mixed:
        sel = np.flatnonzero(table.mixed[np.minimum(b, nb - 1)])
        if sel.size:
            vs = np.asarray(v).reshape(-1)[sel]
            for c in range(n_ch):
                rows[sel, c] = np.interp(vs, table.values, table.table[:, c])
    return rows.reshape(*np.shape(v), n_ch)


def _records(table: TransferTable) -> tuple[np.ndarray, np.ndarray]:
    """The base and slope tables as one 16-byte record per bin (4 float32 channels)."""

    def pack(a, last):
        a = np.concatenate([a, last[None]]).astype(np.float32)
        return np.ascontiguousarray(a).view(np.complex128).reshape(-1)

    top = table.base[-1] + table.slope[-1] * np.float32(table.step)
    return pack(table.base, top), pack(table.slope, np.zeros_like(top))


def _central_differences(a: np.ndarray, axis: int, h: float, out: np.ndarray) -> None:
    """``np.gradient`` along one axis (second-order inside, one-sided at the ends), the same
    operations in float32 written into ``out``, without its float64 bookkeeping."""
    n = a.shape[axis]
    if n < 2:
        out[...] = 0.0
        return

    def s(x):
        idx = [slice(None)] * a.ndim
        idx[axis] = x
        return tuple(idx)

    np.subtract(a[s(slice(2, None))], a[s(slice(None, -2))], out=out[s(slice(1, -1))])
    out[s(slice(1, -1))] /= np.float32(2.0 * h)
    np.subtract(a[s(slice(1, 2))], a[s(slice(0, 1))], out=out[s(slice(0, 1))])
    out[s(slice(0, 1))] /= np.float32(h)
    np.subtract(a[s(slice(-1, None))], a[s(slice(-2, -1))], out=out[s(slice(-1, None))])
    out[s(slice(-1, None))] /= np.float32(h)


@dataclass
class AxisLayout:
    """Per-voxel channels laid out for one principal axis: what a view's slices read.

    Arrays are indexed ``[k, (channel,) j, i]`` with ``k`` the principal axis in increasing
    array order (a flipped view walks ``k`` backwards), padded by one voxel on every side of
    ``j`` and ``i``: σ_t falls to zero in the pad, colours and gradients keep their edge values
    (Mitsuba clamps grid lookups to the edge voxels inside its box, docs/design.md §4). Channels are
    built on first use and only for what a model needs; the in-plane resolution may be reduced
    by an integer factor (``intermediate_scale``), averaging ``m × m`` blocks.

    Attributes
    ----------
    axis : int
        Principal world axis (0 = x, 1 = y, 2 = z).
    world_axes : tuple of int
        World axes of ``(k, j, i)``.
    shape : tuple of int
        ``(nk, nj, ni)``, unpadded.
    sigma : ndarray, shape (nk, nj + 2, ni + 2)
    albedo : ndarray, shape (nk, 3, nj + 2, ni + 2)
    grad : ndarray, shape (nk, 3, nj + 2, ni + 2) or None
        ``∇v / grad_scale`` in world ``(x, y, z)`` order (``|·| ≤ 1``, safe in float16).
    grad_peak : float
        ``max |∇v|`` over the volume, value units per world unit.
    v : ndarray, shape (nk, nj, ni)
        The scalar values (a transposed view of the volume at full resolution).
    bounds : ndarray, shape (nk, 4)
        Non-zero box of each slice, unpadded inclusive ``(r0, r1, c0, c1)``, −1 when empty.
    row_cols : ndarray, shape (nk, nj, 2)
        First and last non-zero column of each row (−1 when empty): transparent runs skipped
        at the two ends of every row band.
    """

    axis: int
    world_axes: tuple[int, int, int]
    shape: tuple[int, int, int]
    dtype: type
    sigma: np.ndarray
    albedo: np.ndarray
    v: np.ndarray
    bounds: np.ndarray
    row_cols: np.ndarray
    spacing_kji: tuple[float, float, float]
    grad: np.ndarray | None = None
    grad_peak: float = 0.0
    grad_scale: float = 1.0
    seconds: float = 0.0
    extra: dict = field(default_factory=dict)


_CHUNK = 2


def _slices(va: np.ndarray, k0: int, k1: int, dtype=np.float32) -> np.ndarray:
    """``va[k0:k1]`` as a C-contiguous array. When ``k`` is the volume's contiguous axis the
    copy is a transpose; it goes in tiles of 64 ``j`` rows, each small enough to stay in cache
    between its strided read and its contiguous write."""
    if va.strides[0] >= min(abs(s) for s in va.strides[1:]):
        return np.ascontiguousarray(va[k0:k1], dtype=dtype)
    out = np.empty((k1 - k0, *va.shape[1:]), dtype=dtype)
    for j0 in range(0, va.shape[1], 64):
        out[:, j0 : j0 + 64] = va[k0:k1, j0 : j0 + 64]
    return out


def _chunk(perm: tuple[int, int, int]) -> int:
    """Slices per chunk: a layout along the array's contiguous axis (x) reads the volume in runs
    of the chunk's length, so it needs a cache line's worth (16 float32); otherwise rows are
    contiguous and small chunks keep the temporaries in cache."""
    return 16 if perm[0] == 2 else _CHUNK


def build_layout(
    v: np.ndarray,
    transfer: Transfer,
    spacing_zyx: tuple[float, float, float],
    axis: int,
    storage: str = "float32",
    threads: int = 1,
    classified: Classified | None = None,
) -> AxisLayout:
    """Classify ``v`` into the layout of principal world axis ``axis`` (no gradients yet).

    Works in chunks of ``k`` slices, on ``threads`` threads, so no whole-volume temporary beyond
    the layout exists. ``classified`` (σ_t and albedo already per voxel, ``[z, y, x]``) replaces
    the transfer function: a refined level's field (:mod:`ivrom.refinement`) is interpolated from
    the classified coarse voxels, not classified from interpolated values.
    """
    dtype = STORAGE[storage]
    world_axes = slice_axes(axis)
    perm = tuple(2 - w for w in world_axes)
    va = np.transpose(v, perm)
    nk, nj, ni = va.shape
    spacing_xyz = tuple(spacing_zyx[::-1])
    spacing_kji = tuple(float(spacing_xyz[w]) for w in world_axes)
    table = transfer_table(transfer)
    if classified is not None:
        sigma_a = np.transpose(classified.sigma_t, perm)
        albedo_a = np.transpose(classified.albedo, (*perm, 3))
    sigma = np.zeros((nk, nj + 2, ni + 2), dtype=dtype)
    albedo = np.empty((nk, 3, nj + 2, ni + 2), dtype=dtype)
    bounds = np.full((nk, 4), -1, dtype=np.int64)
    row_cols = np.full((nk, nj, 2), -1, dtype=np.int32)

    step = _chunk(perm)

    def chunk(k0: int) -> None:
        k1 = min(k0 + step, nk)
        if classified is None:
            ch = evaluate_transfer(table, _slices(va, k0, k1))
            sig, alb = ch[..., 0], ch[..., 1:]
        else:
            sig = np.ascontiguousarray(sigma_a[k0:k1], dtype=np.float32)
            alb = np.ascontiguousarray(albedo_a[k0:k1], dtype=np.float32)
        sigma[k0:k1, 1:-1, 1:-1] = as_storage(sig, dtype)
        albedo[k0:k1, :, 1:-1, 1:-1] = as_storage(np.moveaxis(alb, -1, 1), dtype)
        _occupancy(sig > 0, bounds[k0:k1], row_cols[k0:k1])

    _run_chunks(chunk, range(0, nk, step), threads)
    _pad_edges(albedo)
    return AxisLayout(
        axis=axis,
        world_axes=world_axes,
        shape=(nk, nj, ni),
        dtype=dtype,
        sigma=sigma,
        albedo=albedo,
        v=va,
        bounds=bounds,
        row_cols=row_cols,
        spacing_kji=spacing_kji,
    )


def _run_chunks(fn, starts, threads: int) -> list:
    """``fn(start)`` for every chunk, on a thread pool when ``threads > 1`` (NumPy releases
    the GIL in ufuncs and gathers, and the chunks write disjoint slices)."""
    if threads <= 1:
        return [fn(s) for s in starts]
    with ThreadPoolExecutor(threads) as pool:
        return list(pool.map(fn, starts))


def add_gradients(layout: AxisLayout, threads: int = 1, base=None) -> None:
    """Store ``∇v`` (central differences in world units, as :func:`gradient`) in the layout,
    scaled by ``1 / (range / min spacing)`` so that float16 cannot overflow.

    ``base`` (a :class:`ivrom.refinement.BaseGradient`, at a refined level) replaces the central
    differences of the layout's own values: the base grid's gradient interpolated onto the fine
    voxels, its peak the base grid's, so eq. (8) reads one field at every level.
    """
    if layout.grad is not None:
        return
    if base is not None:
        _add_base_gradients(layout, base, threads)
        return
    va = layout.v
    nk, nj, ni = layout.shape
    sk, sj, si = layout.spacing_kji
    v_range = float(va.max()) - float(va.min()) if va.size else 0.0
    scale = max(v_range / min(sk, sj, si), 1e-30)
    grad = np.empty((nk, 3, nj + 2, ni + 2), dtype=layout.dtype)
    # Slice-frame axis (k, j, i) → world component (x, y, z) of the stored gradient.
    comp = layout.world_axes
    inv = np.float32(1.0 / scale)
    step = _chunk(tuple(2 - w for w in layout.world_axes))

    def chunk(k0: int) -> float:
        k1 = min(k0 + step, nk)
        h0, h1 = max(k0 - 1, 0), min(k1 + 1, nk)
        block = _slices(va, h0, h1)
        g = np.empty((3, *block.shape), dtype=np.float32)
        for ax, h in zip((0, 1, 2), (sk, sj, si), strict=True):
            _central_differences(block, ax, h, g[comp[ax]])
        g = g[:, k0 - h0 : k0 - h0 + (k1 - k0)]
        r2 = np.square(g[0])
        r2 += np.square(g[1])
        r2 += np.square(g[2])
        g *= inv
        grad[k0:k1, :, 1:-1, 1:-1] = np.moveaxis(g.astype(layout.dtype), 0, 1)
        return float(r2.max())

    peak_sq = max(_run_chunks(chunk, range(0, nk, step), threads), default=0.0)
    _pad_edges(grad)
    layout.grad = grad
    layout.grad_peak = float(np.sqrt(np.float32(peak_sq)))
    layout.grad_scale = scale


def _add_base_gradients(layout: AxisLayout, base, threads: int) -> None:
    """:func:`add_gradients` from a :class:`ivrom.refinement.BaseGradient`: each chunk of
    slices interpolated from the base grid's gradient, scaled by its peak (``|·| ≤ 1``)."""
    nk, nj, ni = layout.shape
    perm = tuple(2 - w for w in layout.world_axes)
    scale = max(base.peak, 1e-30)
    inv = np.float32(1.0 / scale)
    grad = np.empty((nk, 3, nj + 2, ni + 2), dtype=layout.dtype)
    step = _chunk(perm)

    def chunk(k0: int) -> None:
        k1 = min(k0 + step, nk)
        g = np.transpose(base.fine(perm[0], k0, k1), (*perm, 3)) * inv
        grad[k0:k1, :, 1:-1, 1:-1] = np.moveaxis(g, -1, 1).astype(layout.dtype)

    _run_chunks(chunk, range(0, nk, step), threads)
    _pad_edges(grad)
    layout.grad = grad
    layout.grad_peak = base.peak
    layout.grad_scale = scale


def coarsen_layout(layout: AxisLayout, m: int) -> AxisLayout:
    """The layout at ``1/m`` of its in-plane resolution: ``m × m`` block means of every channel
    (a partial block at the high edge averages the voxels it has), ``v`` likewise."""
    nk, nj, ni = layout.shape
    cj, ci = -(-nj // m), -(-ni // m)

    def reduce(a: np.ndarray, padded: bool) -> np.ndarray:
        core = a[..., 1:-1, 1:-1] if padded else a
        out = np.zeros((*core.shape[:-2], cj, ci), dtype=np.float32)
        cnt = np.zeros((cj, ci), dtype=np.float32)
        for dj in range(m):
            for di in range(m):
                part = core[..., dj::m, di::m]
                out[..., : part.shape[-2], : part.shape[-1]] += part
                cnt[: part.shape[-2], : part.shape[-1]] += 1.0
        out /= cnt
        return out

    def repad(core: np.ndarray, edge: bool) -> np.ndarray:
        out = np.zeros((*core.shape[:-2], cj + 2, ci + 2), dtype=layout.dtype)
        out[..., 1:-1, 1:-1] = as_storage(core, layout.dtype)
        if edge:
            _pad_edges(out)
        return out

    sigma = repad(reduce(layout.sigma, True), edge=False)
    albedo = repad(reduce(layout.albedo, True), edge=True)
    v = reduce(layout.v, False)
    bounds = np.full((nk, 4), -1, dtype=np.int64)
    row_cols = np.full((nk, cj, 2), -1, dtype=np.int32)
    _occupancy(sigma[:, 1:-1, 1:-1] > 0, bounds, row_cols)
    sk, sj, si = layout.spacing_kji
    out = AxisLayout(
        axis=layout.axis,
        world_axes=layout.world_axes,
        shape=(nk, cj, ci),
        dtype=layout.dtype,
        sigma=sigma,
        albedo=albedo,
        v=v,
        bounds=bounds,
        row_cols=row_cols,
        spacing_kji=(sk, sj * m, si * m),
    )
    if layout.grad is not None:
        out.grad = repad(reduce(layout.grad, True), edge=True)
        out.grad_peak, out.grad_scale = layout.grad_peak, layout.grad_scale
    return out


def _pad_edges(a: np.ndarray) -> None:
    """Copy the edge voxels of a ``[..., j, i]`` array padded by one into its pad."""
    a[..., 0, :] = a[..., 1, :]
    a[..., -1, :] = a[..., -2, :]
    a[..., :, 0] = a[..., :, 1]
    a[..., :, -1] = a[..., :, -2]


def _occupancy(occ: np.ndarray, bounds: np.ndarray, row_cols: np.ndarray) -> None:
    """Fill ``bounds`` (K, 4) and ``row_cols`` (K, J, 2) from a (K, J, I) occupancy mask."""
    ni = occ.shape[2]
    any_row = occ.any(axis=2)
    first = np.argmax(occ, axis=2)
    last = ni - 1 - np.argmax(occ[:, :, ::-1], axis=2)
    row_cols[..., 0] = np.where(any_row, first, -1)
    row_cols[..., 1] = np.where(any_row, last, -1)
    for k in range(occ.shape[0]):
        rows = np.flatnonzero(any_row[k])
        if rows.size:
            bounds[k] = (rows[0], rows[-1], first[k][any_row[k]].min(), last[k][any_row[k]].max())
