"""Tests of experiments.comparison.metrics: hand-computed values, invariances, noise floors, bad
input."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from experiments.comparison import metrics
from ivrom.errors import InputError

# Through metrics, which configures FLIP's OpenMP runtime before loading it.
flip_evaluator = metrics.flip_evaluator

# float64 arithmetic on a handful of terms: a few ulps of the result.
F64_TOL = 1e-12
# A common scale k of float32 inputs rounds every scaled pixel once (≤ 2⁻²⁴ ≈ 6e-8 relative);
# ratios and differences of such pixels in the test images below (|x − r| ≥ 1 % of |r|) stay
# within 100× that, measured ≤ 1.5e-8 for pixel-wise metrics.
SCALE_RTOL = 1e-6
# FLIP runs in float32 on the re-normalised inputs, which differ by an ulp after scaling; its
# filters and exposure sweep keep the mean error within a few float32 ulps (measured ≤ 3.4e-7).
FLIP_RTOL = 1e-5
# The 4-digit sRGB matrix leaves neutral greys at |a*|, |b*| < 0.01 instead of 0; their chroma
# difference changes ΔE00 by < 1e-6 for the greys used here.
DELTA_E_GREY_TOL = 1e-4

PIXELWISE_DIMENSIONLESS = ("relmse", "smape", "energy_ratio", "rmse_relative")


def _rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)


def _smooth_truth(size: int = 64) -> np.ndarray:
    """A positive, structured float64 image at physical scale (≈ 1/(4π)·[0.3, 2])."""
    yy, xx = np.mgrid[0:size, 0:size] / size
    t = 0.08 * (
        0.3
        + np.stack(
            [np.sin(3 * xx) ** 2 + yy, 0.8 * np.cos(2 * yy) ** 2 + 0.5 * xx, 0.5 + 0.5 * xx * yy],
            axis=-1,
        )
    )
    t[size // 3 : 2 * size // 3, size // 3 : 2 * size // 3] *= 2.0
    return t


def _pair(seed: int, size: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A float32 reference and a test differing by 1–30 % per value, at physical scale."""
    rng = _rng(seed)
    r = (0.08 * (0.2 + rng.random((size, size, 3)))).astype(np.float32)
    sign = rng.choice([-1.0, 1.0], size=r.shape)
    x = (r * (1.0 + sign * rng.uniform(0.01, 0.3, size=r.shape))).astype(np.float32)
    return r, x


# --------------------------------------------------------------------------------------------
# Hand-computed values


@pytest.fixture
def tiny() -> tuple[np.ndarray, np.ndarray]:
    """Grey 2×2 images. Reference mean 0.5; the test differs at pixel (0,0) and (1,1)."""
    r = np.array(
        [[[0.5] * 3, [1.0] * 3], [[0.25] * 3, [0.25] * 3]],
        dtype=np.float32,
    )
    x = r.copy()
    x[0, 0] = 0.6
    x[1, 1] = 0.0
    return r, x


def test_pixelwise_hand_values(tiny):
    r, x = tiny
    # Per channel: pixel (0,0) differs by 0.1, pixel (1,1) by 0.25; 12 values in all.
    assert metrics.mae(r, x) == pytest.approx((3 * 0.1 + 3 * 0.25) / 12, rel=1e-6)
    assert metrics.mse(r, x) == pytest.approx((3 * 0.01 + 3 * 0.0625) / 12, rel=1e-6)
    assert metrics.rmse(r, x) == pytest.approx(math.sqrt(0.018125), rel=1e-6)
    assert metrics.rmse_relative(r, x) == pytest.approx(math.sqrt(0.018125) / 0.5, rel=1e-6)
    # Normalised by the mean 0.5: (0,0) is 1 → 1.2, (1,1) is 0.5 → 0.
    expected_relmse = (0.2**2 / (1.0 + 0.01) + 0.5**2 / (0.25 + 0.01)) / 4
    assert metrics.relmse(r, x) == pytest.approx(expected_relmse, rel=1e-6)
    assert metrics.smape(r, x) == pytest.approx((2 * 0.1 / 1.1 + 2.0) / 4, rel=1e-6)
    assert metrics.energy_ratio(r, x) == pytest.approx((6.0 + 0.3 - 0.75) / 6.0, rel=1e-6)


