"""The engine seam: what :func:`ivrom.render.render` asks of an engine, and the two engines.

``render`` runs one pipeline for every view (factorize → light → terms → composite → warp);
the engine supplies only the per-axis volume it composites from (and its gradient's scale), the
light buffer, the light volume's sweep, a light-field model's field (:meth:`Engine.light_field`),
the composite itself and the warp:

- :class:`NumpyEngine` (``ivrom.engine = "numpy"``): whole-window array passes
  (:mod:`ivrom.compositing`) over classified layouts (:mod:`ivrom.classification`), light in
  :mod:`ivrom.light`; the readable engine, and the only one that composites at a reduced
  intermediate resolution (``ivrom.intermediate_scale < 1``) or from a refined volume;
- :class:`FusedEngine` (``"fused"``, the default): compiled loops (:mod:`ivrom.fused`), one
  call per frame, that read the volume classified once per principal axis (its seen voxels
  run-length encoded, normals as codes shaded from a per-view table; ``ivrom.normals =
  "quantized"``) or classify the scalar values as they go (``"exact"``).

Both give the same image to float32 rounding with exact normals (``tests/test_fused.py``); the
quantized normals stay within relMSE 1e-4 of it (``tests/test_classified.py``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np

from ivrom.classification import (
    STORAGE,
    AxisLayout,
    as_float32,
    indirect_weight,
    slice_shading,
)
from ivrom.compositing import SlabModel, ViewTerms, composite, resolve_threads
from ivrom.fused import LightBuffers, composite_fused, light_volume_fused, warp_fused
from ivrom.fused.classified import ClassifiedVolume
from ivrom.fused.slab import GRADIENT_SCALE
from ivrom.light import LightPropagator, LightVolume, depth_window, light_volume
from ivrom.models import REGISTRY, Model, get_model
from ivrom.shearwarp import ImagePlane, bracket_linear, factorize, slab_walk, warp

if TYPE_CHECKING:
    from ivrom.preparation import Prepared
    from ivrom.scene import Scene

__all__ = ["NUMPY_ONLY_MODELS", "Engine", "FusedEngine", "NumpyEngine", "engine_for"]


class Engine(Protocol):
    """What the renderer needs of an engine.

    Attributes
    ----------
    name : str
        ``numpy`` or ``fused``.
    m : int
        Voxels per intermediate-image pixel along each slice axis (1: full resolution).
    """

    name: str
    m: int

    def volume(self, prepared: Prepared, axis: int, shaded: bool):
        """The per-axis volume the slabs are read from (its ``shape`` is ``(nk, nj, ni)``),
        with what shading needs when ``shaded``."""

    def grad_factor(self, prepared: Prepared, vol) -> float:
        """The factor turning the engine's gradient into ``|∇v| / max|∇v|``."""

    def light_buffer(
        self, plane: ImagePlane, ds_l: float, ratio: float, indirect: bool, post, refine: int = 1
    ):
        """The interleaved light buffer on ``plane``; ``refine`` is the level of the voxels
        (:attr:`ivrom.preparation.Prepared.refine`), which sets eq. (20)'s world reach."""

    def light_volume(self, prepared: Prepared, scene: Scene, indirect: bool) -> LightVolume:
        """The light volume for the scene's light (swept with ``shadow = "exact"``)."""

    def light_field(
        self, prepared: Prepared, scene: Scene, model: Model, d_v: np.ndarray
    ) -> np.ndarray:
        """A light-field model's field ``J`` for the view ``d_v``
        (:attr:`ivrom.models.Model.light_field`), ``(nz, ny, nx, 3)`` per unit ``L_g`` on the
        prepared volume's grid."""

    def composite(
        self,
        prepared: Prepared,
        vol,
        terms: ViewTerms,
        kappa: np.ndarray,
        plane: ImagePlane,
        slab: SlabModel,
        light=None,
        light_plane: ImagePlane | None = None,
        *,
        threads: int = 1,
        progress: bool = False,
    ) -> np.ndarray:
        """The intermediate image ``(7, Hi, Wi)`` float32: direct RGB, indirect RGB (per unit
        ``L_g``) and the view's transmittance."""

    def warp(self, inter: np.ndarray, plane: ImagePlane, fac, geometry, view) -> np.ndarray:
        """The intermediate image ``(C, Hi, Wi)`` on the camera's grid, ``(H, W, C)``."""


