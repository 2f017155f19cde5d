"""An independent single-scattering integrator for tests: brute-force ray marching.

No Shear-Warp, no slices, no light buffers: for every pixel, march the camera ray in small steps
through the trilinearly interpolated σ_t grid (cell-centred, clamped inside the box, zero
outside, as Mitsuba's gridvolume), and at every step march again towards the light. It evaluates
docs/design.md §2's integral ``L = ∫ T_v σ_t a p E T_l ds`` with the midpoint rule (error O(ds²)).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ivrom.classification import classify
from ivrom.phase import cos_scattering_angle, phase_value
from ivrom.presets import resolve_transfer
from ivrom.volume import load_volume


def _lookup(grid: np.ndarray, geometry, pts: np.ndarray) -> np.ndarray:
    q = geometry.world_to_index(pts)
    inside = np.all((pts >= geometry.box_min) & (pts <= -geometry.box_min), axis=-1)
    coords = np.stack([q[..., 2], q[..., 1], q[..., 0]])
    vals = ndimage.map_coordinates(grid, coords, order=1, mode="nearest", prefilter=False)
    return np.where(inside, vals, 0.0)


def single_scattering(scene, *, ds: float = 0.2, ds_light: float = 0.4) -> np.ndarray:
    """Single-scattering image (H, W, 3) of the scene by brute-force marching (world units)."""
    v = load_volume(scene)
    cls = classify(v, resolve_transfer(scene, v))
    geometry = scene.geometry(v.shape)
    view = scene.view(geometry)
    d_v, d_l = view.d_v, scene.light_direction
    radius = geometry.radius
    origins = view.pixel_centres().reshape(-1, 3) - d_v * radius
    n_steps = int(np.ceil(2 * radius / ds))
    t_view = np.ones(origins.shape[0])
    out = np.zeros((origins.shape[0], 3))
    n_light = int(np.ceil(2 * radius / ds_light))
    for s in range(n_steps):
        x = origins + d_v * ((s + 0.5) * ds)
        sigma = _lookup(cls.sigma_t, geometry, x)
        live = sigma > 0
        if live.any():
            xs = x[live]
            tau_l = np.zeros(xs.shape[0])
            for m in range(n_light):
                tau_l += _lookup(cls.sigma_t, geometry, xs - d_l * ((m + 0.5) * ds_light))
            t_l = np.exp(-tau_l * ds_light)
            albedo = np.stack(
                [_lookup(cls.albedo[..., c], geometry, xs) for c in range(3)], axis=-1
            )
            tau = sigma[live] * ds
            t_mid = t_view[live] * np.exp(-0.5 * tau)
            out[live] += (t_mid * sigma[live] * ds * t_l)[:, None] * albedo
            t_view[live] *= np.exp(-tau)
    p = phase_value(scene.phase.type, scene.phase.g, cos_scattering_angle(d_l, d_v))
    e = np.asarray(scene.light.irradiance)
    return (out * p * e).reshape(view.height, view.width, 3)
