"""IVROM rendering: preprocessing, the light, the Shear-Warp composite and the warp.

``render(scene, model)`` is the public entry point. The models (``--model``) are the records of
:mod:`ivrom.models` (:data:`MODELS`, in the registry's order): absorption, blinn-phong, direct,
indirect, ivrom, and the alternatives to IVROM's indirect term (:data:`INDIRECT_MODELS`). The
pipeline reads what each needs from its record, never its name.

Every model scales its emission by ``L_g = E p(θ)`` (docs/design.md §2), so radiances are physical
and comparable with Mitsuba's.

``render`` runs one pipeline for every engine: factorize the view, prepare the light (the
interleaved buffer or a light volume), set the view's terms, composite the slabs, warp. The
engine (:mod:`ivrom.engine`: ``fused`` or ``numpy``, ``ivrom.engine``) supplies the per-axis
volume, the light buffer, the light volume's sweep, the composite and the warp; the two give
the same image to float32 rounding.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, replace

import numpy as np

from ivrom import budget
from ivrom.classification import (
    STORAGE,
    as_float32,
    as_storage,
)
from ivrom.compositing import (
    BUFFER_EMISSION,
    LIGHT_FIELD_EMISSION,
    SlabModel,
    ViewTerms,
    resolve_threads,
)
from ivrom.engine import Engine, engine_for
from ivrom.errors import InputError
from ivrom.frames import VolumeGeometry
from ivrom.fused import pad_layout
from ivrom.models import INDIRECT_MODELS, MODELS, Model, get_model
from ivrom.phase import cos_scattering_angle, phase_value
from ivrom.preparation import Prepared, prepare, prepare_refined
from ivrom.refinement import block_mean
from ivrom.scene import Scene
from ivrom.shearwarp import ImagePlane, factorize, sample_positions, slice_axes
from ivrom.volume import declared_shape

__all__ = [
    "INDIRECT_MODELS",
    "MODELS",
    "FastPaths",
    "Prepared",
    "Rendering",
    "check_budget",
    "choose_light_mode",
    "prepare",
    "prepare_refined",
    "prepare_view",
    "render",
]


@dataclass(frozen=True)
class FastPaths:
    """Work the renderer skips because it cannot change the image; each can be turned off to
    measure what it buys (``ivrom bench``) and to check that it changes nothing
    (``tests/test_fastpaths.py``).

    Attributes
    ----------
    empty_space : bool
        Composite each slab only over its non-zero box, narrowed per row band to the first and
        last non-zero columns, and skip empty slabs (transparent-voxel skipping).
    zero_weight : bool
        No gradients or shading when ``w_direct = 0``, no indirect buffer when
        ``w_indirect = 0``.
    reuse_light_volume : bool
        Keep light volumes in :class:`Prepared` for the next view under the same light.
    """

    empty_space: bool = True
    zero_weight: bool = True
    reuse_light_volume: bool = True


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


def _render_refined(
    scene: Scene, model: str | Model, fast: FastPaths | None, progress
) -> Rendering:
    """``render`` at ``ivrom.refine = m > 1``: the refined volume on an ``m×`` finer pixel grid
    with the NumPy engine, each output pixel the mean of its ``m × m`` fine pixels."""
    m = scene.ivrom.refine
    prepared = prepare_refined(scene, m)
    # The fine grid fills the coarse box, so its bounding sphere (the default extent) is the same.
    camera = replace(
        scene.camera,
        width=scene.camera.width * m,
        height=scene.camera.height * m,
        extent=scene.view(prepared.geometry).extent,
    )
    ivrom = replace(scene.ivrom, refine=1, engine="numpy")
    volume = replace(scene.volume, shape=prepared.v.shape, spacing=prepared.spacing)
    fine = scene.replace(camera=camera, ivrom=ivrom, volume=volume)
    r = render(fine, model, prepared=prepared, progress=progress, fast=fast)
    return replace(
        r,
        image=block_mean(r.image, m),
        direct=block_mean(r.direct, m),
        indirect=block_mean(r.indirect, m),
    )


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


def check_budget(scene: Scene) -> budget.Estimate:
    """Refuse a render whose estimated memory or samples exceed the budget
    (:mod:`ivrom.budget`), from the declared volume shape, before anything is read or allocated.

    Raises
    ------
    InputError
    """
    c, iv = scene.camera, scene.ivrom
    return budget.check(
        budget.render_estimate(
            scene.name, declared_shape(scene), c.width * c.height, iv.refine, iv.sample_spacing
        )
    )


def render(
    scene: Scene,
    model: str | Model = "ivrom",
    *,
    prepared: Prepared | None = None,
    progress=None,
    fast: FastPaths | None = None,
    engine: Engine | None = None,
) -> Rendering:
    """Render one IVROM image of the scene.

    Parameters
    ----------
    scene : Scene
    model : str or Model
        One of :data:`MODELS`, or a :class:`~ivrom.models.Model` record (registered or not).
    prepared : Prepared, optional
        Reuse another render's layouts and light volumes (same volume and transfer).
    fast : FastPaths, optional
        Which exact shortcuts to take (default: all).
    engine : Engine, optional
        The engine behind the seam (default: :func:`~ivrom.engine.engine_for` the scene's
        ``ivrom.engine``); the bench passes its candidates here.

    Returns
    -------
    Rendering
    """
    spec = get_model(model)
    if prepared is None:
        check_budget(scene)
    if scene.ivrom.refine > 1:
        if prepared is not None:
            raise InputError("render: ivrom.refine > 1 prepares its own refined volume")
        return _render_refined(scene, model, fast, progress)
    fast = fast or FastPaths()
    prepared = prepared or prepare(scene)
    pre_before = prepared.seconds
    t0 = time.perf_counter()
    settings = scene.ivrom
    geometry = prepared.geometry
    view = scene.view(geometry)
    d_v = view.d_v
    engine = engine or engine_for(scene, model)
    needs = _needs(scene, spec, fast, geometry)
    lit, shaded, want_indirect, want_direct, light_mode = needs
    fac = factorize(geometry, d_v)
    vol = engine.volume(prepared, fac.axis, shaded)
    nk, nj, ni = vol.shape
    kappa, h = sample_positions(nk, settings.sample_spacing)
    light = light_plane = lv_layout = None
    from_behind = False
    if spec.light_field is not None:
        lv_layout = _light_field_layout(prepared, scene, engine, fac.axis, d_v, fast, spec)
    elif light_mode == "volume":
        lv_layout = _light_layout(prepared, scene, engine, fac.axis, fast, want_indirect)
    elif light_mode == "interleaved":
        light_plane, ds_l, from_behind = _light_plane(
            geometry, fac, scene, (nj, ni), kappa, h, engine.m
        )
        light = engine.light_buffer(
            light_plane,
            ds_l,
            scene.transfer.sigma_i_ratio,
            want_indirect,
            settings.indirect_post,
            refine=prepared.refine,
        )
    grad_factor = engine.grad_factor(prepared, vol) if shaded and want_direct else 0.0
    terms = _view_terms(scene, prepared, fac, fast, needs, lv_layout, d_v, grad_factor)
    m = engine.m
    plane = ImagePlane.covering((fac.shear[0] / m, fac.shear[1] / m), nj, ni, kappa)
    slab = _slab_model(scene, spec, fac, d_v, h, lit, light_mode, from_behind)
    if progress is None:
        progress = sys.stderr.isatty() and kappa.size * plane.size[0] * plane.size[1] > 4e7
    inter = engine.composite(
        prepared,
        vol,
        terms,
        kappa,
        plane,
        slab,
        light,
        light_plane,
        threads=resolve_threads(settings.threads),
        progress=progress,
    )
    return _finish(
        scene, spec.name, prepared, inter, plane, fac, view, engine, light_mode, t0, pre_before
    )


def _finish(scene, model, prepared, inter, plane, fac, view, engine, light_mode, t0, pre_before):
    """Warp the intermediate image and scale it by ``L_g = E p(θ)`` (docs/design.md §2)."""
    d_v, d_l = view.d_v, scene.light_direction
    img = engine.warp(inter[:6], plane, fac, prepared.geometry, view)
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


def _light_plane(geometry, fac, scene, size, kappa, h, m):
    """The interleaved light buffer's plane in the view's slice frame, the light's path length
    through one slab and whether it enters the slabs from the back."""
    d_l = scene.light_direction
    l_vox = fac.direction_in(geometry, d_l)
    shear_l = (float(l_vox[1] / l_vox[2]) / m, float(l_vox[0] / l_vox[2]) / m)
    plane = ImagePlane.covering(shear_l, size[0], size[1], kappa)
    ds_l = geometry.spacing_xyz[fac.axis] / abs(d_l[fac.axis]) * h
    return plane, ds_l, bool(l_vox[2] < 0)


def _indirect_weight_args(prepared: Prepared, w_indirect: float) -> tuple[float, float]:
    """``(v_lo, w_indirect / span)``: ``w_I = clip((v − v_lo) · scale, 0, 1)`` (§4 (2))."""
    lo, top = prepared.value_range()
    span = top - lo
    return lo, w_indirect / span if span > 0 else 0.0


def _slab_model(scene, spec: Model, fac, d_v, h, lit, light_mode, from_behind) -> SlabModel:
    """What one slab of this view emits and how it is lit (both engines)."""
    settings, d_l = scene.ivrom, scene.light_direction
    rho = abs(d_v[fac.axis]) / abs(d_l[fac.axis]) if light_mode == "interleaved" else 0.0
    if spec.emission is not None:
        indirect = spec.emission(scene, d_v)
    elif spec.light_field is not None:
        indirect = LIGHT_FIELD_EMISSION
    else:
        indirect = BUFFER_EMISSION
    return SlabModel(
        indirect=indirect,
        ds_v=fac.ds_world * h,
        rho=rho,
        shadow=settings.shadow if lit else "none",
        sigma_i_ratio=scene.transfer.sigma_i_ratio,
        from_behind=from_behind,
        early_termination=settings.early_termination,
        h=h,
    )


def _view_terms(scene, prepared, fac, fast, needs, light, d_v, grad_factor) -> ViewTerms:
    """The view's :class:`~ivrom.compositing.ViewTerms` for ``needs`` (:func:`_needs`);
    ``grad_factor`` turns the engine's gradient into ``|∇v| / max|∇v|`` (eq. 10's ``w_D``
    before ``w_direct``)."""
    settings = scene.ivrom
    lit, shaded, want_indirect, want_direct, _ = needs
    shading = None
    if shaded and want_direct:
        c = settings.w_direct * grad_factor
        shading = (c, -scene.light_direction, -d_v, settings.specular_exponent)
    return ViewTerms(
        flip=fac.flip,
        direct=want_direct,
        shading=shading,
        indirect=_indirect_weight_args(prepared, settings.w_indirect) if want_indirect else None,
        light=light,
        lit=lit,
        empty_space=fast.empty_space,
    )


def _needs(scene: Scene, spec: Model, fast: FastPaths, geometry: VolumeGeometry) -> tuple:
    """What a model needs for this scene: ``(lit, shaded, indirect, direct, light_mode)``."""
    settings = scene.ivrom
    shaded = spec.shaded and (settings.w_direct > 0 or not fast.zero_weight)
    want_indirect = spec.indirect_buffer and (settings.w_indirect > 0 or not fast.zero_weight)
    if spec.light_field is not None:
        # The field needs the albedo on the light plane: swept once, along the light's own
        # principal axis (the light pass of half-angle slicing), whatever the view.
        light_mode = "volume"
    elif spec.lit or want_indirect:
        light_mode = choose_light_mode(scene, geometry)
    else:
        light_mode = "none"
    return spec.lit, shaded, want_indirect, spec.direct, light_mode


def prepare_view(
    scene: Scene,
    model: str | Model = "ivrom",
    *,
    prepared: Prepared | None = None,
    fast: FastPaths | None = None,
) -> Prepared:
    """Do a view's per-volume work ahead of it: its principal axis' layout (with gradients if
    the model shades) and, when its light needs one, the light volume in that layout. What
    :func:`render` would otherwise do on the view's first frame; shared by later views."""
    fast = fast or FastPaths()
    prepared = prepared or prepare(scene)
    geometry = prepared.geometry
    spec = get_model(model)
    _, shaded, want_indirect, _, light_mode = _needs(scene, spec, fast, geometry)
    axis = factorize(geometry, scene.view_direction).axis
    engine = engine_for(scene, model)
    engine.volume(prepared, axis, shaded)
    if spec.light_field is not None:
        d_v = scene.view(geometry).d_v
        _light_field_layout(prepared, scene, engine, axis, d_v, fast, spec)
    elif light_mode == "volume":
        _light_layout(prepared, scene, engine, axis, fast, want_indirect)
    return prepared


