"""The two renderers agree where they must: IVROM's shadowed single scattering against Mitsuba's.

docs/design.md §2: IVROM's ``direct`` model with ``w_direct = 0`` discretizes the same integral that
Mitsuba's ``single`` estimator (volpath, max_depth = 2) samples, so the two images must register
to a fraction of a pixel and carry the same energy.
"""

from __future__ import annotations

import numpy as np
import pytest

from ivrom import load_scene, render
from reference import ReferenceSettings, render_reference

# Registration: the cross-correlation peak within a quarter pixel of zero shift (issue 3).
SHIFT_TOLERANCE_PX = 0.25
# Energy: measured on the hollow scene against an independent ray marcher, IVROM's warp of a
# voxel-resolution intermediate image costs up to 2 % at axis-aligned views (the radiance of a
# column is not linear in the medium between columns); oblique views agree to 0.1 %.
MEAN_RTOL = 0.02


def _luminance(image: np.ndarray) -> np.ndarray:
    return image @ np.array([0.2126, 0.7152, 0.0722])


def registration_shift(reference: np.ndarray, test: np.ndarray) -> np.ndarray:
    """Sub-pixel ``(rows, cols)`` shift of ``test`` against ``reference`` (H, W, 3): the peak of
    their circular cross-correlation, refined by a parabola through the peak and its
    neighbours on each axis."""
    a = _luminance(reference) - _luminance(reference).mean()
    b = _luminance(test) - _luminance(test).mean()
    corr = np.real(np.fft.ifft2(np.conj(np.fft.fft2(a)) * np.fft.fft2(b)))
    peak = np.unravel_index(np.argmax(corr), corr.shape)
    shift = []
    for axis, p in enumerate(peak):
        n = corr.shape[axis]
        idx = [peak[0], peak[1]]
        values = []
        for d in (-1, 0, 1):
            idx[axis] = (p + d) % n
            values.append(corr[tuple(idx)])
        lo, mid, hi = values
        denom = lo - 2 * mid + hi
        frac = 0.5 * (lo - hi) / denom if denom != 0 else 0.0
        s = p + frac
        shift.append(s - n if s > n / 2 else s)
    return np.array(shift)


def test_registration_detector_sees_a_one_pixel_shift():
    rng = np.random.default_rng(0)
    img = rng.uniform(size=(32, 40, 3))
    from scipy import ndimage

    img = ndimage.gaussian_filter(img, (2, 2, 0))
    moved = np.roll(img, 1, axis=1)
    np.testing.assert_allclose(registration_shift(img, moved), [0.0, 1.0], atol=0.05)


@pytest.mark.parametrize(
    "light",
    ["[-0.5, -0.3, -1.0]", "[0.6, -0.3, 0.8]"],
    ids=["light-in-front", "light-from-behind"],
)
def test_hollow_shadowed_single_scattering_agrees_with_mitsuba(light):
    scene = load_scene("hollow", [f"light.direction={light}", "ivrom.w_direct=0"])
    ivrom_image = render(scene, "direct").image
    ref = render_reference(scene, ReferenceSettings(spp=512, passes=4, seed=1))
    single = ref.mean["single"]
    shift = registration_shift(single, ivrom_image)
    assert np.all(np.abs(shift) <= SHIFT_TOLERANCE_PX), shift
    # The reference's own error on the mean, from its per-pixel standard errors.
    mean_stderr = np.sqrt((ref.stderr["single"] ** 2).sum()) / single.size
    diff = abs(ivrom_image.mean() - single.mean())
    assert diff <= MEAN_RTOL * single.mean() + 4 * mean_stderr, diff / single.mean()
    # A mirrored image must not register: the scene is asymmetric on both axes.
    assert np.any(np.abs(registration_shift(single, ivrom_image[:, ::-1])) > 1.0)
