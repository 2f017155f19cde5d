"""IVROM rendering: preprocessing, the light, the Shear-Warp composite and the warp.

``render(scene, model)`` is the public entry point. Models (``--model``):

- ``absorption``: absorption + emission, unshaded and unshadowed (eq. 1 with ``R = a L_g``);
- ``blinn-phong``: the paper's baseline, eq. (3): emission shaded by the gradient, no shadows;
- ``direct``: eqs. (8)–(11), (16)–(18): shadows through the light buffer and gradient-weighted
  direct scattering;
- ``indirect``: eqs. (12)–(15), (19)–(20): the blurred indirect buffer alone;
- ``ivrom``: direct + indirect.

Every model scales its emission by ``L_g = E p(θ)`` (docs/design.md §2), so radiances are physical
and comparable with Mitsuba's.

Two engines composite the slabs (``ivrom.engine``): ``fused`` (:mod:`ivrom.fused`, compiled
loops that classify from the scalar values as they go) and ``numpy`` (:mod:`ivrom.compositing`
over the classified layouts of :mod:`ivrom.classification`); they give the same image to
float32 rounding. Everything around them (factorization, light modes, warp) is shared.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ivrom.classification import (
    STORAGE,
    AxisLayout,
    Classified,
    TransferTable,
    add_gradients,
    as_float32,
    as_storage,
    build_layout,
    classify,
    coarsen_layout,
    slice_shading,
    transfer_table,
)
from ivrom.compositing import SlabModel, ViewTerms, composite, resolve_threads
from ivrom.errors import InputError
from ivrom.frames import VolumeGeometry
from ivrom.fused import (
    AxisVolume,
    _Buffers,
    axis_volume,
    composite_fused,
    gradient_peak,
    light_volume_fused,
    pad_layout,
)
from ivrom.light import (
    LightPropagator,
    LightVolume,
    _bracket,
    _union,
    bracket_linear,
    depth_window,
    light_volume,
)
from ivrom.phase import cos_scattering_angle, phase_value
from ivrom.presets import resolve_transfer
from ivrom.refinement import block_mean, refine_field
from ivrom.scene import Scene, Transfer
from ivrom.shearwarp import ImagePlane, factorize, sample_positions, warp
from ivrom.volume import load_volume, volume_spacing

__all__ = [
    "MODELS",
    "FastPaths",
    "Prepared",
    "Rendering",
    "choose_light_mode",
    "prepare",
    "prepare_refined",
    "prepare_view",
    "render",
]

MODELS = ("absorption", "blinn-phong", "direct", "indirect", "ivrom")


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


@dataclass
class Prepared:
    """Per-volume work shared by every view: classified layouts per principal axis and light
    volumes.

    Attributes
    ----------
    v : ndarray, shape (nz, ny, nx)
        Scalar values.
    transfer : Transfer
        The classification they were prepared for.
    layouts : dict
        :class:`~ivrom.classification.AxisLayout` by ``(axis, storage, m)``: σ_t, albedo and
        (on first use) gradients, laid out for views along that principal axis.
    light_volumes : dict
        Light volumes by light direction and settings: they do not depend on the view.
    volumes : dict
        :class:`~ivrom.fused.AxisVolume` by axis: the fused engine's per-axis layout.
    seconds : float
        Wall time spent preparing so far.
    classified : Classified, optional
        σ_t and albedo per voxel, given instead of the transfer function (a refined level).
    """

    v: np.ndarray
    transfer: Transfer
    geometry: VolumeGeometry
    spacing: tuple[float, float, float]
    classified: Classified | None = None
    layouts: dict = field(default_factory=dict)
    light_volumes: dict = field(default_factory=dict)
    volumes: dict = field(default_factory=dict)
    seconds: float = 0.0
    _v_range: tuple[float, float] | None = None
    _table: TransferTable | None = None
    _grad_peak: float | None = None

    @property
    def table(self) -> TransferTable:
        """The transfer function as per-bin linear pieces (built once)."""
        if self._table is None:
            self._table = transfer_table(self.transfer)
        return self._table

    def axis_volume(self, axis: int, *, gradients: bool = False) -> AxisVolume:
        """The fused engine's layout for views along world ``axis`` (built once); with
        ``gradients``, also the volume's ``max |∇v|`` that scales ``w_D``."""
        t0 = time.perf_counter()
        out = self.volumes.get(axis)
        if out is None:
            out = self.volumes[axis] = axis_volume(self.v, self.table, self.spacing, axis)
        if gradients and self._grad_peak is None:
            self._grad_peak = gradient_peak(self.v, self.spacing)
        self.seconds += time.perf_counter() - t0
        return out

    @property
    def grad_peak(self) -> float:
        """``max |∇v|`` (value units per world unit)."""
        if self._grad_peak is None:
            self._grad_peak = gradient_peak(self.v, self.spacing)
        return self._grad_peak

    def layout(
        self,
        axis: int,
        storage: str = "float32",
        m: int = 1,
        *,
        gradients: bool = False,
        threads: int = 0,
    ) -> AxisLayout:
        """The layout for views along world ``axis`` (built once, gradients on demand)."""
        t0 = time.perf_counter()
        workers = resolve_threads(threads)
        base = self.layouts.get((axis, storage, 1))
        if base is None:
            base = build_layout(
                self.v, self.transfer, self.spacing, axis, storage, workers, self.classified
            )
            self.layouts[(axis, storage, 1)] = base
        if gradients and base.grad is None:
            add_gradients(base, workers)
        out = base
        if m != 1:
            out = self.layouts.get((axis, storage, m))
            if out is None or (gradients and out.grad is None):
                out = coarsen_layout(base, m)
                self.layouts[(axis, storage, m)] = out
        self.seconds += time.perf_counter() - t0
        return out

    def value_range(self) -> tuple[float, float]:
        """``(min(v, 0), max v)``: the span that scales ``w_I`` (:func:`indirect_weight`)."""
        if self._v_range is None:
            self._v_range = (min(float(self.v.min()), 0.0), float(self.v.max()))
        return self._v_range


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
    """The scene's volume, ready for views (cached by volume and transfer function).

    Li et al. 2008, §4 (1)–(2): the transfer function becomes per-voxel tables before any view.
    Layouts are classified per principal axis on first use (:meth:`Prepared.layout`), so a
    volume seen along one axis is classified once, in the layout its slices are read in.
    """
    t0 = time.perf_counter()
    v = load_volume(scene)
    spacing = volume_spacing(scene)
    transfer = resolve_transfer(scene, v)
    key = (id(v), transfer, spacing)
    hit = _PREPARED.get(key)
    if hit is not None and hit.v is v:
        return hit
    geometry = scene.geometry(v.shape)
    prepared = Prepared(v=v, transfer=transfer, geometry=geometry, spacing=spacing)
    prepared.seconds = time.perf_counter() - t0
    if len(_PREPARED) > 4:
        _PREPARED.clear()
    _PREPARED[key] = prepared
    return prepared


