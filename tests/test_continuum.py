"""One continuum per row: every length of IVROM's optical model is a world length, so the
refinement levels of every model converge to one image (:mod:`ivrom.refinement`).

The scene is none of the built-in ones: two overlapping spheres of albedo 0.6 and 0.95 (σ_t 0.25
and 0.5 per voxel, optical depths up to ~6 across), seen obliquely and lit from out of the view
plane, in both light modes.
"""

from __future__ import annotations

import numpy as np
import pytest

from experiments.comparison.compare import EXTRA_ROWS, ROWS
from experiments.convergence.converge import MIN_ORDER
from ivrom import equations as eq
from ivrom import load_scene, render
from ivrom.classification import gradient
from ivrom.forward_scattering import cone_radius_px
from ivrom.models import get_model
from ivrom.preparation import prepare, prepare_refined
from ivrom.refinement import refine_field
from ivrom.shearwarp import factorize

N = 16
LEVELS = (1, 2, 4)
#: Light directions whose principal axis is the view's (interleaved buffer) and is not (light
#: volume); both out of the plane of the view and the volume's axes.
LIGHTS = {"interleaved": "[0.5, -0.6, -0.62]", "volume": "[0.4, -0.8, -0.45]"}


def _spheres(n: int) -> np.ndarray:
    z, y, x = np.meshgrid(*(((np.arange(n) + 0.5) / n * 2 - 1),) * 3, indexing="ij")

    def ball(cx, cy, cz, r):
        d = np.sqrt((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2)
        return np.clip((r - d) * n / 2 + 0.5, 0.0, 1.0)  # edges anti-aliased over one voxel

    return np.maximum(0.5 * ball(-0.25, 0.0, 0.1, 0.55), ball(0.3, 0.1, -0.1, 0.45)).astype(
        np.float32
    )


@pytest.fixture(scope="module")
def spheres(tmp_path_factory):
    folder = tmp_path_factory.mktemp("spheres")
    np.save(folder / "spheres.npy", _spheres(N))
    (folder / "spheres.toml").write_text(
        f"""
[volume]
source = "{(folder / "spheres.npy").as_posix()}"
[transfer]
values = [0.0, 0.5, 1.0]
sigma_t = [0.0, 0.25, 0.5]
albedo = [[0.6, 0.6, 0.6], [0.6, 0.6, 0.6], [0.95, 0.95, 0.95]]
sigma_i_ratio = 0.5
[camera]
direction = [0.2, 0.15, -1.0]
width = {N}
height = {N}
"""
    )
    return str(folder / "spheres.toml")


@pytest.mark.parametrize("light", sorted(LIGHTS))
@pytest.mark.parametrize("row", [r.name for r in (*ROWS, *EXTRA_ROWS)])
def test_every_row_converges_between_levels_1_2_4(spheres, row, light):
    """The images of levels 1, 2 and 4 approach one limit: the observed order
    ``log(‖I₁ − I₂‖ / ‖I₂ − I₄‖) / log 2`` is at least the least order ``ivrom converge``'s
    Richardson extrapolation trusts (``MIN_ORDER``; below it the differences are not yet
    shrinking like a discretization's). Measured 1.86–3.16 for every row and light mode (the
    indirect term, lit by the light before each slab, tends to order 1 at finer levels); with
    each level's own gradient behind eq. (8), ``blinn-phong`` read −0.08 and 0.23 and
    ``direct`` 0.48 and 0.71 (interleaved, light volume)."""
    spec = next(r for r in (*ROWS, *EXTRA_ROWS) if r.name == row)
    scene = load_scene(spheres, [f"light.direction={LIGHTS[light]}", *spec.overrides])
    images = []
    for m in LEVELS:
        r = render(scene.with_overrides([f"ivrom.refine={m}"]), spec.ivrom_model)
        # A light-field model (kniss's light pass, the diffusion solve) lights the volume
        # whatever the view.
        field = get_model(spec.ivrom_model).light_field is not None
        assert r.light_mode in ("volume" if field else light, "none")
        images.append(r.image.astype(np.float64))
    d12 = np.linalg.norm(images[0] - images[1])
    d24 = np.linalg.norm(images[1] - images[2])
    assert d12 > 0
    order = np.log(d12 / d24) / np.log(2.0)
    assert order >= MIN_ORDER, f"{row}: observed order {order:.2f}"


def test_refined_gradient_is_the_base_grids_interpolated(spheres):
    """Eq. (8)'s gradient at level m is the base grid's central difference (stencil ±1 base
    voxel) read trilinearly at the fine voxels, normalized by the base grid's peak: one field
    whatever m (float32 rounding of the interpolation, 8 ulp)."""
    scene = load_scene(spheres)
    coarse, fine = prepare(scene), prepare_refined(scene, 2)
    axis = factorize(fine.geometry, scene.view_direction).axis
    layout = fine.layout(axis, gradients=True)
    base = coarse.layout(axis, gradients=True)
    np.testing.assert_allclose(layout.grad_peak, base.grad_peak, rtol=2.0**-20)
    perm = tuple(2 - w for w in layout.world_axes)
    want = np.transpose(refine_field(gradient(coarse.v, coarse.spacing), 2), (*perm, 3))
    got = np.moveaxis(layout.grad[:, :, 1:-1, 1:-1], 1, -1) * layout.grad_scale
    np.testing.assert_allclose(got, want, rtol=0, atol=2.0**-20 * base.grad_peak)
    # w_I's span is the field's, the base grid's extremes, at every level.
    assert fine.value_range() == coarse.value_range()


@pytest.mark.parametrize("m", [2, 3, 4])
def test_kniss_cone_spreads_as_much_per_base_slab_at_every_level(m):
    """Kniss et al. 2003's per-slab disc compounds over the slabs; at level m the m slabs of one
    base slab together add the variance of level 1's one disc (per axis, in world units), so
    the spread per unit length along the light is the same at every level. The five-point
    passes add exactly their weights' variance, so the check is to float64 rounding."""
    from ivrom.frames import VolumeGeometry

    spacing = (1.0, 0.8, 1.25)  # [z, y, x]
    d_l = np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0])

    def spread(level: int) -> np.ndarray:
        geometry = VolumeGeometry(
            shape_zyx=(8 * level,) * 3, spacing_zyx=tuple(s / level for s in spacing)
        )
        fac = factorize(geometry, d_l)
        r_px = cone_radius_px(geometry, fac, fac.ds_world, 30.0, level)
        j = np.zeros((1, 81, 81))
        j[0, 40, 40] = 1.0
        for _ in range(level):
            j = eq.cone_blur(j, r_px)
        grid = np.arange(81) - 40.0
        var_px = [(j[0].sum(axis=1 - a) * grid**2).sum() for a in (0, 1)]
        px = [geometry.spacing_xyz[w] for w in fac.world_axes[1:]]
        return np.array(var_px) * np.square(px)

    np.testing.assert_allclose(spread(m), spread(1), rtol=1e-9)
