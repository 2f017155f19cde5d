"""The fused engine (compiled per-slab loops) against the NumPy engine it replaces as default.

Both engines implement the same equations on the same pre-classified samples; they differ in
the order of float32 operations, in exp/expm1 (a Cody–Waite polynomial to ~1.5 ulp against
libm) and in when classification happens (inside the loop, from the scalar values, instead of
from stored layouts). So with float32 storage the images agree to float32 rounding: the
tolerance ``RTOL`` is 2e-6 of the image's peak, ~30 ulp, for sums of a few hundred slabs each
carrying a few ulp. float16 storage rounds the NumPy engine's layouts (and both engines' light
volumes), so there the engines agree to float16's 2^-11 relative precision.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import blobs

from ivrom import load_scene, prepare, render
from ivrom.classification import transfer_table
from ivrom.fused import axis_volume, gradient_peak
from ivrom.fused.fastmath import exp, expm1, f16_bits
from ivrom.models import REGISTRY
from ivrom.render import FastPaths
from ivrom.scene import Transfer

#: Engines' agreement, relative to the image's peak (float32 rounding over ~100 slabs).
RTOL = 2e-6
#: float16 storage: its relative precision 2^-11, on the light volumes and layouts.
RTOL_F16 = 2.0**-11

MODELS = ("absorption", "blinn-phong", "direct", "indirect", "ivrom")

CASES = {
    "interleaved, light from the front": [],
    "interleaved, light from behind": [
        "light.direction=[0.3, 0.2, 1.0]",
        "ivrom.light_mode=interleaved",
    ],
    "light volume": ["ivrom.light_mode=volume"],
    "between slices (sample_spacing 0.7)": ["ivrom.sample_spacing=0.7"],
    "eq. (16) as printed, thick slabs": ["ivrom.shadow=paper", "ivrom.sample_spacing=1.6"],
    "oblique view, dense": ["camera.beta_deg=60", "transfer.sigma_t=[0, 0, 0.5, 0.5, 2, 3, 8]"],
    "non-integer exponent, no I_post": [
        "ivrom.indirect_post=false",
        "ivrom.specular_exponent=7.5",
        "camera.alpha_deg=30",
    ],
    "view along x": ["camera.direction=[-1.0, 0.1, 0.2]"],
    "view along z, light along x": [
        "camera.direction=[0.1, 0.2, -1.0]",
        "light.direction=[1, 0.1, 0.2]",
    ],
}


def _pair(overrides, model, shape=(40, 44, 48)):
    out = {}
    for engine in ("numpy", "fused"):
        scene = load_scene(
            "phantom",
            [
                f"volume.shape=[{shape[0]}, {shape[1]}, {shape[2]}]",
                f"ivrom.engine={engine}",
                # The exact normals: the quantized ones are bounded in tests/test_classified.py.
                "ivrom.normals=exact",
                *list(overrides),
            ],
        )
        out[engine] = render(scene, model)
    return out["numpy"], out["fused"]


#: The light-field models the fused engine renders (their field is the model's own pass; the
#: fused loops composite ``albedo · J`` weighted by the slab's opacity).
FIELD_MODELS = tuple(n for n, m in REGISTRY.items() if m.light_field is not None and m.fused)
FIELD_CASES = {
    "on the slices": [],
    "between slices (sample_spacing 0.7)": ["ivrom.sample_spacing=0.7"],
    "light from behind, oblique view": [
        "light.direction=[0.3, 0.2, 1.0]",
        "camera.direction=[0.5, 0.2, -0.8]",
    ],
}


@pytest.mark.parametrize("normals", ["exact", "quantized"])
@pytest.mark.parametrize("case", list(FIELD_CASES))
@pytest.mark.parametrize("model", FIELD_MODELS)
def test_engines_agree_on_a_light_field(model, case, normals):
    # Exact normals: the fused loops classify from the scalar values; quantized: they decode the
    # classified volume's seen voxels (no shading here, so the normals' codes do not enter).
    a, b = _pair([*FIELD_CASES[case], f"ivrom.normals={normals}"], model, shape=(24, 28, 32))
    assert a.light_mode == b.light_mode == "volume"
    peak = float(np.abs(a.image).max())
    assert peak > 0 and float(np.abs(b.indirect).max()) > 0
    np.testing.assert_allclose(b.image, a.image, rtol=0, atol=RTOL * peak)


def test_every_light_field_model_is_fused():
    # A light field needs no kernel code of its own: the fused loops composite any of them.
    assert FIELD_MODELS == tuple(n for n, m in REGISTRY.items() if m.light_field is not None)
    assert len(FIELD_MODELS) >= 3


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("model", MODELS)
def test_engines_agree(case, model):
    a, b = _pair(CASES[case], model)
    assert a.light_mode == b.light_mode
    peak = float(np.abs(a.image).max())
    assert peak > 0
    for part in ("image", "direct", "indirect"):
        x, y = getattr(a, part), getattr(b, part)
        np.testing.assert_allclose(y, x, rtol=0, atol=RTOL * peak, err_msg=part)


def test_engines_agree_with_float16_storage():
    a, b = _pair(["ivrom.storage=float16", "ivrom.light_mode=volume"], "ivrom")
    peak = float(np.abs(a.image).max())
    np.testing.assert_allclose(b.image, a.image, rtol=0, atol=RTOL_F16 * peak)


def test_fused_threads_change_nothing():
    base = load_scene("phantom", ["volume.shape=[40, 44, 48]", "ivrom.light_mode=volume"])
    imgs = [render(base.with_overrides([f"ivrom.threads={n}"]), "ivrom").image for n in (1, 2, 3)]
    np.testing.assert_array_equal(imgs[0], imgs[1])
    np.testing.assert_array_equal(imgs[0], imgs[2])


@pytest.mark.parametrize("overrides", [[], ["light.direction=[0.3, 0.2, 1.0]"]])
def test_fused_fast_paths_change_nothing(overrides):
    scene = load_scene("phantom", ["volume.shape=[40, 44, 48]", *overrides])
    on = render(scene, "ivrom", prepared=prepare(scene))
    off = render(
        scene,
        "ivrom",
        prepared=prepare(scene),
        fast=FastPaths(empty_space=False, zero_weight=False, reuse_light_volume=False),
    )
    np.testing.assert_array_equal(off.image, on.image)


def test_exp_and_expm1_are_accurate():
    from numba import njit

    @njit
    def both(x, e, m):
        for i in range(x.size):
            e[i] = exp(x[i])
            m[i] = expm1(x[i])

    rng = np.random.default_rng(0)
    x = np.concatenate(
        [
            -rng.random(50_000) * 40,
            -(10.0 ** -rng.uniform(0, 8, 50_000)),
            rng.random(5_000) * 5,
            [0.0, -1e-30, -41.0],
        ]
    ).astype(np.float32)
    e, m = np.empty_like(x), np.empty_like(x)
    both(x, e, m)
    x64 = x.astype(np.float64)
    # 2 ulp of float32 (2^-23 relative each).
    np.testing.assert_allclose(e, np.exp(x64), rtol=2 * 2.0**-23, atol=0)
    nz = x != 0
    np.testing.assert_allclose(m[nz], np.expm1(x64[nz]), rtol=2 * 2.0**-23, atol=0)
    assert m[~nz].tolist() == [0.0]


def test_float16_bits_match_numpy():
    from numba import njit

    @njit
    def enc(x, out):
        for i in range(x.size):
            out[i] = f16_bits(x[i])

    rng = np.random.default_rng(2)
    x = np.concatenate(
        [rng.random(100_000).astype(np.float32) ** 8, [0, 1e-8, 6e-8, 1e-5, 65504, 1]]
    ).astype(np.float32)
    out = np.empty(x.size, np.uint16)
    enc(x, out)
    np.testing.assert_array_equal(out, x.astype(np.float16).view(np.uint16))


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_axis_volume_rows_are_the_slice_frame(axis):
    v = blobs((12, 14, 16))
    t = Transfer(
        values=(0.0, 0.1, 1.0),
        sigma_t=(0.0, 0.0, 2.0),
        albedo=((1.0, 1.0, 1.0),) * 3,
        sigma_i_ratio=0.5,
    )
    vol = axis_volume(v, transfer_table(t), (1.0, 1.0, 1.0), axis)
    perm = tuple(2 - w for w in vol.world_axes)
    want = np.transpose(v, perm)
    got = np.swapaxes(vol.v, 0, 1) if vol.swap else vol.v
    assert vol.v.flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(got, want)
    occ = want > 0.1
    first = np.where(occ.any(axis=2), np.argmax(occ, axis=2), -1)
    np.testing.assert_array_equal(vol.row_cols[..., 0], first)


def test_gradient_peak_is_numpys():
    v = blobs((12, 14, 16)) * np.float32(1000)
    spacing = (0.5, 1.0, 2.0)
    g = np.gradient(v.astype(np.float64), *spacing)
    want = float(np.sqrt(sum(c**2 for c in g)).max())
    assert gradient_peak(v, spacing) == pytest.approx(want, rel=1e-5)


@pytest.mark.parametrize("scene", ["slab", "hollow"])
@pytest.mark.parametrize(
    "light", ["[0.0, 0.0, -1.0]", "[0.0, 0.0, 1.0]", "[0.3, 0.1, 1.0]", "[1.0, 0.2, 0.1]"]
)
@pytest.mark.parametrize("model", ["direct", "ivrom"])
def test_engines_agree_on_volumes_that_fill_their_box(scene, light, model):
    # Both end slices are dense here (the phantom's are empty), so slabs at the box faces,
    # where the two bracketing slices coincide, are compared too.
    out = {}
    for engine in ("numpy", "fused"):
        s = load_scene(
            scene, [f"light.direction={light}", f"ivrom.engine={engine}", "ivrom.normals=exact"]
        )
        out[engine] = render(s, model).image
    peak = float(np.abs(out["numpy"]).max())
    np.testing.assert_allclose(out["fused"], out["numpy"], rtol=0, atol=RTOL * peak)


@pytest.mark.parametrize(
    "direction", [[0.1, 0.2, -1.0], [-1.0, 0.3, 0.2], [0.5, -1.0, 0.4], [0.0, 0.0, 1.0]]
)
def test_compiled_warp_is_the_numpy_warp(direction):
    """The fused engine's warp against :func:`ivrom.shearwarp.warp` (``map_coordinates``) on
    a random intermediate image, including pixels at and beyond its edges: both interpolate in
    float64 from float32 data, so they agree to float32 rounding."""
    from ivrom.fused import warp_fused
    from ivrom.shearwarp import ImagePlane, factorize, sample_positions, warp

    scene = load_scene(
        "phantom",
        ["volume.shape=[20, 24, 28]", "camera.width=37", "camera.height=29"],
    ).with_overrides([f"camera.direction={direction}"])
    prepared = prepare(scene)
    view = scene.view(prepared.geometry)
    fac = factorize(prepared.geometry, view.d_v)
    nk, nj, ni = fac.shape
    kappa, _ = sample_positions(nk, 1.0)
    plane = ImagePlane.covering(fac.shear, nj, ni, kappa)
    inter = np.random.default_rng(4).random((6, *plane.size), dtype=np.float32)
    ref = warp(inter, plane, fac, prepared.geometry, view)
    got = warp_fused(inter, plane, fac, prepared.geometry, view)
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-7)