def prepare_refined(scene: Scene, m: int) -> Prepared:
    """:func:`prepare` at refinement level ``m`` (:mod:`ivrom.refinement`): the voxels ``m×``
    finer per axis, σ_t and albedo interpolated from the classified coarse voxels (cached)."""
    coarse = prepare(scene)
    key = ("refined", id(coarse.v), coarse.transfer, coarse.spacing, m)
    hit = _PREPARED.get(key)
    if hit is not None:
        return hit
    t0 = time.perf_counter()
    cls = classify(coarse.v, coarse.transfer)
    fine = Classified(
        sigma_t=refine_field(cls.sigma_t, m),
        albedo=refine_field(cls.albedo, m),
        sigma_i=np.empty(0, np.float32),
    )
    v = refine_field(coarse.v, m)
    spacing = tuple(s / m for s in coarse.spacing)
    geometry = VolumeGeometry(shape_zyx=v.shape, spacing_zyx=spacing)
    prepared = Prepared(
        v=v, transfer=coarse.transfer, geometry=geometry, spacing=spacing, classified=fine
    )
    prepared.seconds = coarse.seconds + time.perf_counter() - t0
    _PREPARED[key] = prepared
    return prepared


def _render_refined(scene: Scene, model: str, fast: FastPaths | None, progress) -> Rendering:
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