def test_smape_counts_zero_over_zero_as_zero():
    r = np.zeros((1, 2, 3))
    x = np.zeros((1, 2, 3))
    r[0, 0] = 1.0
    x[0, 0] = 3.0
    # Pixel (0,0): 2·2/4 = 1 per channel; pixel (0,1): both 0, counted as 0.
    assert metrics.smape(r, x) == pytest.approx(0.5, abs=F64_TOL)


def test_ssim_of_constant_images_is_the_luminance_term():
    r = np.full((12, 12, 3), 0.07)
    x = 2.0 * r
    # Normalised luminances 1 and 2, no variance: (2·1·2 + C1) / (1 + 4 + C1) · C2 / C2.
    c1 = (0.01 * 1.0) ** 2
    assert metrics.ssim(r, x) == pytest.approx((4.0 + c1) / (5.0 + c1), abs=F64_TOL)


def _ssim_brute_force(reference: np.ndarray, test: np.ndarray) -> float:
    """Wang et al.'s SSIM written out pixel by pixel with an explicit 11 × 11 window."""
    weights = np.array([0.2126, 0.7152, 0.0722])
    scale = reference.mean()
    yr = reference @ weights / scale
    yx = test @ weights / scale
    offsets = np.arange(-5, 6)
    w1 = np.exp(-0.5 * (offsets / 1.5) ** 2)
    window = np.outer(w1, w1) / np.outer(w1, w1).sum()
    # scipy's "reflect" border is numpy's "symmetric" padding (d c b a | a b c d).
    pr = np.pad(yr, 5, mode="symmetric")
    px = np.pad(yx, 5, mode="symmetric")
    c1, c2 = 0.01**2, 0.03**2
    values = []
    for i in range(yr.shape[0]):
        for j in range(yr.shape[1]):
            a = pr[i : i + 11, j : j + 11]
            b = px[i : i + 11, j : j + 11]
            mu_a = np.sum(window * a)
            mu_b = np.sum(window * b)
            var_a = np.sum(window * (a - mu_a) ** 2)
            var_b = np.sum(window * (b - mu_b) ** 2)
            cov = np.sum(window * (a - mu_a) * (b - mu_b))
            values.append(
                (2 * mu_a * mu_b + c1)
                * (2 * cov + c2)
                / ((mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2))
            )
    return float(np.mean(values))


def test_ssim_matches_a_brute_force_window():
    r, x = _pair(7, size=8)
    # Both evaluate the same sums; only the order of float64 operations differs.
    assert metrics.ssim(r, x) == pytest.approx(_ssim_brute_force(r, x), abs=1e-10)


def _cie_lightness(y: float) -> float:
    return 116.0 * y ** (1.0 / 3.0) - 16.0  # CIE 1976, valid for Y > 0.008856


def _delta_e00_neutral(l1: float, l2: float) -> float:
    """CIEDE2000 between two neutral colours: only the lightness term survives."""
    l_bar = 0.5 * (l1 + l2)
    s_l = 1.0 + 0.015 * (l_bar - 50.0) ** 2 / math.sqrt(20.0 + (l_bar - 50.0) ** 2)
    return abs(l2 - l1) / s_l


def test_delta_e2000_of_greys_by_hand():
    r = np.full((3, 3, 3), 0.05)
    x = 2.0 * r
    # The reference's mean luminance maps to Y = 0.18, so the test lands on Y = 0.36.
    expected = _delta_e00_neutral(_cie_lightness(0.18), _cie_lightness(0.36))
    mean, p95 = metrics.delta_e2000(r, x)
    assert mean == pytest.approx(expected, abs=DELTA_E_GREY_TOL)
    assert p95 == pytest.approx(expected, abs=DELTA_E_GREY_TOL)


def test_delta_e2000_p95_interpolates():
    r = np.full((1, 20, 3), 0.05)
    x = r.copy()
    x[0, 7] *= 2.0
    one = _delta_e00_neutral(_cie_lightness(0.18), _cie_lightness(0.36))
    mean, p95 = metrics.delta_e2000(r, x)
    assert mean == pytest.approx(one / 20, abs=DELTA_E_GREY_TOL)
    # 19 zeros then `one`: the 95th percentile sits at rank 0.95·19 = 18.05.
    assert p95 == pytest.approx(0.05 * one, abs=DELTA_E_GREY_TOL)


