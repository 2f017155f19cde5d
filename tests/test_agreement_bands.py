"""IVROM against Mitsuba beyond the exact cases: per pixel and in energy, within derived bands.

tests/test_agreement.py and tests/test_transport.py check the shadow term where it is exact (a
head-on slab) or on the mean. Here the shadow row (``direct`` with ``w_direct = 0`` against the
``single`` estimator, which it must approach as the grids refine: docs/design.md §2) is scored
pixel by pixel on a dense scene seen and lit obliquely, at refinement levels, under a strongly
forward Henyey–Greenstein phase and between slices; and the ``ivrom`` and ``indirect`` rows, which
approximate multiple scattering, by their energy ratios against the model's own measured limit.

Every band is the sum of two derived parts, nothing tuned to pass:

- the reference's noise: ``z`` standard errors, ``z`` the Student-t quantile (the per-pixel
  error is estimated from ``passes`` independent passes) that a correct image crosses anywhere
  in the image with probability :data:`FALSE_ALARM` (Bonferroni over the pixels); where a pixel's
  samples all missed the medium its error reads 0, and the band is the most its mean can be
  then (:func:`unresolved`);
- the discretization error at the level used, measured: the level against the next one
  (``2m``), scaled as Richardson's first-order estimate of the distance to the continuum
  (``experiments.convergence.converge.ASSUMED_ORDER``; an order above it only overestimates).

References are cached (``~/.cache/ivrom``): a warm run renders only IVROM.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from experiments.checks.stress import energy_bound
from experiments.comparison.metrics import energy_ratio_stderr
from experiments.convergence.converge import ASSUMED_ORDER
from ivrom import load_scene, render
from reference import ReferenceContext, ReferenceSettings, reference_cached

#: The chance that a correct renderer fails one check: each band holds with 1 − FALSE_ALARM.
FALSE_ALARM = 1e-3
#: Richardson's factor from ``|I_m − I_2m|`` to the level's distance from the continuum,
#: ``2^p / (2^p − 1)`` at the assumed first order (2).
RICHARDSON_GAIN = 2.0**ASSUMED_ORDER / (2.0**ASSUMED_ORDER - 1.0)

# The shadow row: the hollow shell made dense (0.6 and 1.5 per voxel, 2.4x the scene's: optical
# depths up to ~10 along a ray), seen and lit obliquely, so that both light modes' faces cut the
# slices and the shadow is far from the closed forms. 2048 spp in 64 passes: a per-pixel error of
# ~2 % (resolved pixels) and 63 degrees of freedom for its estimate.
DENSE_OBLIQUE = (
    "camera.width=32",
    "camera.height=32",
    "transfer.sigma_t=[0, 0.6, 1.5]",
    "camera.direction=[0.5, -0.35, -0.8]",
    "light.direction=[-0.6, -0.5, -0.6]",
    "ivrom.w_direct=0",
)
SHADOW_SETTINGS = ReferenceSettings(spp=2048, passes=64, seed=7, max_depth=2)
SHADOW_CASES = {
    "dense-oblique-level1": ((), 1),
    "dense-oblique-level2": ((), 2),
    "dense-oblique-level4": ((), 4),
    # Lit from behind, 14° off the view: HG's forward lobe at g = 0.7 weighs it 10.4x isotropic,
    # so the phase's angle and sign conventions show at once (g = −0.7 gives 0.11x).
    "hg-0.7-forward-level2": (
        ("phase.type=hg", "phase.g=0.7", "light.direction=[-0.3, 0.5, 0.8]"),
        2,
    ),
    # Samples between the slices: the slab spacing no longer one voxel.
    "sample-spacing-0.7-level2": (("ivrom.sample_spacing=0.7",), 2),
}


def pixel_z(n_values: int, passes: int) -> float:
    """``z`` that ``n_values`` t-distributed errors (``passes − 1`` degrees of freedom) exceed
    anywhere with probability :data:`FALSE_ALARM`, two-sided (Bonferroni)."""
    return float(stats.t.ppf(1.0 - FALSE_ALARM / (2.0 * n_values), passes - 1))


def unresolved(scene, spp: int, n_values: int) -> float:
    """The largest mean a pixel can have while all its ``spp`` samples read 0, at the same false
    alarm (irradiance units/sr).

    A single-scattering sample (next-event estimation, delta tracking) carries at most
    ``B = max E · p(θ) · max albedo`` (:func:`experiments.checks.stress.energy_bound`), so a pixel
    of mean μ gives a non-zero sample with probability ≥ μ/B and all ``spp`` miss with probability
    ≤ ``e^{−spp μ/B}``: below ``FALSE_ALARM / n_values`` for ``μ ≥ B ln(n_values/FALSE_ALARM)/spp``.
    """
    return energy_bound(scene, "direct") * math.log(n_values / FALSE_ALARM) / spp


def _level(scene, model: str, m: int) -> np.ndarray:
    return render(scene.with_overrides([f"ivrom.refine={m}"]), model).image.astype(np.float64)


@pytest.mark.parametrize("case", list(SHADOW_CASES))
def test_shadow_row_agrees_with_mitsuba_per_pixel(case):
    extra, m = SHADOW_CASES[case]
    scene = load_scene("hollow", [*DENSE_OBLIQUE, *extra])
    ref, _ = reference_cached(scene, SHADOW_SETTINGS, ReferenceContext(progress=False))
    target = ref.mean["single"].astype(np.float64)
    stderr = ref.stderr["single"].astype(np.float64)
    image, finer = _level(scene, "direct", m), _level(scene, "direct", 2 * m)
    discretization = RICHARDSON_GAIN * np.abs(image - finer)

    n = target.size
    noise = np.maximum(
        pixel_z(n, SHADOW_SETTINGS.passes) * stderr, unresolved(scene, SHADOW_SETTINGS.spp, n)
    )
    band = noise + discretization
    excess = np.abs(image - target) / band
    worst = np.unravel_index(np.argmax(excess), excess.shape)
    assert excess[worst] <= 1.0, (
        worst,
        target[worst],
        stderr[worst],
        image[worst],
        discretization[worst],
    )

    # The whole image's energy: the same two parts, summed before they are compared.
    ratio = image.sum() / target.sum()
    se = energy_ratio_stderr(target, image, reference_stderr=stderr)
    energy_band = (
        stats.norm.isf(FALSE_ALARM / 2) * se
        + RICHARDSON_GAIN * abs(image.sum() - finer.sum()) / target.sum()
    )
    assert abs(ratio - 1.0) <= energy_band, (ratio, se, energy_band)


# The ivrom and indirect rows approximate multiple scattering: their energy ratios are the
# model's own numbers, not 1. Measured on the hollow scene at 32² against a 16384-spp reference
# (64 passes, seed 11; standard errors 0.00032 and 0.00019) at levels 1, 2, 4, 8, with the
# model's lengths in base voxels at every level (docs/rendering.md, "Refinement"):
#   ivrom    (against multiple)       0.64556, 0.63479, 0.62788, 0.62508
#   indirect (against multiple-only)  0.27285, 0.23295, 0.22484, 0.22038
# The model's limit is level 8's value, uncertain by Richardson's estimate from levels 4 and 8
# (RICHARDSON_GAIN · |ρ_4 − ρ_8|) and by that reference's noise.
ENERGY_LIMIT = {"ivrom": 0.62508, "indirect": 0.22038}
ENERGY_LIMIT_STDERR = {"ivrom": 0.00032, "indirect": 0.00019}
ENERGY_LIMIT_DISCRETIZATION = {
    "ivrom": RICHARDSON_GAIN * abs(0.62788 - 0.62508),
    "indirect": RICHARDSON_GAIN * abs(0.22484 - 0.22038),
}
ENERGY_ROWS = {"ivrom": "multiple", "indirect": "multiple_only"}
ENERGY_SETTINGS = ReferenceSettings(spp=1024, passes=32, seed=3)


@pytest.mark.parametrize("level", [2, 4])
@pytest.mark.parametrize("model", list(ENERGY_ROWS))
def test_multiple_scattering_rows_keep_their_energy_ratio(model, level):
    """A change of the model beyond the band moves the ratio out of it. Measured at level 4
    (against this 1024-spp reference), with the model's lengths in base voxels: dropping eq.
    (20)'s I_post moves indirect's ratio by +55 % against a band of ±9.3 %, σ_i 10 % larger by
    +5.4 % and w_indirect 5 % smaller by −2.9 % stay inside it; ivrom's band is ±2.5 %, and
    those move it by +8.6 %, +1.0 %, −0.3 %. The bands are the discretization's: with a blur of
    one base voxel the indirect term converges at first order (phantom: order 1.0), so level 4
    is 2 % from its limit. At level 2 they are ±12.7 % and ±3.8 %."""
    scene = load_scene("hollow", ["camera.width=32", "camera.height=32"])
    ref, _ = reference_cached(scene, ENERGY_SETTINGS, ReferenceContext(progress=False))
    target = ref.mean[ENERGY_ROWS[model]].astype(np.float64)
    stderr = ref.stderr[ENERGY_ROWS[model]].astype(np.float64)
    image, finer = _level(scene, model, level), _level(scene, model, 2 * level)
    ratio, ratio_finer = image.sum() / target.sum(), finer.sum() / target.sum()
    se = math.hypot(
        energy_ratio_stderr(target, image, reference_stderr=stderr), ENERGY_LIMIT_STDERR[model]
    )
    band = (
        stats.norm.isf(FALSE_ALARM / 2) * se
        + RICHARDSON_GAIN * abs(ratio - ratio_finer)
        + ENERGY_LIMIT_DISCRETIZATION[model]
    )
    assert abs(ratio - ENERGY_LIMIT[model]) <= band, (ratio, ENERGY_LIMIT[model], band)