def _light_volume(prepared: Prepared, scene: Scene, engine: Engine, indirect: bool, reuse: bool):
    """The light volume for this light and these settings, swept once and reused across views.

    The sweep stores the light at the voxel centres whatever ``ivrom.shadow`` says: the view
    applies the shadow reading when it reads the volume at each slab's faces."""
    key = _light_key(scene, engine, indirect)
    lv = prepared.light_volumes.get(key) if reuse else None
    if lv is None:
        with prepared.timed():
            lv = engine.light_volume(prepared, scene, indirect)
        if reuse:
            prepared.light_volumes[key] = lv
    return lv


def _light_key(scene: Scene, engine: Engine, indirect: bool) -> tuple:
    """What a light volume depends on: the light and the settings of its sweep."""
    s = scene.ivrom
    return (
        tuple(np.round(scene.light_direction, 12)),
        scene.transfer.sigma_i_ratio,
        s.sample_spacing,
        s.indirect_post,
        indirect,
        s.storage,
        engine.name,
    )


def _light_layout(
    prepared: Prepared, scene: Scene, engine: Engine, axis: int, fast: FastPaths, indirect: bool
) -> dict:
    """The light volume's channels laid out like the view's
    :class:`~ivrom.classification.AxisLayout` (padded, edge
    values repeated into the pad, block means at ``1/m`` resolution).

    Once laid out, the sweep's own arrays are dropped (they are as large as the layout): a view
    along another axis sweeps the light again, which costs about one frame."""
    s = scene.ivrom
    m = engine.m
    lkey = _light_key(scene, engine, indirect)
    key = ("layout", lkey, axis, m)
    hit = prepared.light_volumes.get(key) if fast.reuse_light_volume else None
    if hit is not None:
        return hit
    lv = _light_volume(prepared, scene, engine, indirect, fast.reuse_light_volume)
    world_axes = slice_axes(axis)
    dtype = STORAGE[s.storage]
    perm = tuple(2 - w for w in world_axes)
    out = {}
    with prepared.timed():
        if lv.depth is not None:
            a = np.transpose(lv.depth, perm)
            if m != 1:
                a = _block_mean(a, m)
            out["depth"] = _depth_layout(a, dtype)
        if lv.indirect is not None:
            a = np.transpose(lv.indirect, perm)
            if m != 1:
                a = _block_mean(a, m)
            if a.dtype != dtype:
                a = as_storage(np.ascontiguousarray(a, dtype=np.float32), dtype, dim=True)
            out["indirect"] = pad_layout(a)
    if fast.reuse_light_volume:
        prepared.light_volumes[key] = out
        prepared.light_volumes.pop(lkey, None)
    return out