def render(
    scene: Scene,
    model: str = "ivrom",
    *,
    prepared: Prepared | None = None,
    progress=None,
    fast: FastPaths | None = None,
) -> Rendering:
    """Render one IVROM image of the scene.

    Parameters
    ----------
    scene : Scene
    model : str
        One of :data:`MODELS`.
    prepared : Prepared, optional
        Reuse another render's layouts and light volumes (same volume and transfer).
    fast : FastPaths, optional
        Which exact shortcuts to take (default: all).

    Returns
    -------
    Rendering
    """
    if model not in MODELS:
        raise InputError(f"unknown model {model!r} (choose from {', '.join(MODELS)})")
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
    d_v, d_l = view.d_v, scene.light_direction

    lit, shaded, want_indirect, want_direct, light_mode = _needs(scene, model, fast, geometry)
    fac = factorize(geometry, d_v)
    m = round(1.0 / settings.intermediate_scale)
    if _fused(scene):
        inter, plane = _render_fused(
            scene,
            prepared,
            fac,
            fast,
            progress,
            lit,
            shaded,
            want_indirect,
            want_direct,
            light_mode,
        )
        return _finish(
            scene, model, prepared, inter, plane, fac, view, 1, light_mode, t0, pre_before
        )
    layout = prepared.layout(
        fac.axis, settings.storage, m, gradients=shaded, threads=settings.threads
    )
    nk, nj, ni = layout.shape
    kappa, h = sample_positions(nk, settings.sample_spacing)

    light = light_plane = lv_layout = None
    from_behind = False
    if light_mode == "volume":
        lv_layout = _light_layout(prepared, scene, fac.axis, m, fast, lit, want_indirect)
    elif light_mode == "interleaved":
        light_plane, ds_l, from_behind = _light_plane(geometry, fac, d_l, (nj, ni), kappa, h, m)
        light = LightPropagator(
            light_plane,
            ds_l,
            scene.transfer.sigma_i_ratio,
            indirect=want_indirect,
            indirect_post=settings.indirect_post,
        )

    peak = layout.grad_peak
    terms = _view_terms(
        scene,
        prepared,
        fac,
        fast,
        lit,
        shaded,
        want_indirect,
        want_direct,
        lv_layout,
        d_v,
        layout.grad_scale / peak if peak > 0 else 0.0,
    )
    source = _Source(layout, terms)
    plane = ImagePlane.covering((fac.shear[0] / m, fac.shear[1] / m), nj, ni, kappa)
    slab = _slab_model(scene, fac, d_v, h, lit, light_mode, from_behind)
    inter = composite(
        source,
        kappa,
        plane,
        slab,
        light,
        light_plane,
        threads=resolve_threads(settings.threads),
        direct=want_direct,
        progress=progress,
    )
    return _finish(scene, model, prepared, inter, plane, fac, view, m, light_mode, t0, pre_before)


def _finish(scene, model, prepared, inter, plane, fac, view, m, light_mode, t0, pre_before):
    """Warp the intermediate image and scale it by ``L_g = E p(θ)`` (docs/design.md §2)."""
    d_v, d_l = view.d_v, scene.light_direction
    img = warp(inter[:6], plane, fac, prepared.geometry, view, scale=m)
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


def _light_plane(geometry, fac, d_l, size, kappa, h, m):
    """The interleaved light buffer's plane in the view's slice frame, the light's path length
    through one slab and whether it enters the slabs from the back."""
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


def _slab_model(scene, fac, d_v, h, lit, light_mode, from_behind) -> SlabModel:
    """What one slab of this view emits and how it is lit (both engines)."""
    settings, d_l = scene.ivrom, scene.light_direction
    rho = abs(d_v[fac.axis]) / abs(d_l[fac.axis]) if light_mode == "interleaved" else 0.0
    return SlabModel(
        ds_v=fac.ds_world * h,
        rho=rho,
        shadow=settings.shadow if lit else "none",
        sigma_i_ratio=scene.transfer.sigma_i_ratio,
        from_behind=from_behind,
        early_termination=settings.early_termination,
        h=h,
    )


def _view_terms(
    scene, prepared, fac, fast, lit, shaded, want_indirect, want_direct, light, d_v, grad_factor
) -> ViewTerms:
    """The view's :class:`~ivrom.compositing.ViewTerms`; ``grad_factor`` turns the engine's
    gradient into ``|∇v| / max|∇v|`` (eq. 10's ``w_D`` before ``w_direct``)."""
    settings = scene.ivrom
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