def test_flip_hdr_is_flip_on_the_normalised_images_with_the_documented_exposures():
    r, x = _pair(3, size=32)
    scale = r.astype(np.float64).mean()
    error_map, _, _ = flip_evaluator.evaluate(
        (r / scale).astype(np.float32),
        (x / scale).astype(np.float32),
        "HDR",
        applyMagma=False,
        parameters={
            "startExposure": -4.0,
            "stopExposure": 3.0,
            "numExposures": 8,
            "tonemapper": "ACES",
        },
    )
    assert metrics.flip_hdr(r, x) == pytest.approx(float(error_map.mean()), rel=FLIP_RTOL)


def _reinhard_srgb(image: np.ndarray, scale: float) -> np.ndarray:
    y = 0.18 * image.astype(np.float64) / scale
    linear = y / (1.0 + y)
    # IEC 61966-2-1 (sRGB) encoding, written out.
    encoded = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)
    return np.clip(encoded, 0.0, 1.0).astype(np.float32)


def test_flip_ldr_is_flip_on_the_documented_tone_map():
    r, x = _pair(4, size=32)
    scale = r.astype(np.float64).mean()
    error_map, _, _ = flip_evaluator.evaluate(
        _reinhard_srgb(r, scale), _reinhard_srgb(x, scale), "LDR", applyMagma=False
    )
    assert metrics.flip_ldr(r, x) == pytest.approx(float(error_map.mean()), rel=FLIP_RTOL)


def test_corrected_values_by_hand(tiny):
    r, x = tiny
    stderr = np.full(r.shape, 0.1, dtype=np.float32)
    assert metrics.mse_corrected(r, x, reference_stderr=stderr) == pytest.approx(
        0.018125 - 0.01, rel=1e-5
    )
    # One grey pixel at normalised r = 1, x = 1.5, s = 0.1: f = 1/1.01, f' = −2/1.01²,
    # f'' = 5.98/1.01³, d = 0.5.
    r1 = np.full((1, 1, 3), 2.0)
    x1 = np.full((1, 1, 3), 3.0)
    s1 = np.full((1, 1, 3), 0.2)
    expected = 0.25 / 1.01 - 0.01 * (1 / 1.01 + 2 * 0.5 * 2 / 1.01**2 + 0.5 * 0.25 * 5.98 / 1.01**3)
    assert metrics.relmse_corrected(r1, x1, reference_stderr=s1) == pytest.approx(
        expected, abs=F64_TOL
    )


def test_stderr_from_passes_by_hand():
    passes = np.stack([np.full((2, 2, 3), 1.0), np.full((2, 2, 3), 3.0)])
    # Sample standard deviation √2, over √K = √2.
    np.testing.assert_allclose(metrics.stderr_from_passes(passes), 1.0, atol=F64_TOL)


# --------------------------------------------------------------------------------------------
# Identity, scale invariance, masks


def test_identical_images():
    r, _ = _pair(1)
    values = metrics.compute_metrics(r, r)
    for key in ("relmse", "rmse", "mae", "smape", "flip_hdr", "flip_ldr"):
        assert values[key] == 0.0, key
    assert values["delta_e2000_mean"] == 0.0
    assert values["delta_e2000_p95"] == 0.0
    assert values["ssim"] == pytest.approx(1.0, abs=F64_TOL)
    assert values["energy_ratio"] == pytest.approx(1.0, abs=F64_TOL)


def _dimensionless(name: str, r: np.ndarray, x: np.ndarray) -> float:
    if name == "delta_e2000_mean":
        return metrics.delta_e2000(r, x)[0]
    if name == "delta_e2000_p95":
        return metrics.delta_e2000(r, x)[1]
    return getattr(metrics, name)(r, x)