def _light_field_layout(
    prepared: Prepared,
    scene: Scene,
    engine: Engine,
    axis: int,
    d_v: np.ndarray,
    fast: FastPaths,
    spec: Model,
) -> dict:
    """A light-field model's field for the view ``d_v`` (:attr:`ivrom.models.Model.light_field`,
    through :meth:`ivrom.engine.Engine.light_field`) laid out like the view's layout:
    ``{"light_rgb": (nk, 3, nj + 2, ni + 2)}``, edge values repeated into the pad; computed once
    per light and settings (and view, where the model's field depends on it) and reused."""
    s = scene.ivrom
    m = engine.m
    lkey = (
        spec.name,
        tuple(np.round(scene.light_direction, 12)),
        tuple(np.round(d_v, 12)) if spec.view_dependent else None,
        *spec.values(s).values(),
        # What else a field may read beyond the prepared volume and its own settings.
        scene.phase.type,
        scene.phase.g,
        scene.transfer.sigma_i_ratio,
        s.sample_spacing,
        s.storage,
    )
    key = ("layout", lkey, axis, m)
    hit = prepared.light_volumes.get(key) if fast.reuse_light_volume else None
    if hit is not None:
        return hit
    with prepared.timed():
        j = engine.light_field(prepared, scene, spec, d_v)
        out = {"light_rgb": _field_channels(j, axis, m, STORAGE[s.storage])}
    if fast.reuse_light_volume:
        prepared.light_volumes[key] = out
    return out


