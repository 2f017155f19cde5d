"""Classification: per-voxel optical properties from the scalar field (Li et al. 2008, §4 (1)–(2)).

Everything here runs once per volume and transfer function, before any view: pre-classified
Shear-Warp resamples these per-voxel quantities, exactly as Mitsuba's gridvolumes interpolate
the same σ_t and albedo grids (DESIGN.md §1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ivrom.scene import Transfer

__all__ = [
    "Classified",
    "alpha_from_sigma",
    "classify",
    "direct_weight",
    "gradient",
    "indirect_weight",
    "opacity_correction",
    "shading_factor",
]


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
    xp = np.asarray(transfer.values, dtype=np.float64)
    sigma_t = np.interp(v, xp, np.asarray(transfer.sigma_t)).astype(np.float32)
    albedo_pts = np.asarray(transfer.albedo, dtype=np.float64)
    albedo = np.stack(
        [np.interp(v, xp, albedo_pts[:, c]).astype(np.float32) for c in range(3)], axis=-1
    )
    sigma_i = (sigma_t * np.float32(transfer.sigma_i_ratio)).astype(np.float32)
    return Classified(sigma_t=sigma_t, albedo=albedo, sigma_i=sigma_i)


def alpha_from_sigma(sigma: np.ndarray, ds: float) -> np.ndarray:
    """Opacity of a homogeneous segment: ``α = 1 − exp(−σ Δs)``.

    Li et al. 2008, eq. (15): the transmittance of a segment is ``t_i = exp(−τ Δx)``, and
    ``α = 1 − T``. With ``Δs`` = one voxel this is the paper's lookup table; σ in 1 / world unit,
    ``ds`` in world units.
    """
    return -np.expm1(-np.asarray(sigma) * np.float32(ds))


def opacity_correction(alpha0: np.ndarray, ds_ratio: float) -> np.ndarray:
    """Opacity at sample spacing ``Δs`` from the table at ``Δs₀``: ``α' = 1 − (1 − α)^{Δs/Δs₀}``.

    Li et al. 2008, §4 (1) (Lacroute's correction for sheared rays). Computed through logs so that
    α → 1 and tiny α stay accurate.
    """
    a = np.clip(np.asarray(alpha0, dtype=np.float64), 0.0, 1.0)
    with np.errstate(divide="ignore"):
        return -np.expm1(np.log1p(-a) * ds_ratio)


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


def direct_weight(grad_norm: np.ndarray, factor: float) -> np.ndarray:
    """``w_D ∝ |∇v|`` (Li et al. 2008, §4 (2)), scaled to [0, 1] by the volume's maximum, times
    the user's factor, clipped to [0, 1] so that eq. (10)'s ``1 − w`` stays a weight."""
    peak = float(grad_norm.max()) if grad_norm.size else 0.0
    if peak <= 0.0 or factor == 0.0:
        return np.zeros_like(grad_norm, dtype=np.float32)
    return np.clip(grad_norm * np.float32(factor / peak), 0.0, 1.0).astype(np.float32)


def indirect_weight(v: np.ndarray, factor: float) -> np.ndarray:
    """``w_I ∝ v`` (Li et al. 2008, §4 (2)), scaled to [0, 1] by the volume's range from
    ``min(v, 0)`` (so ``v / max v`` for non-negative data), times the factor, clipped to [0, 1]."""
    lo = min(float(v.min()), 0.0)
    span = float(v.max()) - lo
    if span <= 0.0 or factor == 0.0:
        return np.zeros(v.shape, dtype=np.float32)
    return np.clip((v - np.float32(lo)) * np.float32(factor / span), 0.0, 1.0).astype(np.float32)


def shading_factor(
    grad: np.ndarray,
    w_d: np.ndarray,
    to_light: np.ndarray,
    to_viewer: np.ndarray,
    specular_exponent: float,
) -> np.ndarray:
    """Eq. (10)'s ``(1 − w) + w p_D`` with eq. (8)'s gradient phase function.

    Li et al. 2008, eq. (8): ``p_D = |N·ω'| + |N·h|^n`` with ``h = (ω + ω')/|ω + ω'|``, ω' towards
    the light and ω towards the viewer. Eq. (8) is not normalized like a phase function; it is
    used as printed and the comparison measures what that costs (DESIGN.md §6). Where the gradient
    vanishes the normal is undefined, but there ``w = 0`` and the factor is 1.

    Parameters
    ----------
    grad : ndarray, shape (..., 3)
        Gradient, world ``(x, y, z)``.
    w_d : ndarray, shape (...)
        Weights in [0, 1].
    to_light, to_viewer : ndarray, shape (3,)
        Unit vectors ω' and ω.

    Returns
    -------
    ndarray, shape (...), float32
    """
    norm = np.linalg.norm(grad, axis=-1)
    safe = np.where(norm > 0, norm, 1.0).astype(np.float32)
    h = np.asarray(to_light, dtype=float) + np.asarray(to_viewer, dtype=float)
    hn = np.linalg.norm(h)
    h = h / hn if hn > 0 else np.zeros(3)
    n_dot_l = np.abs(grad @ np.asarray(to_light, dtype=np.float32)) / safe
    n_dot_h = np.abs(grad @ h.astype(np.float32)) / safe
    p_d = n_dot_l + np.power(n_dot_h, np.float32(specular_exponent))
    return ((1.0 - w_d) + w_d * p_d).astype(np.float32)