@pytest.mark.parametrize(
    "name",
    [
        *PIXELWISE_DIMENSIONLESS,
        "ssim",
        "flip_hdr",
        "flip_ldr",
        "delta_e2000_mean",
        "delta_e2000_p95",
    ],
)
@pytest.mark.parametrize("k", [1.0 / (4.0 * math.pi), 7.77, 1234.5])
def test_scale_invariance(name, k):
    r, x = _pair(11)
    scaled = _dimensionless(name, (np.float32(k) * r), (np.float32(k) * x))
    rtol = FLIP_RTOL if name.startswith("flip") else SCALE_RTOL
    assert scaled == pytest.approx(_dimensionless(name, r, x), rel=rtol)


@settings(max_examples=30, deadline=None, database=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), k=st.floats(1e-4, 1e4))
def test_scale_invariance_pixelwise_property(seed, k):
    r, x = _pair(seed, size=6)
    for name in PIXELWISE_DIMENSIONLESS:
        scaled = _dimensionless(name, np.float32(k) * r, np.float32(k) * x)
        assert scaled == pytest.approx(_dimensionless(name, r, x), rel=SCALE_RTOL), name


@pytest.mark.parametrize("name", ["mae", "rmse", "relmse", "smape", "energy_ratio"])
def test_mask_selects_pixels(name):
    r, x = _pair(5, size=8)
    mask = np.zeros((8, 8), dtype=bool)
    mask[2:5, 1:7] = True
    cropped = getattr(metrics, name)(r[2:5, 1:7], x[2:5, 1:7])
    assert getattr(metrics, name)(r, x, mask=mask) == pytest.approx(cropped, rel=1e-12)


def test_mask_delta_e_selects_pixels():
    r, x = _pair(6, size=8)
    mask = np.zeros((8, 8), dtype=bool)
    mask[:4] = True
    cropped = metrics.delta_e2000(r[:4], x[:4])
    assert metrics.delta_e2000(r, x, mask=mask) == pytest.approx(cropped, rel=1e-12)


def test_windowed_metrics_average_over_the_mask():
    r, _ = _pair(8, size=64)
    x = r.copy()
    x[:, :8] *= 1.5
    far = np.zeros((64, 64), dtype=bool)
    far[:, 40:] = True  # 32 px from the change: beyond SSIM's radius 5 and FLIP's filters
    assert metrics.ssim(r, x, mask=far) == pytest.approx(1.0, abs=F64_TOL)
    assert metrics.ssim(r, x) < 0.99
    assert metrics.flip_hdr(r, x, mask=far) < 1e-6 < 0.01 < metrics.flip_hdr(r, x)
    everything = np.ones((64, 64), dtype=bool)
    assert metrics.flip_ldr(r, x, mask=everything) == metrics.flip_ldr(r, x)


def test_flip_handles_mostly_black_references():
    # Over half the frame black makes FLIP's automatic stop exposure infinite; fixed exposures
    # keep the evaluation defined.
    r, x = _pair(9, size=32)
    r[:, :20] = 0.0
    x[:, :20] = 0.0
    value = metrics.flip_hdr(r, x)
    assert 0.0 < value < 1.0


def test_flip_error_grows_with_the_error():
    r, _ = _pair(10, size=32)
    small = metrics.flip_hdr(r, 1.05 * r)
    large = metrics.flip_hdr(r, 1.5 * r)
    assert 0.0 < small < large <= 1.0
    assert 0.0 < metrics.flip_ldr(r, 1.05 * r) < metrics.flip_ldr(r, 1.5 * r) <= 1.0


def test_flip_system_exit_becomes_input_error(monkeypatch):
    def exits(*args, **kwargs):
        sys.exit(1)

    monkeypatch.setattr(flip_evaluator, "evaluate", exits)
    r, x = _pair(2)
    with pytest.raises(InputError, match="flip_evaluator rejected its arguments"):
        metrics.flip_hdr(r, x)
    with pytest.raises(ValueError):
        metrics.flip_ldr(r, x)


# --------------------------------------------------------------------------------------------
# Noise floors


def _passes(truth: np.ndarray, k: int, sigma: float, seed: int) -> np.ndarray:
    return truth[None] + sigma * _rng(seed).standard_normal((k, *truth.shape))


