"""Compositing the sheared slices into the intermediate image: the optical models' inner loop.

Li et al. 2008, §4 (3): absorption + emission, with the direct term lit by the light buffer
(eqs. 16–18) and the indirect term by the blurred indirect buffer (eqs. 19–20). Front to back
when the light travels the view's way through the slices, back to front with the over operator
when it comes from behind (§4 (3)), so the light always propagates from its own side.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from ivrom.light import LightPropagator, _bracket, _union
from ivrom.shearwarp import ImagePlane, resample_slice

__all__ = ["Channels", "SlabModel", "composite", "shadow_factor"]


@dataclass(frozen=True)
class Channels:
    """Where each quantity sits in the per-slice channel stack (``None`` = not carried)."""

    sigma: int = 0
    direct: slice | None = None
    indirect: slice | None = None
    light_direct: int | None = None
    light_indirect: int | None = None


@dataclass(frozen=True)
class SlabModel:
    """What one slab emits and how it is lit.

    Attributes
    ----------
    ds_v : float
        World path length of a view ray through one slab.
    rho : float
        Ratio of the light's to the view's path length through one slab.
    shadow : str
        ``exact``, ``paper``, or ``none`` (unshadowed: absorption and Blinn–Phong).
    sigma_i_ratio : float
        ``σ_i / σ_t``.
    from_behind : bool
        The light enters the slabs from the back (back-to-front compositing).
    early_termination : float
        Transmittance below which a front-to-back ray stops.
    """

    ds_v: float
    rho: float
    shadow: str
    sigma_i_ratio: float
    from_behind: bool
    early_termination: float


def shadow_factor(tau_v: np.ndarray, rho: float, from_behind: bool) -> np.ndarray:
    """Emission of a homogeneous slab lit by its entering light, per unit ``a L_g I_pre``.

    DESIGN.md §2: with view and light optical depths ``τ_v`` and ``τ_l = ρ τ_v`` through the slab,
    integrating the light's attenuation inside it gives, for a light on the viewer's side,
    ``(1 − e^{−(τ_v + τ_l)}) τ_v / (τ_v + τ_l)`` and, for a light entering from the back,
    ``τ_v (e^{−τ_l} − e^{−τ_v}) / (τ_v − τ_l)``. Both are exact for piecewise-constant media;
    the paper's eq. (16) uses ``α_v = 1 − e^{−τ_v}`` instead.

    Parameters
    ----------
    tau_v : ndarray
        View optical depth of the slab (dimensionless).
    rho : float
        ``τ_l / τ_v``, the light's path length over the view's through the slab.
    """
    if not from_behind:
        return -np.expm1(-(1.0 + rho) * tau_v) / np.float32(1.0 + rho)
    gap = 1.0 - rho
    if abs(gap) < 1e-6:
        return tau_v * np.exp(-tau_v)
    # e^{−ρτ} − e^{−τ} = e^{−ρτ} (1 − e^{−(1 − ρ)τ}): no cancellation for small τ.
    return np.exp(-rho * tau_v) * (-np.expm1(-gap * tau_v)) / np.float32(gap)


def composite(
    stack: np.ndarray,
    bounds: np.ndarray,
    kappa: np.ndarray,
    plane: ImagePlane,
    channels: Channels,
    model: SlabModel,
    light: LightPropagator | None = None,
    light_plane: ImagePlane | None = None,
    *,
    progress: bool | None = None,
) -> np.ndarray:
    """Composite every slab into the intermediate image.

    Parameters
    ----------
    stack : ndarray, shape (nk, C, nj + 2, ni + 2)
        Per-voxel channels in slice-frame layout, zero-padded by one pixel in ``j`` and ``i``.
    bounds : ndarray, shape (nk, 4)
        Non-zero box of each slice (:func:`~ivrom.shearwarp.slice_bounds`).
    kappa : ndarray, shape (Q,)
        Slab centres along ``k``, voxel units.
    plane : ImagePlane
        The view's intermediate image.
    light, light_plane : optional
        The interleaved light buffer and its plane; ``None`` when the light comes from a light
        volume (channels ``light_direct``, ``light_indirect``) or is not needed.

    Returns
    -------
    ndarray, shape (7, Hi, Wi), float32
        Direct RGB, indirect RGB (both per unit ``L_g``) and the view transmittance.
    """
    nk = stack.shape[0]
    out = np.zeros((7, *plane.size), dtype=np.float32)
    c_direct, c_indirect, t_view = out[0:3], out[3:6], out[6]
    t_view[...] = 1.0
    ds_v = np.float32(model.ds_v)
    order = range(kappa.size - 1, -1, -1) if model.from_behind else range(kappa.size)
    if progress is None:
        progress = sys.stderr.isatty() and kappa.size * out[0].size > 4_000_000
    bar = tqdm(order, total=kappa.size, desc="slices", disable=not progress, leave=False)
    for q in bar:
        kq = float(kappa[q])
        k0, k1, w = _bracket(kq, nk)
        box = _union(bounds[k0], bounds[k1]) if w > 0 else bounds[k0]
        if box[0] < 0:
            if light is not None:
                light.begin(None, (0, 0))
                light.end()
            continue
        slab = stack[k0] if w == 0 else stack[k0] * np.float32(1 - w) + stack[k1] * np.float32(w)
        c_v = plane.c(kq)
        if light is not None:
            c_l = light_plane.c(kq)
            sig_l, origin_l = resample_slice(slab[channels.sigma : channels.sigma + 1], c_l, box)
            light.begin(sig_l[0], origin_l)
            rel = (c_v[0] - c_l[0], c_v[1] - c_l[1])
        if not model.from_behind and model.early_termination > 0:
            box = _alive(box, c_v, t_view, model.early_termination)
            if box is None:
                if light is not None:
                    light.end()
                continue
        vals, origin = resample_slice(slab, c_v, box)
        size = vals.shape[1:]
        win = (slice(origin[0], origin[0] + size[0]), slice(origin[1], origin[1] + size[1]))
        tau = vals[channels.sigma] * ds_v
        alpha = -np.expm1(-tau)

        e_direct = e_indirect = None
        if channels.direct is not None:
            if model.shadow == "none":
                weight = alpha
            elif light is not None:
                i_pre = light.direct(rel, origin, size)
                if model.shadow == "exact":
                    weight = i_pre * shadow_factor(tau, model.rho, model.from_behind)
                else:
                    # Li et al. 2008, eq. (16) as printed: the slab lit by the light before it.
                    weight = i_pre * alpha
            else:
                weight = vals[channels.light_direct] * alpha
            e_direct = vals[channels.direct] * weight
        if channels.indirect is not None:
            p = (
                light.indirect(rel, origin, size)
                if light is not None
                else vals[channels.light_indirect]
            )
            # Li et al. 2008, eq. (20): α_now^I C_now^I (1 − O_pre^D) I_post^I I_a^I.
            alpha_i = -np.expm1(-tau * np.float32(model.sigma_i_ratio))
            e_indirect = vals[channels.indirect] * (alpha_i * p)
        if light is not None:
            light.end()

        trans = np.exp(-tau)
        tv = t_view[win]
        if model.from_behind:
            # The over operator, back to front: C ← E + (1 − α) C.
            if e_direct is not None:
                c_direct[:, win[0], win[1]] = e_direct + trans * c_direct[:, win[0], win[1]]
            if e_indirect is not None:
                c_indirect[:, win[0], win[1]] = e_indirect + trans * c_indirect[:, win[0], win[1]]
        else:
            # Li et al. 2008, eqs. (16)–(17): C += (1 − O) E, O += α (1 − O).
            if e_direct is not None:
                c_direct[:, win[0], win[1]] += tv * e_direct
            if e_indirect is not None:
                c_indirect[:, win[0], win[1]] += tv * e_indirect
        t_view[win] = tv * trans
    bar.close()
    return out


def _alive(
    box: np.ndarray, c: tuple[float, float], t_view: np.ndarray, threshold: float
) -> np.ndarray | None:
    """Shrink a slice's box to the rows and columns whose rays are still open (early ray
    termination, Lacroute 1994, reduced to a box); ``None`` when every ray it touches stopped."""
    r0, r1, c0, c1 = (int(x) for x in box)
    y0, x0 = int(np.floor(c[0])), int(np.floor(c[1]))
    b0, a0 = r0 - 1 - y0, c0 - 1 - x0
    open_ = t_view[b0 : b0 + r1 - r0 + 2, a0 : a0 + c1 - c0 + 2] >= threshold
    rows = np.flatnonzero(open_.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(open_.any(axis=0))
    # Window row b reads source rows b + y0 + 1 and b + y0 + 2: keep the box rows that feed the
    # open window rows, and never shrink below the original box.
    return np.array(
        [
            max(r0, r0 + rows[0] - 1),
            min(r1, r0 + rows[-1]),
            max(c0, c0 + cols[0] - 1),
            min(c1, c0 + cols[-1]),
        ]
    )
