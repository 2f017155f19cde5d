"""IVROM rendering: preprocessing, the light, the Shear-Warp composite and the warp.

``render(scene, model)`` is the public entry point. Models (``--model``):

- ``absorption``: absorption + emission, unshaded and unshadowed (eq. 1 with ``R = a L_g``);
- ``blinn-phong``: the paper's baseline, eq. (3): emission shaded by the gradient, no shadows;
- ``direct``: eqs. (8)–(11), (16)–(18): shadows through the light buffer and gradient-weighted
  direct scattering;
- ``indirect``: eqs. (12)–(15), (19)–(20): the blurred indirect buffer alone;
- ``ivrom``: direct + indirect.

Every model scales its emission by ``L_g = E p(θ)`` (DESIGN.md §2), so radiances are physical
and comparable with Mitsuba's.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ivrom.classification import (
    Classified,
    classify,
    direct_weight,
    gradient,
    indirect_weight,
    shading_factor,
)
from ivrom.compositing import Channels, SlabModel, composite
from ivrom.errors import InputError
from ivrom.frames import VolumeGeometry
from ivrom.light import LightPropagator, LightVolume, light_volume
from ivrom.phase import cos_scattering_angle, phase_value
from ivrom.scene import Scene
from ivrom.shearwarp import ImagePlane, factorize, sample_positions, slice_bounds, warp
from ivrom.volume import load_volume

__all__ = ["MODELS", "Prepared", "Rendering", "choose_light_mode", "prepare", "render"]

MODELS = ("absorption", "blinn-phong", "direct", "indirect", "ivrom")


@dataclass
class Prepared:
    """Per-volume work shared by every view: classification, gradients, light volumes.

    Attributes
    ----------
    v : ndarray, shape (nz, ny, nx)
        Scalar values.
    classified : Classified
        σ_t, albedo, σ_i per voxel.
    grad : ndarray, shape (nz, ny, nx, 3) or None
        ∇v in world units, computed on first use (only models with surface shading need it).
    light_volumes : dict
        Light volumes by light direction and settings: they do not depend on the view.
    seconds : float
        Wall time spent preparing so far.
    """

    v: np.ndarray
    classified: Classified
    geometry: VolumeGeometry
    spacing: tuple[float, float, float]
    grad: np.ndarray | None = None
    grad_norm: np.ndarray | None = None
    light_volumes: dict = field(default_factory=dict)
    seconds: float = 0.0

    def gradients(self) -> tuple[np.ndarray, np.ndarray]:
        """∇v (world ``(x, y, z)`` order) and ``|∇v|``, computed once."""
        if self.grad is None:
            t0 = time.perf_counter()
            self.grad = gradient(self.v, self.spacing)
            self.grad_norm = np.linalg.norm(self.grad, axis=-1).astype(np.float32)
            self.seconds += time.perf_counter() - t0
        return self.grad, self.grad_norm


@dataclass(frozen=True)
class Rendering:
    """One IVROM image and its parts.

    Attributes
    ----------
    model : str
    image : ndarray, shape (H, W, 3)
        The model's radiance, linear sRGB, physical units (irradiance units per steradian).
    direct, indirect : ndarray, shape (H, W, 3)
        Its direct and indirect parts (``image = direct + indirect``).
    light_mode : str
        ``interleaved``, ``volume`` or ``none`` (models without a light buffer).
    preprocess_s, render_s : float
        Wall seconds for per-volume preparation and for this view.
    """

    model: str
    image: np.ndarray
    direct: np.ndarray
    indirect: np.ndarray
    light_mode: str
    preprocess_s: float
    render_s: float


_PREPARED: dict[tuple, Prepared] = {}


def prepare(scene: Scene) -> Prepared:
    """Classify the scene's volume once (cached by volume and transfer function).

    Li et al. 2008, §4 (1)–(2): the transfer function becomes per-voxel tables before any view.
    """
    t0 = time.perf_counter()
    v = load_volume(scene)
    key = (id(v), scene.transfer, scene.volume.spacing)
    hit = _PREPARED.get(key)
    if hit is not None and hit.v is v:
        return hit
    classified = classify(v, scene.transfer)
    geometry = scene.geometry(v.shape)
    prepared = Prepared(v=v, classified=classified, geometry=geometry, spacing=scene.volume.spacing)
    prepared.seconds = time.perf_counter() - t0
    if len(_PREPARED) > 4:
        _PREPARED.clear()
    _PREPARED[key] = prepared
    return prepared


def choose_light_mode(scene: Scene, geometry: VolumeGeometry) -> str:
    """``interleaved`` when the light shares the view's principal axis, else ``volume``.

    The interleaved buffer lives in the view's slice frame; a light whose principal axis differs
    shears by more than one voxel per slice (beyond 45°, where VolPack refuses), and one
    perpendicular to the slices cannot be carried at all.
    """
    mode = scene.ivrom.light_mode
    view_fac = factorize(geometry, scene.view_direction)
    l_k = view_fac.direction_in(geometry, scene.light_direction)[2]
    if mode == "interleaved":
        if abs(l_k) < 1e-9:
            raise InputError(
                "ivrom.light_mode = 'interleaved' is impossible: the light is parallel to the "
                "slices; use 'volume' or 'auto'"
            )
        return mode
    if mode == "volume":
        return mode
    light_axis = int(np.argmax(np.abs(scene.light_direction / geometry.spacing_xyz)))
    return "interleaved" if light_axis == view_fac.axis and abs(l_k) > 1e-9 else "volume"


def render(
    scene: Scene, model: str = "ivrom", *, prepared: Prepared | None = None, progress=None
) -> Rendering:
    """Render one IVROM image of the scene.

    Parameters
    ----------
    scene : Scene
    model : str
        One of :data:`MODELS`.
    prepared : Prepared, optional
        Reuse another render's classification and light volumes (same volume and transfer).

    Returns
    -------
    Rendering
    """
    if model not in MODELS:
        raise InputError(f"unknown model {model!r} (choose from {', '.join(MODELS)})")
    prepared = prepared or prepare(scene)
    pre_before = prepared.seconds
    t0 = time.perf_counter()
    settings = scene.ivrom
    geometry = prepared.geometry
    view = scene.view(geometry)
    d_v, d_l = view.d_v, scene.light_direction
    cls = prepared.classified

    lit = model in ("direct", "ivrom")
    shaded = model in ("blinn-phong", "direct", "ivrom") and settings.w_direct > 0
    want_indirect = model in ("indirect", "ivrom") and settings.w_indirect > 0
    want_direct = model != "indirect"
    needs_light = lit or want_indirect
    light_mode = choose_light_mode(scene, geometry) if needs_light else "none"

    fac = factorize(geometry, d_v)
    nk, nj, ni = fac.shape
    kappa, h = sample_positions(nk, settings.sample_spacing)

    # Per-voxel channels, laid out in the view's slice frame: σ_t, then the colours that the
    # model emits (albedo times eq. 10's shading, and w_I times albedo for eq. 12).
    layers = [cls.sigma_t[..., None]]
    nxt = 1
    ch_direct = ch_indirect = ch_ld = ch_li = None
    if want_direct:
        colour = cls.albedo
        if shaded:
            grad, grad_norm = prepared.gradients()
            w_d = direct_weight(grad_norm, settings.w_direct)
            colour = (
                colour
                * shading_factor(grad, w_d, -d_l, -d_v, settings.specular_exponent)[..., None]
            )
        layers.append(colour)
        ch_direct, nxt = slice(nxt, nxt + 3), nxt + 3
    if want_indirect:
        w_i = indirect_weight(prepared.v, settings.w_indirect)
        layers.append(cls.albedo * w_i[..., None])
        ch_indirect, nxt = slice(nxt, nxt + 3), nxt + 3

    light = light_plane = None
    from_behind = False
    if light_mode == "volume":
        lv = _light_volume(prepared, scene, lit=lit, indirect=want_indirect)
        if lit:
            layers.append(lv.direct[..., None])
            ch_ld, nxt = nxt, nxt + 1
        if want_indirect:
            layers.append(lv.indirect[..., None])
            ch_li, nxt = nxt, nxt + 1
    elif light_mode == "interleaved":
        l_vox = fac.direction_in(geometry, d_l)
        from_behind = bool(l_vox[2] < 0)
        shear_l = (float(l_vox[1] / l_vox[2]), float(l_vox[0] / l_vox[2]))
        light_plane = ImagePlane.covering(shear_l, nj, ni, kappa)
        ds_l = geometry.spacing_xyz[fac.axis] / abs(d_l[fac.axis]) * h
        light = LightPropagator(
            light_plane,
            ds_l,
            scene.transfer.sigma_i_ratio,
            indirect=want_indirect,
            indirect_post=settings.indirect_post,
        )

    stack = np.zeros((nk, nxt, nj + 2, ni + 2), dtype=np.float32)
    start = 0
    for layer in layers:
        n = layer.shape[-1]
        stack[:, start : start + n, 1:-1, 1:-1] = np.moveaxis(fac.arrange(layer), -1, 1)
        start += n
    # Mitsuba clamps grid lookups to the edge voxels inside its box (DESIGN.md §4): colours and
    # light keep their edge values into the pad, while σ_t falls to zero there.
    stack[:, 1:, 0, :] = stack[:, 1:, 1, :]
    stack[:, 1:, -1, :] = stack[:, 1:, -2, :]
    stack[:, 1:, :, 0] = stack[:, 1:, :, 1]
    stack[:, 1:, :, -1] = stack[:, 1:, :, -2]
    bounds = slice_bounds(fac.arrange(cls.sigma_t) > 0)
    plane = ImagePlane.covering(fac.shear, nj, ni, kappa)
    ds_v = fac.ds_world * h
    rho = 0.0
    if light_mode == "interleaved":
        rho = abs(d_v[fac.axis]) / abs(d_l[fac.axis])
    slab = SlabModel(
        ds_v=ds_v,
        rho=rho,
        shadow=settings.shadow if lit else "none",
        sigma_i_ratio=scene.transfer.sigma_i_ratio,
        from_behind=from_behind,
        early_termination=settings.early_termination,
    )
    chans = Channels(
        sigma=0, direct=ch_direct, indirect=ch_indirect, light_direct=ch_ld, light_indirect=ch_li
    )
    inter = composite(
        stack, bounds, kappa, plane, chans, slab, light, light_plane, progress=progress
    )
    img = warp(inter[:6], plane, fac, geometry, view)

    l_g = np.asarray(scene.light.irradiance, dtype=np.float32) * np.float32(
        phase_value(scene.phase.type, scene.phase.g, cos_scattering_angle(d_l, d_v))
    )
    direct = img[..., 0:3] * l_g
    indirect = img[..., 3:6] * l_g
    render_s = time.perf_counter() - t0 - (prepared.seconds - pre_before)
    return Rendering(
        model=model,
        image=direct + indirect,
        direct=direct,
        indirect=indirect,
        light_mode=light_mode,
        preprocess_s=prepared.seconds,
        render_s=render_s,
    )


def _light_volume(prepared: Prepared, scene: Scene, *, lit: bool, indirect: bool) -> LightVolume:
    """The light volume for this light and these settings, swept once and reused across views."""
    s = scene.ivrom
    key = (
        tuple(np.round(scene.light_direction, 12)),
        scene.transfer.sigma_i_ratio,
        s.sample_spacing,
        s.shadow,
        s.indirect_post,
        indirect,
    )
    lv = prepared.light_volumes.get(key)
    if lv is None:
        t0 = time.perf_counter()
        lv = light_volume(
            prepared.classified.sigma_t,
            prepared.geometry,
            scene.light_direction,
            sigma_i_ratio=scene.transfer.sigma_i_ratio,
            sample_spacing=s.sample_spacing,
            shadow=s.shadow,
            indirect=indirect,
            indirect_post=s.indirect_post,
        )
        prepared.seconds += time.perf_counter() - t0
        prepared.light_volumes[key] = lv
    return lv