FLOOR_KEYS = (
    "relmse_floor",
    "rmse_floor",
    "mae_floor",
    "smape_floor",
    "ssim_floor",
    "flip_hdr_floor",
    "flip_ldr_floor",
    "delta_e2000_mean_floor",
    "delta_e2000_p95_floor",
)


@pytest.mark.parametrize("source", ["passes", "stderr"])
def test_floors_shrink_as_passes_grow(source):
    truth = _smooth_truth()
    floors = {}
    for k in (4, 16):
        passes = _passes(truth, k, sigma=0.02, seed=100 + k)
        if source == "passes":
            floors[k] = metrics.compute_floors(passes.mean(axis=0), reference_passes=passes)
        else:
            floors[k] = metrics.compute_floors(
                passes.mean(axis=0), reference_stderr=metrics.stderr_from_passes(passes)
            )
    assert set(floors[4]) == set(FLOOR_KEYS)
    for key in FLOOR_KEYS:
        if key == "ssim_floor":
            assert floors[16][key] > floors[4][key]
        else:
            assert floors[16][key] < floors[4][key], key
    # RMSE floor ∝ 1/√K: the ratio is 2. Each floor averages N = 64·64·3 squared noise values
    # (relative sd √(2/N), halved by the square root), so the ratio's relative sd is ≈ 1/√N,
    # and the 4-pass stderr estimate (3 degrees of freedom) adds √(2/(3N)) in the stderr case.
    n = truth.size
    tolerance = 4.0 * math.sqrt(1.0 / n + 2.0 / (3.0 * n))
    assert floors[4]["rmse_floor"] / floors[16]["rmse_floor"] == pytest.approx(2.0, rel=tolerance)


def test_rmse_floor_is_the_stderr():
    truth = _smooth_truth()
    k, sigma = 8, 0.01
    passes = _passes(truth, k, sigma, seed=3)
    expected = sigma / math.sqrt(k)
    from_passes = metrics.noise_floor("rmse", passes)
    from_stderr = metrics.noise_floor(
        "rmse", reference=passes.mean(axis=0), reference_stderr=np.full(truth.shape, expected)
    )
    # floor² is a mean of N squared noise values (relative sd ≤ √(2/N)) whose variance the
    # 8 passes only estimate (K − 1 = 7 degrees of freedom per value: relative sd √(2/(7N)));
    # the square root halves both. Four of those standard deviations.
    n = truth.size
    tolerance = 4.0 * 0.5 * math.sqrt(2.0 / n + 2.0 / (7.0 * n))
    assert from_passes == pytest.approx(expected, rel=tolerance)
    assert from_stderr == pytest.approx(expected, rel=tolerance)


# Relative agreement of each floor (of 1 − SSIM for SSIM) with the metric of the true image,
# at 0.3–11 % relative stderr (median 2.4 %, 16 passes). The estimators match to first order in
# the noise variance; the allowance covers their second-order terms (Jensen gaps of the
# nonlinear metrics, the SSIM model's ratio of expectations: measured 0.1–4.4 % low on this
# image) plus the sampling spread of one 64×64 draw of the reference.
FLOOR_VS_TRUTH_RTOL = 0.12


@pytest.mark.parametrize("source", ["passes", "stderr"])
def test_floors_predict_the_metric_of_a_perfect_image(source):
    truth = _smooth_truth()
    passes = _passes(truth, 16, sigma=0.008, seed=21)
    reference = passes.mean(axis=0)
    if source == "passes":
        floors = metrics.compute_floors(reference, reference_passes=passes)
    else:
        stderr = metrics.stderr_from_passes(passes)
        floors = metrics.compute_floors(reference, reference_stderr=stderr)
    actual = metrics.compute_metrics(reference, truth)
    for key in FLOOR_KEYS:
        name = key.removesuffix("_floor")
        if name == "ssim":
            assert 1.0 - floors[key] == pytest.approx(1.0 - actual[name], rel=FLOOR_VS_TRUTH_RTOL)
        else:
            assert floors[key] == pytest.approx(actual[name], rel=FLOOR_VS_TRUTH_RTOL), key