def _field_channels(j: np.ndarray, axis: int, m: int, dtype) -> np.ndarray:
    """A light field ``J[z, y, x, c]`` laid out for views along ``axis``:
    ``(nk, 3, nj + 2, ni + 2)``, block means at ``1/m`` resolution, in ``dtype``."""
    perm = tuple(2 - w for w in slice_axes(axis))
    a = np.transpose(j, (*perm, 3))
    channels = []
    for c in range(3):
        ac = np.ascontiguousarray(a[..., c])
        if m != 1:
            ac = _block_mean(ac, m)
        if ac.dtype != dtype:
            ac = as_storage(np.ascontiguousarray(ac, dtype=np.float32), dtype, dim=True)
        channels.append(pad_layout(ac))
    return np.stack(channels, axis=1)


def _depth_layout(t: np.ndarray, dtype) -> np.ndarray:
    """The light volume's optical depth to the light ``[k, j, i]``, padded by one voxel on every
    side of ``j`` and ``i`` by linear extrapolation.

    The view reads the depth at the front and the back of each slab
    (:meth:`ivrom.engine.LayoutSource.light_depth`, the fused engine's ``_depth_row``), which
    lie between voxel centres and, at the box's faces, beyond the outermost ones: the optical
    depth is linear in a homogeneous region, so interpolating and extrapolating it linearly is
    exact there, where interpolating ``T`` itself is not (docs/design.md §3).
    """
    nk, nj, ni = t.shape
    out = np.empty((nk, nj + 2, ni + 2), dtype=dtype)
    if t.dtype == dtype:
        # The interior is the sweep's values as they are: copied in their storage type (a
        # float16 → float32 → float16 round trip would give the same bits at 3× the cost).
        out[:, 1:-1, 1:-1] = t
    else:
        for k in range(nk):
            out[k, 1:-1, 1:-1] = as_storage(as_float32(np.asarray(t[k])), dtype, dim=True)
    top, bottom, left, right = _extrapolated_pads(t)
    store = (lambda x: x) if dtype == np.float32 else (lambda x: as_storage(x, dtype, dim=True))
    out[:, 0, 1:-1], out[:, -1, 1:-1] = store(top), store(bottom)
    out[:, :, 0], out[:, :, -1] = store(left), store(right)
    return out


