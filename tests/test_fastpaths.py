"""Every fast path against the slow way it replaces: the same image, exactly where it should be.

The renderer's shortcuts (issue 5) are exact or bounded: transparent-voxel skipping, skipping
zero-weight work and reusing light volumes change nothing; threads change nothing (the row bands
do not depend on the thread count, and stopped rays get exactly zero transmittance); early ray
termination misses at most its threshold's share of the light; float16 storage and a coarse
intermediate image are quality knobs, checked for being close, not equal.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from experiments.checks.stress import energy_bound
from ivrom import load_scene, prepare, render
from ivrom.classification import (
    add_gradients,
    build_layout,
    classify,
    evaluate_transfer,
    gradient,
    power,
    transfer_table,
)
from ivrom.errors import InputError
from ivrom.render import FastPaths
from ivrom.scene import Transfer
from ivrom.volume import _SHEPP_LOGAN, _TWELVE_BIT, _coverage, _unit_grid, shepp_logan_3d


def _dense_shepp_logan(shape_zyx):
    """The phantom as first written: every ellipsoid evaluated over the whole grid."""
    z, y, x = _unit_grid(shape_zyx)
    nz, ny, nx = shape_zyx
    v = np.zeros(shape_zyx, dtype=np.float32)
    for a_int, a, b, c, x0, y0, z0, phi in _SHEPP_LOGAN:
        p = np.deg2rad(phi)
        cos_p, sin_p = np.float32(np.cos(p)), np.float32(np.sin(p))
        xr = (x - x0) * cos_p + (y - y0) * sin_p
        yr = -(x - x0) * sin_p + (y - y0) * cos_p
        zr = z - np.float32(z0)
        q = (xr / a) ** 2 + (yr / b) ** 2 + (zr / c) ** 2
        gx_r, gy_r = 2 * xr / a**2, 2 * yr / b**2
        gx = (gx_r * cos_p - gy_r * sin_p) * (2.0 / nx)
        gy = (gx_r * sin_p + gy_r * cos_p) * (2.0 / ny)
        gz = 2 * zr / c**2 * (2.0 / nz)
        v += np.float32(a_int) * _coverage(q, gx**2 + gy**2 + gz**2).astype(np.float32)
    return np.clip(v, 0.0, 1.0) * np.float32(_TWELVE_BIT)


@pytest.mark.parametrize(
    "shape", [(64, 64, 64), (30, 50, 70), (8, 64, 16), (1, 40, 40), (5, 5, 5), (47, 61, 33)]
)
def test_phantom_restricted_to_boxes_is_bit_identical(shape):
    np.testing.assert_array_equal(shepp_logan_3d(shape), _dense_shepp_logan(shape))


def _images(scene, model, **kw):
    r = render(scene, model, **kw)
    return r.image, r


def _phantom(*extra, size=48):
    return load_scene(
        "phantom",
        [
            "volume.shape=[40, 48, 44]",
            f"camera.width={size}",
            f"camera.height={size}",
            *extra,
        ],
    )


LIGHTS = {
    "interleaved": ["light.direction=[0.4, -1.0, -0.5]"],
    "behind": ["light.direction=[0.3, 1.0, 0.2]", "ivrom.light_mode='interleaved'"],
    "volume": ["light.direction=[1.0, -0.3, 0.2]", "ivrom.light_mode='volume'"],
}
VIEWS = {
    "axis": [],
    "oblique": ["camera.beta_deg=0", "camera.alpha_deg=-70", "ivrom.sample_spacing=0.7"],
}


@pytest.mark.parametrize("light", list(LIGHTS))
@pytest.mark.parametrize("view", list(VIEWS))
def test_transparent_voxel_skipping_changes_nothing(light, view):
    scene = _phantom(*LIGHTS[light], *VIEWS[view])
    on, _ = _images(scene, "ivrom")
    off, _ = _images(scene, "ivrom", fast=FastPaths(empty_space=False))
    np.testing.assert_array_equal(on, off)


@pytest.mark.parametrize("light", list(LIGHTS))
@pytest.mark.parametrize("view", list(VIEWS))
def test_threads_change_nothing(light, view):
    scene = _phantom(*LIGHTS[light], *VIEWS[view], size=64)
    one, _ = _images(scene.with_overrides(["ivrom.threads=1"]), "ivrom")
    for n in (2, 3):
        many, _ = _images(scene.with_overrides([f"ivrom.threads={n}"]), "ivrom")
        np.testing.assert_array_equal(one, many)


def test_zero_weight_skipping_changes_nothing():
    no_indirect = _phantom("ivrom.w_indirect=0")
    a, _ = _images(no_indirect, "ivrom")
    b, _ = _images(no_indirect, "ivrom", fast=FastPaths(zero_weight=False))
    np.testing.assert_array_equal(a, b)
    no_surface = _phantom("ivrom.w_direct=0")
    for model in ("direct", "blinn-phong"):
        a, _ = _images(no_surface, model)
        b, _ = _images(no_surface, model, fast=FastPaths(zero_weight=False))
        np.testing.assert_array_equal(a, b)


def test_light_volume_reuse_changes_nothing():
    scene = _phantom(*LIGHTS["volume"])
    prepared = prepare(scene)
    first, r = _images(scene, "ivrom", prepared=prepared)
    assert r.light_mode == "volume"
    reused, _ = _images(scene, "ivrom", prepared=prepared)
    fresh, _ = _images(scene, "ivrom", prepared=prepared, fast=FastPaths(reuse_light_volume=False))
    np.testing.assert_array_equal(first, reused)
    np.testing.assert_array_equal(first, fresh)


def test_early_termination_misses_at_most_its_threshold():
    scene = _phantom(*LIGHTS["interleaved"])
    on, _ = _images(scene, "ivrom")
    off, _ = _images(scene.with_overrides(["ivrom.early_termination=0"]), "ivrom")
    assert (off >= on - 1e-9).all()  # stopping a ray only drops light
    # Bounded by the threshold times the brightest emitter's radiance (the image's maximum is a
    # lower bound of that): 1e-5 of it, with room for float32 rounding.
    assert np.abs(off - on).max() <= 2e-5 * off.max()


def test_early_termination_knob_cuts_rays():
    """A coarse threshold really stops rays: the image drops by less than the threshold's
    share of the brightest emitter."""
    scene = _phantom(*LIGHTS["interleaved"], "ivrom.early_termination=0.05")
    on, _ = _images(scene, "absorption")
    off, _ = _images(scene.with_overrides(["ivrom.early_termination=0"]), "absorption")
    assert np.abs(off - on).max() > 0
    assert np.abs(off - on).max() <= 0.05 * 1.01 * off.max()


#: float16's unit roundoff: 11 significand bits, round to nearest.
F16_U = 2.0**-11


@pytest.mark.parametrize("light", list(LIGHTS))
def test_float16_storage_is_within_its_rounding(light):
    """The fused engine classifies from the scalar values inside its loops, so float16 storage
    rounds only what the light volume stores: per voxel the light's optical depth τ_l and the
    indirect light factor, each to a relative F16_U. A slab's emission c_k carries
    ``e^{−τ_l}``, so its relative error is at most ``F16_U (1 + τ_l)`` to first order, and
    ``c_k τ_l ≤ (c_k e^{τ_l}) · max τ e^{−τ} = (c_k e^{τ_l}) / e``: summed over the slabs, a
    pixel moves by at most ``F16_U (L + B / e)``, B the model's energy bound. Measured on
    this phantom: at most 0.92 F16_U · L per pixel. Interleaved light stores nothing:
    bit-identical."""
    scene = _phantom(*LIGHTS[light])
    a, r = _images(scene, "ivrom")
    b, _ = _images(scene.with_overrides(["ivrom.storage='float16'"]), "ivrom")
    if r.light_mode == "interleaved":
        np.testing.assert_array_equal(a, b)
        return
    a, b = a.astype(np.float64), b.astype(np.float64)
    bound = F16_U * (a + energy_bound(scene, "ivrom") / math.e)
    assert np.all(np.abs(b - a) <= bound), float(np.max(np.abs(b - a) / bound))
    assert np.any(b != a)  # the light volume was rounded


def test_coarse_intermediate_image_keeps_registration_and_closed_form():
    """Half the in-plane resolution: the slab's absorption still meets its closed form inside
    the box (2 %, the blur only reaches the silhouette)."""
    scene = load_scene("slab", ["ivrom.intermediate_scale=0.5"])
    got = render(scene, "absorption").image[20:44, 20:44]
    fine = render(load_scene("slab"), "absorption").image[20:44, 20:44]
    assert np.abs(got / fine - 1).max() < 0.02
    hollow = load_scene("hollow")
    a = render(hollow, "ivrom").image
    b = render(hollow.with_overrides(["ivrom.intermediate_scale=0.5"]), "ivrom").image
    # Block means of a thin shell's σ_t brighten it (1 − e^{−τ} is concave): +6 % measured.
    assert abs(b.mean() / a.mean() - 1) < 0.1
    # Registration: the centroid of the image moves by under half a pixel.
    lum_a, lum_b = a.sum(axis=2), b.sum(axis=2)
    idx = np.indices(lum_a.shape)
    ca = (idx * lum_a).sum(axis=(1, 2)) / lum_a.sum()
    cb = (idx * lum_b).sum(axis=(1, 2)) / lum_b.sum()
    assert np.abs(ca - cb).max() < 0.5


@pytest.mark.parametrize(
    "transfer",
    [
        Transfer(),
        Transfer(
            values=(0.0, 400.0, 819.0, 1000.0, 1228.0, 2000.0, 4095.0),
            sigma_t=(0.0, 0.0, 0.02, 0.02, 0.12, 0.2, 0.4),
            albedo=((0, 0, 0), (0.9, 0.6, 0.5), (0.9, 0.6, 0.5), (0.9, 0.6, 0.5), (0.4, 0.7, 0.9))
            + ((0.95, 0.95, 0.9),) * 2,
        ),
        Transfer(values=(-1.5, 0.37, 2.2), sigma_t=(0.3, 0.0, 5.0), albedo=((1, 0, 0),) * 3),
        Transfer(values=(1.0,), sigma_t=(0.7,), albedo=((0.2, 0.3, 0.4),)),
    ],
)
def test_transfer_table_matches_np_interp(transfer):
    rng = np.random.default_rng(0)
    lo, hi = transfer.values[0] - 1, transfer.values[-1] + 1
    v = rng.uniform(lo, hi, size=(7, 9, 11)).astype(np.float32)
    v.flat[: len(transfer.values)] = transfer.values  # the control points themselves
    v.flat[-3:] = (lo, hi, transfer.values[-1])
    got = evaluate_transfer(transfer_table(transfer), v)
    ref = classify(v, transfer)
    scale = max(1.0, float(np.max(transfer.sigma_t)))
    np.testing.assert_allclose(got[..., 0], ref.sigma_t, rtol=1e-5, atol=1e-6 * scale)
    np.testing.assert_allclose(got[..., 1:], ref.albedo, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_layout_matches_whole_volume_classification(axis):
    v = shepp_logan_3d((20, 24, 28))
    transfer = load_scene("phantom").transfer
    spacing = (1.5, 1.0, 0.75)
    lay = build_layout(v, transfer, spacing, axis, threads=2)
    add_gradients(lay, threads=2)
    cls = classify(v, transfer)
    world_axes = lay.world_axes
    perm = tuple(2 - w for w in world_axes)
    np.testing.assert_allclose(
        lay.sigma[:, 1:-1, 1:-1], np.transpose(cls.sigma_t, perm), rtol=1e-5, atol=1e-7
    )
    np.testing.assert_allclose(
        lay.albedo[:, :, 1:-1, 1:-1],
        np.moveaxis(np.transpose(cls.albedo, (*perm, 3)), 3, 1),
        rtol=1e-5,
        atol=1e-7,
    )
    g = gradient(v, spacing)
    g_lay = np.moveaxis(lay.grad[:, :, 1:-1, 1:-1], 1, 3) * np.float32(lay.grad_scale)
    np.testing.assert_allclose(g_lay, np.transpose(g, (*perm, 3)), rtol=1e-5, atol=1e-3)
    peak = float(np.linalg.norm(g, axis=-1).max())
    assert lay.grad_peak == pytest.approx(peak, rel=1e-6)
    # The pad: σ_t zero, colours repeated from the edge.
    assert not lay.sigma[:, 0].any() and not lay.sigma[:, :, -1].any()
    np.testing.assert_array_equal(lay.albedo[:, :, 0, 1:-1], lay.albedo[:, :, 1, 1:-1])


def test_power_by_squaring_matches_np_power():
    x = np.linspace(0, 1, 1001, dtype=np.float32)
    for n in (0, 1, 2, 3, 20, 37, 2.5):
        np.testing.assert_allclose(power(x, n), np.power(x, np.float32(n)), rtol=5e-6, atol=1e-30)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("storage", "'float64'", "storage"),
        ("intermediate_scale", "0.3", "intermediate_scale"),
        ("intermediate_scale", "2.0", "intermediate_scale"),
        ("intermediate_scale", "0", "intermediate_scale"),
        ("threads", "-1", "threads"),
        ("threads", "1.5", "threads"),
    ],
)
def test_new_settings_are_validated(key, value, message):
    with pytest.raises(InputError, match=message):
        load_scene("slab", [f"ivrom.{key}={value}"])


def test_new_settings_are_accepted():
    scene = load_scene(
        "slab", ["ivrom.storage='float16'", "ivrom.intermediate_scale=0.25", "ivrom.threads=2"]
    )
    assert scene.ivrom.storage == "float16"
    assert scene.ivrom.intermediate_scale == 0.25
    assert scene.ivrom.threads == 2
    assert np.isfinite(render(scene, "ivrom").image).all()


def test_float16_encode_and_decode_are_numpys_bit_for_bit():
    from ivrom.classification import as_float32, as_storage

    rng = np.random.default_rng(2)
    halves = np.arange(0, 0x7C00, dtype=np.uint16).view(np.float16).astype(np.float32)
    midpoints = ((halves[:-1].astype(np.float64) + halves[1:]) / 2).astype(np.float32)
    bits = rng.integers(0, 2**32, 10**5, dtype=np.uint64).astype(np.uint32).view(np.float32)
    cases = [
        halves,
        midpoints,
        -midpoints,
        np.nextafter(midpoints, np.float32(0)),
        np.nextafter(midpoints, np.float32(1e9)),
        (rng.standard_normal(10**5) * 10.0 ** rng.uniform(-12, 4.8, 10**5)).astype(np.float32),
        bits[np.isfinite(bits)],
        np.array([0.0, -0.0, 2**-14, 2**-24, 2**-25, 65504, 65520, 1e30, 1e-40], np.float32),
    ]
    # A transposed (non-C-ordered) array too: its subnormals are patched through a flat view.
    cases.append(cases[5][: 300 * 300].reshape(300, 300).T)
    with np.errstate(over="ignore"):
        for x in cases:
            got = as_storage(x, np.float16, dim=True)
            np.testing.assert_array_equal(got.view(np.uint16), x.astype(np.float16).view(np.uint16))
    every = np.arange(2**16, dtype=np.uint32).astype(np.uint16).view(np.float16)
    finite = np.isfinite(every)
    ref = every[finite].astype(np.float32).view(np.uint32)
    np.testing.assert_array_equal(as_float32(every[finite]).view(np.uint32), ref)
    positive = every[finite & (every.view(np.uint16) < 0x8000)]
    np.testing.assert_array_equal(
        as_float32(positive, signed=False).view(np.uint32),
        positive.astype(np.float32).view(np.uint32),
    )