def test_floors_are_seeded():
    truth = _smooth_truth(32)
    passes = _passes(truth, 6, 0.01, seed=4)
    reference = passes.mean(axis=0)
    first = metrics.compute_floors(reference, reference_passes=passes, seed=5)
    again = metrics.compute_floors(reference, reference_passes=passes, seed=5)
    assert first == again
    single = metrics.noise_floor("flip_hdr", passes, reference=reference, seed=5)
    assert single == first["flip_hdr_floor"]


# --------------------------------------------------------------------------------------------
# Noise-corrected MSE-type values


def test_mse_corrected_recovers_a_known_bias():
    truth = _smooth_truth()
    bias, sigma = 0.004, 0.004  # stderr of the reference, radiance units
    reference = truth + sigma * _rng(31).standard_normal(truth.shape)
    test = truth + bias
    stderr = np.full(truth.shape, sigma)
    # Per value (b − n)² − σ² has mean b² and variance 4b²σ² + 2σ⁴ (Gaussian n).
    n = truth.size
    standard_error = math.sqrt((4 * bias**2 * sigma**2 + 2 * sigma**4) / n)
    corrected = metrics.mse_corrected(reference, test, reference_stderr=stderr)
    assert corrected == pytest.approx(bias**2, abs=4 * standard_error)
    # The uncorrected MSE is b² + σ², far outside that band.
    assert abs(metrics.mse(reference, test) - bias**2) > 20 * standard_error


def test_mse_corrected_with_stderr_estimated_from_passes():
    truth = _smooth_truth()
    k, sigma_pass, bias = 8, 0.01, 0.004
    passes = _passes(truth, k, sigma_pass, seed=41)
    sigma = sigma_pass / math.sqrt(k)
    stderr = metrics.stderr_from_passes(passes)
    corrected = metrics.mse_corrected(passes.mean(axis=0), truth + bias, reference_stderr=stderr)
    # As above, plus the variance of the estimated σ² (2σ⁴/(K − 1) per value).
    n = truth.size
    variance = 4 * bias**2 * sigma**2 + 2 * sigma**4 + 2 * sigma**4 / (k - 1)
    assert corrected == pytest.approx(bias**2, abs=4 * math.sqrt(variance / n))


def test_relmse_corrected_recovers_a_known_relative_bias():
    rng = _rng(51)
    size = 64
    # Truth in [0.8, 1.2] × 0.08 so that, normalised, t ≈ 1 and f(t) = 1/(t² + ε) ≈ 1.
    truth = 0.08 * rng.uniform(0.8, 1.2, (size, size, 3))
    bias_n, sigma_n = 0.02, 0.02  # bias and stderr in units of the mean
    scale = truth.mean()
    reference = truth + sigma_n * scale * rng.standard_normal(truth.shape)
    test = truth + bias_n * scale
    stderr = np.full(truth.shape, sigma_n * scale)
    target = metrics.relmse(truth, test)
    corrected = metrics.relmse_corrected(reference, test, reference_stderr=stderr)
    # Sampling: per value variance ≈ f²(4b²σ² + 2σ⁴) with f ≈ 1. Remainder of the second-order
    # expansion: O(σ⁴) per value, measured −2.2e-6 (4·10⁶ samples); allow 20σ⁴ = 3.2e-6.
    n = truth.size
    standard_error = math.sqrt((4 * bias_n**2 * sigma_n**2 + 2 * sigma_n**4) / n)
    assert corrected == pytest.approx(target, abs=4 * standard_error + 20 * sigma_n**4)
    assert abs(metrics.relmse(reference, test) - target) > 20 * standard_error


# --------------------------------------------------------------------------------------------
# compute_metrics