def _light_settings(scene: Scene) -> dict:
    s = scene.ivrom
    return {
        "sigma_i_ratio": scene.transfer.sigma_i_ratio,
        "sample_spacing": s.sample_spacing,
        "shadow": "exact",
        "indirect_post": s.indirect_post,
        "dtype": STORAGE[s.storage],
    }


class NumpyEngine:
    """The NumPy engine at intermediate block size ``m`` (see the module)."""

    name = "numpy"

    def __init__(self, storage: str = "float32", m: int = 1, threads: int = 0):
        self.storage, self.m, self.threads = storage, m, threads

    def volume(self, prepared: Prepared, axis: int, shaded: bool) -> AxisLayout:
        return prepared.layout(axis, self.storage, self.m, gradients=shaded, threads=self.threads)

    def grad_factor(self, prepared: Prepared, vol: AxisLayout) -> float:
        return vol.grad_scale / vol.grad_peak if vol.grad_peak > 0 else 0.0

    def light_buffer(self, plane, ds_l, ratio, indirect, post, refine=1) -> LightPropagator:
        return LightPropagator(
            plane, ds_l, ratio, indirect=indirect, indirect_post=post, refine=refine
        )

    def light_volume(self, prepared: Prepared, scene: Scene, indirect: bool) -> LightVolume:
        fac_l = factorize(prepared.geometry, scene.light_direction)
        layout = prepared.layout(fac_l.axis, self.storage)
        return light_volume(
            None,
            prepared.geometry,
            scene.light_direction,
            indirect=indirect,
            layout=layout,
            refine=prepared.refine,
            **_light_settings(scene),
        )

    def light_field(self, prepared: Prepared, scene: Scene, model: Model, d_v) -> np.ndarray:
        return model.light_field(prepared, scene, d_v)

    def composite(
        self,
        prepared,
        vol,
        terms,
        kappa,
        plane,
        slab,
        light=None,
        light_plane=None,
        *,
        threads=1,
        progress=False,
    ) -> np.ndarray:
        return composite(
            LayoutSource(vol, terms),
            kappa,
            plane,
            slab,
            light,
            light_plane,
            threads=threads,
            direct=terms.direct,
            progress=progress,
        )

    def warp(self, inter, plane, fac, geometry, view) -> np.ndarray:
        return warp(inter, plane, fac, geometry, view, scale=self.m)