def _fused(scene: Scene) -> bool:
    """Whether the fused engine renders this scene (it composites at full resolution only)."""
    return scene.ivrom.engine == "fused" and scene.ivrom.intermediate_scale == 1.0


def _render_fused(
    scene, prepared, fac, fast, progress, lit, shaded, want_indirect, want_direct, light_mode
):
    """The fused engine's intermediate image (:func:`ivrom.fused.composite_fused`)."""
    settings = scene.ivrom
    geometry = prepared.geometry
    d_v, d_l = scene.view_direction, scene.light_direction
    vol = prepared.axis_volume(fac.axis, gradients=shaded)
    nk, nj, ni = vol.shape
    kappa, h = sample_positions(nk, settings.sample_spacing)
    buffers = light_plane = lv_layout = None
    from_behind = False
    if light_mode == "volume":
        lv_layout = _light_layout(prepared, scene, fac.axis, 1, fast, lit, want_indirect)
    elif light_mode == "interleaved":
        light_plane, ds_l, from_behind = _light_plane(geometry, fac, d_l, (nj, ni), kappa, h, 1)
        buffers = _Buffers(
            light_plane, ds_l, scene.transfer.sigma_i_ratio, want_indirect, settings.indirect_post
        )
    peak = prepared.grad_peak if shaded and want_direct else 0.0
    slabs = _view_terms(
        scene,
        prepared,
        fac,
        fast,
        lit,
        shaded,
        want_indirect,
        want_direct,
        lv_layout,
        d_v,
        1.0 / peak if peak > 0 else 0.0,
    )
    plane = ImagePlane.covering(fac.shear, nj, ni, kappa)
    slab = _slab_model(scene, fac, d_v, h, lit, light_mode, from_behind)
    if progress is None:
        progress = sys.stderr.isatty() and kappa.size * plane.size[0] * plane.size[1] > 4e7
    inter = composite_fused(
        vol,
        prepared.table,
        slabs,
        kappa,
        plane,
        slab,
        buffers,
        light_plane,
        threads=resolve_threads(settings.threads),
        progress=progress,
    )
    return inter, plane


def _needs(scene: Scene, model: str, fast: FastPaths, geometry: VolumeGeometry) -> tuple:
    """What a model needs for this scene: ``(lit, shaded, indirect, direct, light_mode)``."""
    settings = scene.ivrom
    lit = model in ("direct", "ivrom")
    shaded = model in ("blinn-phong", "direct", "ivrom") and (
        settings.w_direct > 0 or not fast.zero_weight
    )
    want_indirect = model in ("indirect", "ivrom") and (
        settings.w_indirect > 0 or not fast.zero_weight
    )
    light_mode = choose_light_mode(scene, geometry) if lit or want_indirect else "none"
    return lit, shaded, want_indirect, model != "indirect", light_mode


def prepare_view(
    scene: Scene,
    model: str = "ivrom",
    *,
    prepared: Prepared | None = None,
    fast: FastPaths | None = None,
) -> Prepared:
    """Do a view's per-volume work ahead of it: its principal axis' layout (with gradients if
    the model shades) and, when its light needs one, the light volume in that layout. What
    :func:`render` would otherwise do on the view's first frame; shared by later views."""
    fast = fast or FastPaths()
    prepared = prepared or prepare(scene)
    settings = scene.ivrom
    geometry = prepared.geometry
    lit, shaded, want_indirect, _, light_mode = _needs(scene, model, fast, geometry)
    axis = factorize(geometry, scene.view_direction).axis
    m = round(1.0 / settings.intermediate_scale)
    if _fused(scene):
        prepared.axis_volume(axis, gradients=shaded)
    else:
        prepared.layout(axis, settings.storage, m, gradients=shaded, threads=settings.threads)
    if light_mode == "volume":
        _light_layout(prepared, scene, axis, m, fast, lit, want_indirect)
    return prepared