def test_compute_metrics_keys_and_types():
    truth = _smooth_truth(32)
    passes = _passes(truth, 4, 0.01, seed=61).astype(np.float32)
    reference = passes.mean(axis=0, dtype=np.float64).astype(np.float32)
    test = (1.1 * truth).astype(np.float32)
    plain = metrics.compute_metrics(reference, test)
    assert tuple(plain) == metrics.METRIC_KEYS
    assert plain["relmse_floor"] is None
    assert plain["relmse_corrected"] is None
    stderr = metrics.stderr_from_passes(passes)
    for noisy in (
        metrics.compute_metrics(reference, test, reference_stderr=stderr),
        metrics.compute_metrics(reference, test, reference_passes=passes),
    ):
        assert tuple(noisy) == metrics.METRIC_KEYS
        assert all(type(v) is float for v in noisy.values())
        assert noisy["relmse_corrected"] == pytest.approx(
            metrics.relmse_corrected(reference, test, reference_stderr=stderr), rel=1e-12
        )
    with_passes = metrics.compute_metrics(reference, test, reference_passes=passes)
    floors = metrics.compute_floors(reference, reference_passes=passes)
    assert with_passes["relmse_floor"] == floors["relmse_floor"]
    for key in metrics.METRIC_KEYS:
        if plain[key] is not None:
            assert plain[key] == with_passes[key], key


# --------------------------------------------------------------------------------------------
# Bad input

GOOD = np.full((4, 4, 3), 0.1)


def _with(value: float) -> np.ndarray:
    a = GOOD.copy()
    a[1, 2, 0] = value
    return a


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: metrics.relmse(GOOD, np.full((4, 5, 3), 0.1)), "differ in shape"),
        (lambda: metrics.relmse(GOOD[..., 0], GOOD[..., 0]), r"expected \(H, W, 3\)"),
        (lambda: metrics.mae(np.ones((4, 4, 4)), np.ones((4, 4, 4))), r"expected \(H, W, 3\)"),
        (lambda: metrics.mae(np.ones((0, 4, 3)), np.ones((0, 4, 3))), r"expected \(H, W, 3\)"),
        (lambda: metrics.ssim(GOOD, _with(np.nan)), "test image has 1 NaN/Inf"),
        (lambda: metrics.ssim(_with(np.inf), GOOD), "reference image has 1 NaN/Inf"),
        (lambda: metrics.mae(GOOD.astype(complex), GOOD), "dtype complex"),
        (lambda: metrics.mae(GOOD, GOOD, mask=np.ones((4, 3), bool)), "mask has shape"),
        (lambda: metrics.mae(GOOD, GOOD, mask=np.zeros((4, 4), bool)), "mask selects no"),
        (lambda: metrics.mae(GOOD, GOOD, mask=np.ones((4, 4))), "mask has dtype"),
        (lambda: metrics.relmse(0 * GOOD, GOOD), "reference mean over the mask is 0"),
        (lambda: metrics.flip_hdr(0 * GOOD, GOOD), "reference mean over the mask is 0"),
        (
            lambda: metrics.mse_corrected(GOOD, GOOD, reference_stderr=_with(-1.0)),
            "reference_stderr has negative",
        ),
        (
            lambda: metrics.relmse_corrected(GOOD, GOOD, reference_stderr=GOOD[:2]),
            "reference_stderr has shape",
        ),
        (lambda: metrics.noise_floor("rmse", GOOD[None]), "need K >= 2"),
        (lambda: metrics.noise_floor("rmse", GOOD), r"expected \(K, H, W, 3\)"),
        (
            lambda: metrics.noise_floor("rmse", np.stack([GOOD, _with(np.nan)])),
            "reference_passes has 1 NaN/Inf",
        ),
        (
            lambda: metrics.noise_floor("rmse", np.stack([GOOD, GOOD]), reference=GOOD[:2]),
            "reference_passes has images of shape",
        ),
        (lambda: metrics.noise_floor("energy_ratio", np.stack([GOOD, GOOD])), "no noise floor"),
        (lambda: metrics.noise_floor("rmse", reference=GOOD), "needs reference_passes or"),
        (lambda: metrics.noise_floor("rmse", reference_stderr=GOOD), "also needs the reference"),
        (lambda: metrics.noise_floor("rmse", np.stack([GOOD, GOOD]), n_draws=0), "n_draws"),
        (
            lambda: metrics.compute_metrics(GOOD, GOOD, reference_passes=np.stack([GOOD])),
            "need K >= 2",
        ),
        (
            lambda: metrics.flip_hdr(GOOD, GOOD, start_exposure=2.0, stop_exposure=1.0),
            "must be below stop exposure",
        ),
        (lambda: metrics.flip_hdr(GOOD, GOOD, num_exposures=1), "number of exposures >= 2"),
        (lambda: metrics.flip_hdr(GOOD, GOOD, start_exposure=-np.inf), "must be finite"),
        (lambda: metrics.flip_ldr(GOOD, GOOD, ppd=0.0), "pixels per degree must be positive"),
    ],
)
def test_bad_input_raises_input_error(call, message):
    with pytest.raises(InputError, match=message) as info:
        call()
    assert isinstance(info.value, ValueError)
    assert "\n" not in str(info.value)


