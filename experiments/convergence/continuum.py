"""IVROM's continuum image and the split of a row's error in image space.

``ivrom.refine = m`` renders the same model on ``m×`` finer grids (:mod:`ivrom.refinement`). The
images ``I_m`` of one row at levels of constant ratio ``r`` converge to the model's continuum
image ``I∞`` as ``I_m = I∞ + C·m^(−p)`` per pixel and channel. This module fits the order ``p``
from the levels' image differences, extrapolates the images themselves (Richardson, per pixel
with the one fitted order) and splits the error of each level against the reference ``R``
*where it adds up*, in the image:

    I_m − R = (I_m − I∞) + (I∞ − R)        (discretization + model, per pixel and channel)

Metrics are taken of each part: the model error is every metric of ``I∞`` against ``R`` (with
the reference's noise floor), the discretization of level ``m`` the metric of ``I_m`` against
``I∞``. Both are non-negative by construction. relMSE is a squared norm, so its parts add up
only with their cross term; all three are taken in the reference's own relMSE weights
(:func:`relative_weights`), so that for every level exactly

    relMSE(I_m, R) = relMSE(I∞, R) + relMSE_R(I_m, I∞) + 2⟨I_m − I∞, I∞ − R⟩_R

and the energy ratio splits as a product, ``Σ I_m / Σ R = (Σ I_m / Σ I∞)·(Σ I∞ / Σ R)``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from experiments.comparison.metrics import RELMSE_EPSILON
from ivrom.errors import InputError

__all__ = [
    "ASSUMED_ORDER",
    "DIFFERENCE_RTOL",
    "MIN_ALIGNMENT",
    "MIN_ORDER",
    "ImageExtrapolation",
    "Split",
    "extrapolate_images",
    "fit_order",
    "relative_weights",
    "split_error",
    "weighted_inner",
]

#: The order assumed from two levels: the slab and pixel discretizations are first order (a
#: one-voxel slab's quadrature and a point-sampled warp each err by O(h)).
ASSUMED_ORDER = 1.0

#: Observed orders below this are not trusted. The slab and pixel discretizations are first
#: order (a second-order part, where it still dominates at coarse levels, raises the observed
#: order towards 2), so an image converging slower than first order less 10 % (for the mix of
#: orders within one image) is not yet in the asymptotic range: there the levels oscillate at
#: edges (on the spheres scene at levels 1, 2, 4 the shadow row's silhouette ring changes sign
#: between levels, observed order 0.62; at 2, 4, 8 it converges at 2.04), and the formula would
#: amplify the last difference by ``1 / (r^p − 1)`` beyond the data.
MIN_ORDER = 0.9

#: The least cosine between two successive level differences that is extrapolated. In the
#: asymptotic range ``I_a − I_b = r^p (I_b − I_c)`` exactly: cosine 1. On the spheres scene the
#: asymptotic levels 2, 4, 8 measure 0.94–0.95, the pre-asymptotic 1, 2, 4 −0.79 to 0.16 (the
#: silhouettes oscillate between levels): below this the levels are not extrapolated.
MIN_ALIGNMENT = 0.8

#: Differences between levels below this fraction of the images' norm count as zero: the
#: images are float32, and renders that agree to rounding differ by about this much.
DIFFERENCE_RTOL = 1e-6

#: Per-pixel orders are taken where both differences exceed this fraction of the largest last
#: difference (elsewhere a ratio of rounding errors would pose as an order).
PIXEL_ORDER_RTOL = 1e-3


def relative_weights(
    reference: np.ndarray, mask: np.ndarray, epsilon: float = RELMSE_EPSILON
) -> np.ndarray:
    """relMSE's per-entry weights, ``1 / (μ² (r/μ)² + μ² ε)`` on the mask and 0 elsewhere.

    With them ``mean_w((x − r)²)`` over the masked entries is exactly
    :func:`experiments.comparison.metrics.relmse` (Rousselle et al. 2011, ε in units of the
    reference's mean ``μ``), and the same weights measure every other difference of images
    (:func:`split_error`).

    Parameters
    ----------
    reference : ndarray, shape (H, W, 3)
        The reference radiance.
    mask : ndarray of bool, shape (H, W)

    Returns
    -------
    ndarray, shape (H, W, 3), float64
        Per-entry weights (1 / radiance²).
    """
    r = np.asarray(reference, dtype=np.float64)
    m = np.asarray(mask, dtype=bool)
    if r.ndim != 3 or m.shape != r.shape[:2]:
        raise InputError(f"relative_weights: mask {m.shape} does not match the image {r.shape}")
    if not m.any():
        raise InputError("relative_weights: the mask selects no pixel")
    mu = float(r[m].mean())
    if not mu > 0.0:
        raise InputError(f"relative_weights: the reference's mean over the mask is {mu:g}")
    w = np.zeros_like(r)
    w[m] = 1.0 / (r[m] ** 2 + epsilon * mu**2)
    return w


def weighted_inner(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> float:
    """``⟨a, b⟩_w``: the mean of ``a·b·w`` over the entries of non-zero weight.

    Parameters
    ----------
    a, b : ndarray, shape (H, W, 3)
        Radiance differences.
    w : ndarray, shape (H, W, 3)
        :func:`relative_weights`.
    """
    sel = w > 0
    return float(np.mean(a[sel] * b[sel] * w[sel]))


def fit_order(d_first: float, d_last: float, ratio: float, *, tol: float = 0.0) -> float | None:
    """The observed order ``p = log(d_first / d_last) / log(r)`` of two successive differences'
    norms, or None where the sequence is not in its asymptotic range.

    None when ``d_last ≤ tol`` (the levels have stopped moving), when the differences do not
    shrink, or when they shrink slower than order :data:`MIN_ORDER`.

    Parameters
    ----------
    d_first, d_last : float
        Norms of the coarser and of the finer difference (≥ 0).
    ratio : float
        The constant ratio ``r > 1`` between levels.
    tol : float
        Differences at or below it count as zero.
    """
    if d_last <= tol or d_first <= tol:
        return None
    q = d_first / d_last
    if q < ratio**MIN_ORDER:
        return None
    return math.log(q) / math.log(ratio)


@dataclass(frozen=True)
class ImageExtrapolation:
    """A row's images extrapolated to ``m → ∞``.

    Attributes
    ----------
    continuum : ndarray, shape (H, W, 3), float32
        ``I∞``, clipped at 0 (radiance; an extrapolation may overshoot below zero where a level
        over-darkens). The finest level where no order was fitted.
    order : float or None
        The order ``p`` used: observed from the last three levels, :data:`ASSUMED_ORDER` from
        two, None where none could be fitted (then ``continuum`` is the finest level).
    orders : tuple of float or None
        The observed order of every three successive levels, coarse to fine (None where the
        differences do not shrink): with four levels or more, whether the coarser levels
        converge at the order the finest ones show.
    order_assumed : bool
        Whether ``order`` is assumed (two levels).
    alignment : float or None
        The cosine between the last two level differences (1 in the asymptotic range; below
        :data:`MIN_ALIGNMENT` no order is fitted); None from two levels.
    order_spread : (float, float) or None
        The quartiles of the per-pixel orders ``log(|d_a| / |d_b|) / log r`` where both
        differences are resolved: how uniformly the image converges.
    converged : bool or None
        Whether the differences between successive levels shrink; None from two levels.
    differences : tuple of float
        ``‖I_k − I_k+1‖`` in the reference's relMSE weights (root mean), coarse to fine.
    clipped : float
        The fraction of masked entries of the extrapolation below zero, set to zero.
    """

    continuum: np.ndarray
    order: float | None
    orders: tuple[float | None, ...]
    order_assumed: bool
    alignment: float | None
    order_spread: tuple[float, float] | None
    converged: bool | None
    differences: tuple[float, ...]
    clipped: float


def _pixel_order_spread(
    d_first: np.ndarray, d_last: np.ndarray, w: np.ndarray, ratio: float
) -> tuple[float, float] | None:
    sel = w > 0
    a, b = np.abs(d_first[sel]), np.abs(d_last[sel])
    tol = PIXEL_ORDER_RTOL * float(b.max()) if b.size else 0.0
    ok = (a > tol) & (b > tol) & (np.sign(d_first[sel]) == np.sign(d_last[sel]))
    if not ok.any():
        return None
    p = np.log(a[ok] / b[ok]) / math.log(ratio)
    lo, hi = np.percentile(p, [25, 75])
    return float(lo), float(hi)


def extrapolate_images(
    images: Sequence[np.ndarray], ratio: float, weights: np.ndarray
) -> ImageExtrapolation:
    """Richardson extrapolation of a row's images at levels of constant ratio.

    The order is fitted once for the whole image from the last three levels' difference norms
    (``‖I_a − I_b‖ / ‖I_b − I_c‖ = r^p``; :func:`fit_order`), then every pixel and channel is
    extrapolated with it, ``I∞ = I_c + (I_c − I_b) / (r^p − 1)``. From two levels the order is
    :data:`ASSUMED_ORDER`. Where no order can be fitted (the differences do not shrink, shrink
    slower than :data:`MIN_ORDER`, point different ways — cosine below :data:`MIN_ALIGNMENT` —
    or have stopped) the finest level stands for the continuum.

    Parameters
    ----------
    images : sequence of ndarray, shape (H, W, 3), length ≥ 2
        The row's images, coarse to fine (radiance).
    ratio : float
        The constant ratio ``r > 1`` between levels.
    weights : ndarray, shape (H, W, 3)
        :func:`relative_weights` of the reference: the norm the order is fitted in.

    Returns
    -------
    ImageExtrapolation
    """
    if len(images) < 2:
        raise InputError("extrapolate_images: needs at least two levels")
    if not ratio > 1:
        raise InputError(f"extrapolate_images: the level ratio must exceed 1, got {ratio}")
    ims = [np.asarray(i, dtype=np.float64) for i in images]
    if any(i.shape != weights.shape for i in ims):
        raise InputError("extrapolate_images: every level must match the reference's shape")
    diffs = [a - b for a, b in itertools.pairwise(ims)]
    norms = tuple(math.sqrt(weighted_inner(d, d, weights)) for d in diffs)
    scale = math.sqrt(weighted_inner(ims[-1], ims[-1], weights))
    tol = DIFFERENCE_RTOL * scale
    spread = alignment = None
    converged: bool | None
    orders = tuple(
        math.log(a / b) / math.log(ratio) if a > tol and b > tol and a > b else None
        for a, b in itertools.pairwise(norms)
    )
    if len(ims) == 2:
        order = None if norms[-1] <= tol else ASSUMED_ORDER
        assumed, converged = order is not None, (True if order is None else None)
    else:
        order = fit_order(norms[-2], norms[-1], ratio, tol=tol)
        if norms[-2] > tol and norms[-1] > tol:
            alignment = weighted_inner(diffs[-2], diffs[-1], weights) / (norms[-2] * norms[-1])
            if alignment < MIN_ALIGNMENT:
                order = None
        assumed = False
        converged = norms[-1] <= tol or norms[-1] < norms[-2]
        spread = _pixel_order_spread(diffs[-2], diffs[-1], weights, ratio)
    finest = ims[-1]
    if order is None:
        continuum = finest.copy()
    else:
        continuum = finest - diffs[-1] / (ratio**order - 1.0)
    sel = weights > 0
    clipped = float(np.mean(continuum[sel] < 0.0)) if sel.any() else 0.0
    return ImageExtrapolation(
        continuum=np.maximum(continuum, 0.0).astype(np.float32),
        order=order,
        orders=orders,
        order_assumed=assumed,
        alignment=alignment,
        order_spread=spread,
        converged=converged,
        differences=norms,
        clipped=clipped,
    )


@dataclass(frozen=True)
class Split:
    """One level's error against the reference, split at the continuum image.

    All relMSE values in the reference's weights (:func:`relative_weights`), dimensionless.

    Attributes
    ----------
    total : float
        relMSE of the level against the reference (its noise included).
    model : float
        relMSE of the continuum against the reference: the optical model's error.
    discretization : float
        relMSE of the level against the continuum: the grid's error (≥ 0; no noise in it).
    cross : float
        ``2⟨I_m − I∞, I∞ − R⟩``: ``total = model + discretization + cross`` exactly.
    energy_discretization : float or None
        ``Σ I_m / Σ I∞`` over the mask (1 where the grid loses no light); None where the
        continuum is black.
    """

    total: float
    model: float
    discretization: float
    cross: float
    energy_discretization: float | None

    @property
    def share(self) -> float | None:
        """The discretization's share of the two parts, ``d / (d + model)`` in [0, 1]."""
        both = self.discretization + self.model
        return None if not both > 0 else self.discretization / both


def split_error(
    level: np.ndarray, continuum: np.ndarray, reference: np.ndarray, weights: np.ndarray
) -> Split:
    """Split one level's relMSE at the continuum image (this module's identity).

    Parameters
    ----------
    level, continuum, reference : ndarray, shape (H, W, 3)
        ``I_m``, ``I∞`` and ``R`` (radiance).
    weights : ndarray, shape (H, W, 3)
        :func:`relative_weights` of the reference.

    Returns
    -------
    Split
    """
    x = np.asarray(level, dtype=np.float64)
    c = np.asarray(continuum, dtype=np.float64)
    r = np.asarray(reference, dtype=np.float64)
    d, e = x - c, c - r
    sel = weights > 0
    total_c = float(c[sel].sum())
    return Split(
        total=weighted_inner(x - r, x - r, weights),
        model=weighted_inner(e, e, weights),
        discretization=weighted_inner(d, d, weights),
        cross=2.0 * weighted_inner(d, e, weights),
        energy_discretization=float(x[sel].sum()) / total_c if total_c > 0 else None,
    )