class FusedEngine:
    """The fused engine (full resolution only; see the module): ``normals`` is
    ``ivrom.normals``."""

    name = "fused"
    m = 1

    def __init__(self, threads: int = 0, normals: str = "quantized"):
        self.threads = threads
        self.normals = normals

    def volume(self, prepared: Prepared, axis: int, shaded: bool):
        if self.normals == "quantized":
            return prepared.classified_volume(axis)
        return prepared.axis_volume(axis, gradients=shaded)

    def grad_factor(self, prepared: Prepared, vol) -> float:
        if isinstance(vol, ClassifiedVolume):
            # Its gradients are stored as fractions of the peak already.
            return GRADIENT_SCALE
        peak = prepared.grad_peak
        return 1.0 / peak if peak > 0 else 0.0

    def light_buffer(self, plane, ds_l, ratio, indirect, post, refine=1) -> LightBuffers:
        if refine != 1:
            raise ValueError("the fused engine renders refinement level 1 only")
        return LightBuffers(plane, ds_l, ratio, indirect, post)

    def light_volume(self, prepared: Prepared, scene: Scene, indirect: bool) -> LightVolume:
        if prepared.refine != 1:
            raise ValueError("the fused engine renders refinement level 1 only")
        fac_l = factorize(prepared.geometry, scene.light_direction)
        vol = prepared.axis_volume(fac_l.axis)
        return light_volume_fused(
            vol,
            prepared.table,
            prepared.geometry,
            scene.light_direction,
            indirect=indirect,
            threads=resolve_threads(self.threads),
            **_light_settings(scene),
        )

    def light_field(self, prepared: Prepared, scene: Scene, model: Model, d_v) -> np.ndarray:
        # The field is the model's own pass (NumPy, once per light and settings); the fused
        # loops composite it (``ViewArgs.field``).
        return model.light_field(prepared, scene, d_v)

    def composite(
        self,
        prepared,
        vol,
        terms,
        kappa,
        plane,
        slab,
        light=None,
        light_plane=None,
        *,
        threads=1,
        progress=False,
    ) -> np.ndarray:
        return composite_fused(
            vol,
            prepared.table,
            terms,
            kappa,
            plane,
            slab,
            light,
            light_plane,
            threads=threads,
            progress=progress,
        )

    def warp(self, inter, plane, fac, geometry, view) -> np.ndarray:
        return warp_fused(inter, plane, fac, geometry, view)


#: Models only the NumPy engine renders (:attr:`ivrom.models.Model.fused` false): the
#: alternatives to IVROM's indirect term (issue 19) exist in :mod:`ivrom.compositing` and their
#: own files alone, held to :mod:`ivrom.equations` there; the fused loops do not carry them.
NUMPY_ONLY_MODELS = tuple(name for name, m in REGISTRY.items() if not m.fused)


def engine_for(scene: Scene, model: str | Model = "ivrom") -> Engine:
    """The scene's engine: ``ivrom.engine``, except that the fused engine composites at full
    resolution only, so ``intermediate_scale < 1`` uses the NumPy engine, and that the models
    of :data:`NUMPY_ONLY_MODELS` always use it (correctness first: the fused engine does not
    implement them)."""
    s = scene.ivrom
    if s.engine == "fused" and s.intermediate_scale == 1.0 and get_model(model).fused:
        return FusedEngine(s.threads, s.normals)
    return NumpyEngine(s.storage, round(1.0 / s.intermediate_scale), s.threads)


class LayoutSource:
    """The view's slabs, read from an :class:`AxisLayout` (see
    :class:`ivrom.compositing.SliceSource`): per-voxel colours are made on each window just
    before it is resampled, so view-dependent shading costs only the pixels composited."""

    def __init__(self, layout: AxisLayout, terms: ViewTerms):
        self.L = layout
        self.terms = terms
        nk, nj, ni = layout.shape
        self.nk = nk
        self._full = np.array([0, nj - 1, 0, ni - 1])

    def _index(self, k: int) -> int:
        return self.L.shape[0] - 1 - k if self.terms.flip else k

    def slab(self, kappa: float):
        bounds = self.L.bounds if self.terms.empty_space else None
        walk = slab_walk(np.array([kappa]), self.nk, bounds, flip=self.terms.flip)
        ((_, _, a0, a1, w, box),) = walk
        if box is None:
            return a0, a1, w, self._full, None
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
            out["w_i"] = indirect_weight(_clamped(L.v[k], rows, cols), lo, scale)
        if self.terms.light is not None and self.terms.indirect is not None:
            li = self.terms.light["indirect"][k, rows, cols]
            out["light_indirect"] = as_float32(li, signed=False)
        if self.terms.light is not None and "light_rgb" in self.terms.light:
            rgb = self.terms.light["light_rgb"][k, :, rows, cols]
            out["light_rgb"] = as_float32(rgb, signed=False)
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