class _Source:
    """The view's slabs, read from an :class:`AxisLayout` (see
    :class:`ivrom.compositing.SliceSource`): per-voxel colours are made on each window just
    before it is resampled, so view-dependent shading costs only the pixels composited."""

    def __init__(
        self,
        layout: AxisLayout,
        terms: ViewTerms,
    ):
        self.L = layout
        self.terms = terms
        nk, nj, ni = layout.shape
        self.nk = nk
        self._full = np.array([0, nj - 1, 0, ni - 1])

    def _index(self, k: int) -> int:
        return self.L.shape[0] - 1 - k if self.terms.flip else k

    def slab(self, kappa: float):
        k0, k1, w = _bracket(kappa, self.nk)
        a0, a1 = self._index(k0), self._index(k1)
        if not self.terms.empty_space:
            return a0, a1, w, self._full, None
        bounds = self.L.bounds
        box = _union(bounds[a0], bounds[a1]) if w > 0 else bounds[a0]
        if box[0] < 0:
            return None
        rc = self.L.row_cols[a0]
        if w > 0:
            rc1 = self.L.row_cols[a1]
            lo = np.where(rc[:, 0] < 0, rc1[:, 0], rc[:, 0])
            lo = np.where(rc1[:, 0] < 0, lo, np.minimum(lo, rc1[:, 0]))
            hi = np.maximum(rc[:, 1], rc1[:, 1])
            rc = np.stack([lo, hi], axis=1)
        return a0, a1, w, box, rc

    def sigma(self, k: int, rows: slice, cols: slice) -> np.ndarray:
        return as_float32(self.L.sigma[k, rows, cols], signed=False)

    def channels(self, k: int, rows: slice, cols: slice) -> dict[str, np.ndarray]:
        L = self.L
        out = {
            "sigma": as_float32(L.sigma[k, rows, cols], signed=False),
            "albedo": as_float32(L.albedo[k, :, rows, cols], signed=False),
        }
        if self.terms.direct and self.terms.shading is not None:
            c, to_light, to_viewer, n = self.terms.shading
            out["shade"] = slice_shading(L.grad[k, :, rows, cols], c, to_light, to_viewer, n)
        if self.terms.indirect is not None:
            lo, scale = self.terms.indirect
            w = np.subtract(_clamped(L.v[k], rows, cols), np.float32(lo), dtype=np.float32)
            w *= np.float32(scale)
            np.clip(w, 0.0, 1.0, out=w)
            out["w_i"] = w
        if self.terms.light is not None:
            if self.terms.indirect is not None:
                li = self.terms.light["indirect"][k, rows, cols]
                out["light_indirect"] = as_float32(li, signed=False)
        return out

    def has_light_depth(self) -> bool:
        return self.terms.light is not None and self.terms.lit and "depth" in self.terms.light

    def light_depth(self, kappa: float, c: tuple[float, float], win) -> np.ndarray:
        k0, k1, w = bracket_linear(kappa, self.nk)
        slices = (self._index(k0), self._index(k1))
        return depth_window(self.terms.light["depth"], slices, w, c, win)


def _clamped(a: np.ndarray, rows: slice, cols: slice) -> np.ndarray:
    """Window of an unpadded (nj, ni) slice in padded coordinates, edge voxels repeated into
    the pad (as the layout's colours are)."""
    nj, ni = a.shape
    if rows.start >= 1 and rows.stop <= nj + 1 and cols.start >= 1 and cols.stop <= ni + 1:
        return a[rows.start - 1 : rows.stop - 1, cols.start - 1 : cols.stop - 1]
    r = np.clip(np.arange(rows.start - 1, rows.stop - 1), 0, nj - 1)
    c = np.clip(np.arange(cols.start - 1, cols.stop - 1), 0, ni - 1)
    return a[np.ix_(r, c)]


def _light_volume(
    prepared: Prepared, scene: Scene, *, lit: bool, indirect: bool, reuse: bool
) -> LightVolume:
    """The light volume for this light and these settings, swept once and reused across views."""
    s = scene.ivrom
    key = _light_key(scene, indirect)
    # The sweep stores the light at the voxel centres whatever ivrom.shadow says: the view
    # applies the shadow reading when it reads the volume at each slab's faces.
    lv = prepared.light_volumes.get(key) if reuse else None
    if lv is None and _fused(scene):
        fac_l = factorize(prepared.geometry, scene.light_direction)
        vol = prepared.axis_volume(fac_l.axis)
        t0 = time.perf_counter()
        lv = light_volume_fused(
            vol,
            prepared.table,
            prepared.geometry,
            scene.light_direction,
            sigma_i_ratio=scene.transfer.sigma_i_ratio,
            sample_spacing=s.sample_spacing,
            shadow="exact",
            indirect=indirect,
            indirect_post=s.indirect_post,
            dtype=STORAGE[s.storage],
            threads=resolve_threads(s.threads),
        )
        prepared.seconds += time.perf_counter() - t0
        if reuse:
            prepared.light_volumes[key] = lv
    if lv is None:
        fac_l = factorize(prepared.geometry, scene.light_direction)
        layout = prepared.layout(fac_l.axis, s.storage)
        t0 = time.perf_counter()
        lv = light_volume(
            None,
            prepared.geometry,
            scene.light_direction,
            sigma_i_ratio=scene.transfer.sigma_i_ratio,
            sample_spacing=s.sample_spacing,
            shadow="exact",
            indirect=indirect,
            indirect_post=s.indirect_post,
            layout=layout,
            dtype=STORAGE[s.storage],
        )
        prepared.seconds += time.perf_counter() - t0
        if reuse:
            prepared.light_volumes[key] = lv
    return lv