# --------------------------------------------------------------------------------------------
# The default mask: the pixels that see the medium, as compare scores them


def _on_black(size: int = 32) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth disc on a black background: reference, a 10 %-too-bright test, the disc."""
    truth = _smooth_truth(size)
    y, x = np.mgrid[:size, :size]
    disc = (y - size / 2) ** 2 + (x - size / 2) ** 2 < (size / 3) ** 2
    reference = np.where(disc[..., None], truth, 0.0)
    return reference, 1.1 * reference, disc


def test_compute_metrics_defaults_to_the_medium_mask():
    reference, test, disc = _on_black()
    np.testing.assert_array_equal(metrics.medium_mask(reference, test), disc)
    auto = metrics.compute_metrics(reference, test)
    assert auto == metrics.compute_metrics(reference, test, mask=disc)
    every = metrics.compute_metrics(reference, test, mask=None)
    # Over the disc, relMSE ≈ 0.1² (ε is small against r²); the black background adds zeros.
    assert auto["relmse"] == pytest.approx(0.01, rel=0.05)
    assert every["relmse"] < auto["relmse"]
    assert every["ssim"] != auto["ssim"]
    floors_auto = metrics.compute_floors(reference, reference_stderr=0.01 * reference + 1e-6)
    floors_disc = metrics.compute_floors(
        reference, reference_stderr=0.01 * reference + 1e-6, mask=disc
    )
    assert floors_auto == floors_disc


def test_medium_mask_counts_any_non_zero_channel_of_any_image():
    a = np.zeros((2, 3, 3))
    b = np.zeros((2, 3, 3))
    a[0, 0, 2] = 1e-30
    b[1, 2, 0] = -0.5  # multiple − single can be negative
    expected = np.zeros((2, 3), bool)
    expected[0, 0] = expected[1, 2] = True
    np.testing.assert_array_equal(metrics.medium_mask(a, b), expected)
    with pytest.raises(InputError, match="no pixel sees the medium"):
        metrics.compute_metrics(np.zeros((2, 2, 3)), np.zeros((2, 2, 3)))
    with pytest.raises(InputError, match="mask must be"):
        metrics.compute_metrics(a + 1, b + 1, mask="everything")


def test_energy_ratio_stderr_is_the_spread_of_the_ratio_under_the_references_noise():
    """Draws of a reference with per-pixel noise shared by its three channels (one set of
    paths carries all three): the ratio's spread over the draws is the formula's σ."""
    rng = _rng(11)
    truth = _smooth_truth(24)
    test = 0.6 * truth
    stderr = 0.05 * truth
    draws = 400
    ratios = []
    for _ in range(draws):
        shared = rng.standard_normal(truth.shape[:2])[..., None]
        ratios.append(metrics.energy_ratio(truth + stderr * shared, test, mask=None))
    predicted = metrics.energy_ratio_stderr(truth, test, reference_stderr=stderr, mask=None)
    # The sample standard deviation of n draws has relative sd ≈ 1/√(2n) (3.5 % here); the
    # formula is first order in the noise (≈ 0.05²/√N relative, negligible). Four sd.
    assert np.std(ratios, ddof=1) == pytest.approx(predicted, rel=4 / math.sqrt(2 * draws))
    values = metrics.compute_metrics(truth, test, reference_stderr=stderr, mask=None)
    assert values["energy_ratio_stderr"] == pytest.approx(predicted, rel=F64_TOL)


def test_metric_library_versions_name_every_library():
    versions = metrics.metric_library_versions()
    assert set(versions) == set(metrics.METRIC_LIBRARIES)
    assert versions["numpy"] == np.__version__
    assert all(v and v != "not installed" for v in versions.values())