def _extrapolated_pads(t: np.ndarray) -> tuple[np.ndarray, ...]:
    """The one-voxel pad of every slice ``t[k]`` (float32): linear extrapolation of the two
    outermost rows, then of the two outermost columns with those rows (the edge value where
    there is only one). Returns the top and bottom rows ``(nk, ni)`` and the left and right
    columns, corners included, ``(nk, nj + 2)``."""

    def f32(a: np.ndarray) -> np.ndarray:
        return as_float32(np.ascontiguousarray(a), signed=False)

    def beyond(first: np.ndarray, second: np.ndarray | None) -> np.ndarray:
        return first if second is None else 2 * first - second

    nj, ni = t.shape[1:]
    top = beyond(f32(t[:, 0]), f32(t[:, 1]) if nj > 1 else None)
    bottom = beyond(f32(t[:, -1]), f32(t[:, -2]) if nj > 1 else None)

    def column(i: int) -> np.ndarray:
        return np.concatenate([top[:, i : i + 1], f32(t[:, :, i]), bottom[:, i : i + 1]], axis=1)

    left = beyond(column(0), column(1) if ni > 1 else None)
    right = beyond(column(ni - 1), column(ni - 2) if ni > 1 else None)
    return top, bottom, left, right


def _block_mean(a: np.ndarray, m: int) -> np.ndarray:
    nk, nj, ni = a.shape
    cj, ci = -(-nj // m), -(-ni // m)
    out = np.zeros((nk, cj, ci), dtype=np.float32)
    cnt = np.zeros((cj, ci), dtype=np.float32)
    a = as_float32(np.asarray(a), signed=False) if a.dtype == np.float16 else a
    for dj in range(m):
        for di in range(m):
            part = a[:, dj::m, di::m]
            out[:, : part.shape[1], : part.shape[2]] += part
            cnt[: part.shape[1], : part.shape[2]] += 1.0
    return out / cnt