def _light_key(scene: Scene, indirect: bool) -> tuple:
    """What a light volume depends on: the light and the settings of its sweep."""
    s = scene.ivrom
    return (
        tuple(np.round(scene.light_direction, 12)),
        scene.transfer.sigma_i_ratio,
        s.sample_spacing,
        s.indirect_post,
        indirect,
        s.storage,
        _fused(scene),
    )


def _light_layout(
    prepared: Prepared, scene: Scene, axis: int, m: int, fast: FastPaths, lit: bool, indirect
) -> dict:
    """The light volume's channels laid out like the view's :class:`AxisLayout` (padded, edge
    values repeated into the pad, block means at ``1/m`` resolution).

    Once laid out, the sweep's own arrays are dropped (they are as large as the layout): a view
    along another axis sweeps the light again, which costs about one frame."""
    s = scene.ivrom
    lkey = _light_key(scene, indirect)
    key = ("layout", lkey, axis, m)
    hit = prepared.light_volumes.get(key) if fast.reuse_light_volume else None
    if hit is not None:
        return hit
    lv = _light_volume(prepared, scene, lit=lit, indirect=indirect, reuse=fast.reuse_light_volume)
    t0 = time.perf_counter()
    world_axes = (axis, *[w for w in (2, 1, 0) if w != axis])
    dtype = STORAGE[s.storage]
    perm = tuple(2 - w for w in world_axes)
    out = {}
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
    prepared.seconds += time.perf_counter() - t0
    if fast.reuse_light_volume:
        prepared.light_volumes[key] = out
        prepared.light_volumes.pop(lkey, None)
    return out


def _depth_layout(t: np.ndarray, dtype) -> np.ndarray:
    """The light volume's optical depth to the light ``[k, j, i]``, padded by one voxel on every
    side of ``j`` and ``i`` by linear extrapolation.

    The view reads the depth at the front and the back of each slab (:func:`light_depth`), which
    lie between voxel centres and, at the box's faces, beyond the outermost ones: the optical
    depth is linear in a homogeneous region, so interpolating and extrapolating it linearly is
    exact there, where interpolating ``T`` itself is not (docs/design.md §3).
    """
    nk, nj, ni = t.shape
    out = np.empty((nk, nj + 2, ni + 2), dtype=dtype)
    for k in range(nk):
        d = np.empty((nj + 2, ni + 2), dtype=np.float32)
        d[1:-1, 1:-1] = as_float32(np.asarray(t[k]), signed=False)
        _extrapolate_pads(d)
        out[k] = d if dtype == np.float32 else as_storage(d, dtype, dim=True)
    return out


def _extrapolate_pads(d: np.ndarray) -> None:
    """Fill the one-voxel pad of a ``(nj + 2, ni + 2)`` slice by linear extrapolation of its
    two outermost rows and columns (the edge value where there is only one)."""
    if d.shape[0] > 3:
        d[0, 1:-1] = 2 * d[1, 1:-1] - d[2, 1:-1]
        d[-1, 1:-1] = 2 * d[-2, 1:-1] - d[-3, 1:-1]
    else:
        d[0, 1:-1], d[-1, 1:-1] = d[1, 1:-1], d[-2, 1:-1]
    if d.shape[1] > 3:
        d[:, 0] = 2 * d[:, 1] - d[:, 2]
        d[:, -1] = 2 * d[:, -2] - d[:, -3]
    else:
        d[:, 0], d[:, -1] = d[:, 1], d[:, -2]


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
