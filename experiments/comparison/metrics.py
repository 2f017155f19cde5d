"""Image metrics for comparing an IVROM render with the Mitsuba path-traced reference.

Conventions shared by every function here:

* Images are HDR, linear-sRGB RGB arrays of shape ``(H, W, 3)``, radiance in the renderers'
  physical units (float32 in practice; computations run in float64). The reference comes first.
* ``mask`` is an optional boolean ``(H, W)`` array. Pixel-wise metrics use only the selected
  pixels; the windowed ones (SSIM, FLIP) filter the whole image and average their error map over
  the selected pixels, so pixels just outside the mask still feed their neighbourhoods. The
  single metrics take every pixel without one; :func:`compute_metrics` and
  :func:`compute_floors` default to ``mask="auto"``, :func:`medium_mask`: the pixels that see
  the medium, as ``ivrom compare`` scores them (the black background would dilute every mean).
* Radiances are small (unit irradiance gives ≈ 1/(4π)), so every dimensionless metric first
  divides *both* images by the reference's mean over the mask (all channels), and only then
  applies its fixed constants (ε, SSIM's C1/C2, FLIP's exposures, the LDR tone map, the ΔE
  exposure). Those metrics are therefore exactly invariant to a common scale ``k`` of both images.
  A reference whose mean over the mask is not positive is refused.
* The reference is the mean of K independent passes and comes with per-pixel standard errors
  (``reference_stderr``, the standard deviation of that mean) and optionally the passes
  themselves (``reference_passes``, shape ``(K, H, W, 3)``). :func:`noise_floor` estimates what
  each metric would read for a *perfect* test image, and :func:`mse_corrected` and
  :func:`relmse_corrected` remove the reference's own noise from the MSE-type values.

Bad input raises :class:`ivrom.errors.InputError` with a one-line message.
"""

from __future__ import annotations

import functools
import inspect
import math
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import colour
import numpy as np
from scipy import ndimage

from experiments.comparison.metric_registry import FLOOR_KEYS, METRIC_KEYS, METRICS
from ivrom.errors import InputError

# FLIP's bundled libgomp keeps idle threads spinning by default; on a busy machine they starve
# the numpy work between FLIP calls (the test suite ran 20× slower on 2 loaded cores). libgomp
# reads this once, when the package loads, so it is set before the import; a user's value wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import flip_evaluator

__all__ = [
    "DELTA_E_MEAN_LUMINANCE",
    "FLIP_NUM_EXPOSURES",
    "FLIP_START_EXPOSURE",
    "FLIP_STOP_EXPOSURE",
    "FLOOR_METRICS",
    "LDR_KEY",
    "MASK_CHANNEL",
    "METRIC_KEYS",
    "METRIC_LIBRARIES",
    "RELMSE_EPSILON",
    "SSIM_DYNAMIC_RANGE",
    "SSIM_SIGMA",
    "compute_floors",
    "compute_metrics",
    "delta_e2000",
    "energy_ratio",
    "energy_ratio_stderr",
    "flip_hdr",
    "flip_ldr",
    "mae",
    "medium_mask",
    "metric_library_versions",
    "mse",
    "mse_corrected",
    "noise_floor",
    "relmse",
    "relmse_corrected",
    "rmse",
    "rmse_relative",
    "smape",
    "ssim",
    "stderr_from_passes",
]

# ITU-R BT.709 luminance weights; they are also the Y row of the linear-sRGB → XYZ matrix.
LUMINANCE_WEIGHTS = np.array([0.2126, 0.7152, 0.0722])

# relMSE's regulariser, in units of the reference mean (applied after normalisation).
RELMSE_EPSILON = 0.01

# Wang et al. 2004 (SSIM): Gaussian window σ = 1.5 px truncated at 3.5σ, i.e. radius 5 (an
# 11 × 11 window, the paper's), K1 = 0.01, K2 = 0.03. The dynamic range is taken to be the
# reference's mean: after normalisation that mean is 1, so L = 1.
SSIM_SIGMA = 1.5
SSIM_TRUNCATE = 3.5
SSIM_K1 = 0.01
SSIM_K2 = 0.03
SSIM_DYNAMIC_RANGE = 1.0

# HDR-FLIP exposures, in stops applied to the normalised images (reference mean = 1): exposure c
# multiplies the image by 2**c before FLIP's tone mapper, so it brings luminance 2**-c (in units
# of the mean) to 1. −4 … +3 sweeps that point from 16× the mean down to 1/8 of it, one stop per
# step. Fixed rather than FLIP's automatic choice, which takes the reference's maximum (a noisy
# Monte Carlo outlier) and median luminance (near 0 when black background fills half the frame,
# which stretches the sweep over ~20 stops of darkness; for constant images the native code
# aborts the process).
FLIP_START_EXPOSURE = -4.0
FLIP_STOP_EXPOSURE = 3.0
FLIP_NUM_EXPOSURES = 8
FLIP_TONEMAPPER = "ACES"

# LDR tone map for LDR-FLIP: Reinhard et al. 2002 global operator with key a = 0.18, using the
# arithmetic mean over the mask in place of the log-average (which zero-radiance background
# makes undefined): y = a·x/m, then y/(1 + y) per channel, clipped to [0, 1], sRGB-encoded.
LDR_KEY = 0.18

# ΔE exposure: both images divided by one constant so the reference's mean luminance over the
# mask becomes Y = 0.18 (middle grey, L* ≈ 49.5). The mean rather than the maximum, because the
# maximum of a path-traced image is a noise outlier.
DELTA_E_MEAN_LUMINANCE = 0.18
_D65 = colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]

#: The channel of ``ivrom compare``'s EXRs that marks the pixels it scored (1; 0 elsewhere):
#: ``ivrom metrics --mask auto`` scores the same pixels. A layer of its own, so that readers
#: that group channels by layer (``mi.Bitmap``, tev) still see plain R, G, B at the root.
MASK_CHANNEL = "mask.Y"

#: The distributions whose code computes a metric (their versions go into ``metrics.json``):
#: NumPy and SciPy (every metric, SSIM's window), flip-evaluator (FLIP), colour-science (ΔE00,
#: the sRGB transfer function), OpenEXR (the files the metrics read and write).
METRIC_LIBRARIES = ("numpy", "scipy", "flip-evaluator", "colour-science", "OpenEXR")

DEFAULT_FLOOR_DRAWS = 8
DEFAULT_FLOOR_SEED = 0


# --------------------------------------------------------------------------------------------
# Validation


def _as_image(image: object, name: str) -> np.ndarray:
    """Check one image and return it as float64."""
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] == 0 or a.shape[1] == 0:
        raise InputError(f"{name} image has shape {a.shape}; expected (H, W, 3) with H, W >= 1")
    if a.dtype == np.bool_ or not (
        np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)
    ):
        raise InputError(f"{name} image has dtype {a.dtype}; expected real numbers")
    a = a.astype(np.float64)
    bad = int(np.count_nonzero(~np.isfinite(a)))
    if bad:
        raise InputError(f"{name} image has {bad} NaN/Inf values")
    return a


def _as_pair(reference: object, test: object) -> tuple[np.ndarray, np.ndarray]:
    r = _as_image(reference, "reference")
    x = _as_image(test, "test")
    if r.shape != x.shape:
        raise InputError(f"reference and test images differ in shape: {r.shape} vs {x.shape}")
    return r, x


def _as_mask(mask: object | None, shape: tuple[int, ...]) -> np.ndarray:
    """Return a boolean (H, W) mask; None selects every pixel."""
    if mask is None:
        return np.ones(shape[:2], dtype=bool)
    m = np.asarray(mask)
    if m.dtype != np.bool_:
        raise InputError(f"mask has dtype {m.dtype}; expected a boolean (H, W) array")
    if m.shape != shape[:2]:
        raise InputError(f"mask has shape {m.shape}; expected {shape[:2]} to match the images")
    if not m.any():
        raise InputError("mask selects no pixels")
    return m


def medium_mask(*images: np.ndarray) -> np.ndarray:
    """The pixels that see the medium: where any of the images is non-zero in any channel.

    The background is black in both renderers, so a pixel that is zero in every image sees no
    medium. ``ivrom compare`` scores ``medium_mask(IVROM's absorption image, the reference's
    multiple scattering)``; :func:`compute_metrics` without a mask scores
    ``medium_mask(reference, test)``, the same pixels wherever the test image is non-zero where
    IVROM's absorption image is (every IVROM model is).

    Parameters
    ----------
    *images : ndarray, shape (H, W, 3)
        One or more images of one shape.

    Returns
    -------
    ndarray of bool, shape (H, W)
    """
    if not images:
        raise InputError("medium_mask needs at least one image")
    arrays = [np.asarray(a) for a in images]
    if len({a.shape for a in arrays}) != 1 or arrays[0].ndim != 3:
        raise InputError(
            f"medium_mask needs (H, W, 3) images of one shape, got {[a.shape for a in arrays]}"
        )
    return np.logical_or.reduce([np.any(a != 0, axis=-1) for a in arrays])


def _resolve_mask(mask: object, *images: np.ndarray) -> np.ndarray:
    """``"auto"`` → :func:`medium_mask` of the images; ``None`` → every pixel; else checked."""
    if isinstance(mask, str):
        if mask != "auto":
            raise InputError(f"mask must be 'auto', None or a boolean array, got {mask!r}")
        mask = medium_mask(*images)
        if not mask.any():
            raise InputError("the images are black everywhere: no pixel sees the medium")
    return _as_mask(mask, images[0].shape)


def _as_stderr(stderr: object, shape: tuple[int, ...]) -> np.ndarray:
    s = _as_image(stderr, "reference_stderr")
    if s.shape != shape:
        raise InputError(f"reference_stderr has shape {s.shape}; expected {shape}")
    if (s < 0).any():
        raise InputError("reference_stderr has negative values")
    return s


def _as_passes(passes: object, shape: tuple[int, ...] | None) -> np.ndarray:
    p = np.asarray(passes)
    if p.ndim != 4 or p.shape[3] != 3 or min(p.shape[1:3], default=0) == 0:
        raise InputError(f"reference_passes has shape {p.shape}; expected (K, H, W, 3)")
    if p.shape[0] < 2:
        raise InputError(f"reference_passes holds {p.shape[0]} pass; need K >= 2")
    if shape is not None and p.shape[1:] != shape:
        raise InputError(f"reference_passes has images of shape {p.shape[1:]}; expected {shape}")
    if p.dtype == np.bool_ or not (
        np.issubdtype(p.dtype, np.integer) or np.issubdtype(p.dtype, np.floating)
    ):
        raise InputError(f"reference_passes has dtype {p.dtype}; expected real numbers")
    # Floating passes keep their dtype (K copies of a frame in float64 can be large); the
    # reductions below accumulate in float64.
    if not np.issubdtype(p.dtype, np.floating):
        p = p.astype(np.float64)
    bad = int(np.count_nonzero(~np.isfinite(p)))
    if bad:
        raise InputError(f"reference_passes has {bad} NaN/Inf values")
    return p


def _reference_mean(r: np.ndarray, m: np.ndarray) -> float:
    """Mean of the reference over the mask, all channels; the normalisation constant."""
    mean = float(r[m].mean())
    if not mean > 0.0:
        raise InputError(
            f"reference mean over the mask is {mean:g}; relative metrics need a positive one"
        )
    return mean


# --------------------------------------------------------------------------------------------
# The metrics. Each is one function of checked float64 arrays ``r``, ``x`` (H, W, 3), mask ``m``
# (H, W) and, for those that need it, the reference's stderr ``s`` (H, W, 3); ``@_metric`` makes
# it the public function of that name (which checks its arguments first) and registers it as
# the function of its records in experiments.comparison.metric_registry.

#: The function of each record of :data:`~experiments.comparison.metric_registry.METRICS` that has
#: one (filled by :func:`_metric`): the function on checked arrays, and which item of the tuple it
#: returns is the record's value (None: the value itself).
_FUNCTIONS: dict[str, tuple[Callable[..., Any], int | None]] = {}

_ARRAYS = ["r", "x", "m"]
_IMAGES = ("reference", "test")


def _public_signature(function: Callable[..., Any], takes_stderr: bool) -> inspect.Signature:
    """``(reference, test, *, [reference_stderr,] mask=None, **function's keyword options)``."""
    P = inspect.Parameter
    images = [P(name, P.POSITIONAL_OR_KEYWORD, annotation="np.ndarray") for name in _IMAGES]
    stderr = [P("reference_stderr", P.KEYWORD_ONLY, annotation="np.ndarray")] * takes_stderr
    mask = [P("mask", P.KEYWORD_ONLY, default=None, annotation="np.ndarray | None")]
    own = inspect.signature(function)
    options = [p for p in own.parameters.values() if p.kind is P.KEYWORD_ONLY]
    return own.replace(parameters=[*images, *stderr, *mask, *options])


def _metric(*keys: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Make ``function(r, x, m[, s], *, **options)`` on checked arrays a public metric.

    The public function takes ``(reference, test, *, mask=None, **options)``, and a required
    ``reference_stderr`` where ``function`` takes ``s``: it checks the images, the mask and the
    stderr (one-line :class:`~ivrom.errors.InputError`) and calls ``function`` on float64
    copies. ``function`` itself stays reachable as the public function's ``unchecked``, for
    the callers here whose arrays are checked already. ``keys`` registers it as the function of
    those records of the metric registry (two keys: the two items of the tuple it returns).
    """

    def decorate(function: Callable[..., Any]) -> Callable[..., Any]:
        positional = [
            p.name
            for p in inspect.signature(function).parameters.values()
            if p.kind is inspect.Parameter.POSITIONAL_OR_KEYWORD
        ]
        if positional not in (_ARRAYS, [*_ARRAYS, "s"]):
            raise TypeError(f"metric {function.__name__} must take (r, x, m) or (r, x, m, s)")
        takes_stderr = len(positional) == 4
        if takes_stderr:

            def public(reference, test, *, reference_stderr, mask=None, **options):
                r, x = _as_pair(reference, test)
                m = _as_mask(mask, r.shape)
                return function(r, x, m, _as_stderr(reference_stderr, r.shape), **options)

        else:

            def public(reference, test, *, mask=None, **options):
                r, x = _as_pair(reference, test)
                return function(r, x, _as_mask(mask, r.shape), **options)

        functools.update_wrapper(public, function)
        public.__signature__ = _public_signature(function, takes_stderr)
        public.unchecked = function
        for i, key in enumerate(keys):
            _FUNCTIONS[key] = (function, i if len(keys) > 1 else None)
        return public

    return decorate


@_metric()
def mse(r: np.ndarray, x: np.ndarray, m: np.ndarray) -> float:
    """Mean squared error over the masked pixels and all channels.

    Parameters
    ----------
    reference, test : ndarray, shape (H, W, 3)
        Linear-sRGB radiance.
    mask : ndarray of bool, shape (H, W), optional
        Pixels to use; all when omitted.

    Returns
    -------
    float
        In squared radiance units.
    """
    return float(np.mean((x[m] - r[m]) ** 2))


@_metric("mae")
def mae(r: np.ndarray, x: np.ndarray, m: np.ndarray) -> float:
    """Mean absolute error over the masked pixels and all channels.

    Parameters
    ----------
    reference, test : ndarray, shape (H, W, 3)
        Linear-sRGB radiance.
    mask : ndarray of bool, shape (H, W), optional
        Pixels to use; all when omitted.

    Returns
    -------
    float
        In radiance units.
    """
    return float(np.mean(np.abs(x[m] - r[m])))


@_metric("rmse")
def rmse(r: np.ndarray, x: np.ndarray, m: np.ndarray) -> float:
    """Root mean squared error over the masked pixels and all channels.

    Parameters
    ----------
    reference, test : ndarray, shape (H, W, 3)
        Linear-sRGB radiance.
    mask : ndarray of bool, shape (H, W), optional
        Pixels to use; all when omitted.

    Returns
    -------
    float
        In radiance units.
    """
    return math.sqrt(mse.unchecked(r, x, m))


@_metric()
def rmse_relative(r: np.ndarray, x: np.ndarray, m: np.ndarray) -> float:
    """RMSE divided by the reference's mean over the mask (all channels).

    Parameters
    ----------
    reference, test : ndarray, shape (H, W, 3)
        Linear-sRGB radiance.
    mask : ndarray of bool, shape (H, W), optional
        Pixels to use; all when omitted.

    Returns
    -------
    float
        Dimensionless, ≥ 0.
    """
    return rmse.unchecked(r, x, m) / _reference_mean(r, m)


@_metric("relmse")
def relmse(
    r: np.ndarray, x: np.ndarray, m: np.ndarray, *, epsilon: float = RELMSE_EPSILON
) -> float:
    """Relative MSE: mean over pixels and channels of ``(x − r)² / (r² + ε)``.

    Both images are first divided by the reference's mean over the mask, so ε is relative to
    that mean and the value is invariant to a common scale.

    Parameters
    ----------
    reference, test : ndarray, shape (H, W, 3)
        Linear-sRGB radiance.
    mask : ndarray of bool, shape (H, W), optional
        Pixels to use; all when omitted.
    epsilon : float
        Regulariser in normalised units (default 0.01).

    Returns
    -------
    float
        Dimensionless, ≥ 0.
    """
    # Rousselle et al. 2011 (relative MSE, "relMSE"), with ε in units of the reference mean.
    scale = _reference_mean(r, m)
    rn, xn = r[m] / scale, x[m] / scale
    return float(np.mean((xn - rn) ** 2 / (rn**2 + epsilon)))


@_metric("smape")
def smape(r: np.ndarray, x: np.ndarray, m: np.ndarray) -> float:
    """Symmetric mean absolute percentage error: mean of ``2|x − r| / (|x| + |r|)``.

    Terms where both values are 0 count as 0.

    Parameters
    ----------
    reference, test : ndarray, shape (H, W, 3)
        Linear-sRGB radiance.
    mask : ndarray of bool, shape (H, W), optional
        Pixels to use; all when omitted.

    Returns
    -------
    float
        Dimensionless, in [0, 2].
    """
    # Symmetric mean absolute percentage error (Makridakis 1993), range [0, 2].
    rm, xm = r[m], x[m]
    denom = np.abs(xm) + np.abs(rm)
    both_zero = denom == 0.0
    ratio = 2.0 * np.abs(xm - rm) / np.where(both_zero, 1.0, denom)
    return float(np.mean(np.where(both_zero, 0.0, ratio)))


@_metric("energy_ratio")
def energy_ratio(r: np.ndarray, x: np.ndarray, m: np.ndarray) -> float:
    """Total test radiance over total reference radiance, ``Σx / Σr`` (mask, all channels).

    Parameters
    ----------
    reference, test : ndarray, shape (H, W, 3)
        Linear-sRGB radiance.
    mask : ndarray of bool, shape (H, W), optional
        Pixels to sum; all when omitted.

    Returns
    -------
    float
        Dimensionless; 1 when the test conserves the reference's energy.
    """
    _reference_mean(r, m)
    return float(x[m].sum() / r[m].sum())


@_metric("energy_ratio_stderr")
def energy_ratio_stderr(r: np.ndarray, x: np.ndarray, m: np.ndarray, s: np.ndarray) -> float:
    """The standard error of :func:`energy_ratio` that the reference's noise gives it.

    ``σ_ρ = ρ · σ(Σr) / Σr`` to first order (the test image is deterministic), with the pixels
    independent and each pixel's three channels fully correlated (one set of paths carries all
    three), ``σ(Σr)² = Σ_pixels (Σ_c s_c)²``: an upper bound where the channels decorrelate.

    Parameters
    ----------
    reference, test : ndarray, shape (H, W, 3)
        Linear-sRGB radiance.
    reference_stderr : ndarray, shape (H, W, 3)
        Standard error of each reference pixel, radiance units.
    mask : ndarray of bool, shape (H, W), optional
        Pixels to sum; all when omitted.

    Returns
    -------
    float
        Dimensionless, in the units of the energy ratio.
    """
    # First-order propagation of the reference's noise through ρ = Σx / Σr (x is deterministic):
    # σ_ρ = ρ σ(Σr) / Σr. Pixels are independent estimates; a pixel's three channels come from
    # the same paths, so they are taken as fully correlated, σ(Σ_c r_c) = Σ_c s_c: an upper bound.
    total = float(r[m].sum())
    sigma_total = math.sqrt(float(np.sum(s[m].sum(axis=-1) ** 2)))
    return abs(energy_ratio.unchecked(r, x, m)) * sigma_total / total


def _ssim_window() -> np.ndarray:
    """The 1-D SSIM window: the Gaussian ``scipy.ndimage.gaussian_filter`` uses, radius 5."""
    radius = int(SSIM_TRUNCATE * SSIM_SIGMA + 0.5)
    offsets = np.arange(-radius, radius + 1, dtype=np.float64)
    w = np.exp(-0.5 * (offsets / SSIM_SIGMA) ** 2)
    return w / w.sum()


def _window_filter(a: np.ndarray, weights_1d: np.ndarray) -> np.ndarray:
    """Separable 2-D filter of an (H, W) array with ``reflect`` borders."""
    out = ndimage.correlate1d(a, weights_1d, axis=0, mode="reflect")
    return ndimage.correlate1d(out, weights_1d, axis=1, mode="reflect")


def _blur(a: np.ndarray) -> np.ndarray:
    """Gaussian-weighted local mean, SSIM's window."""
    return _window_filter(a, _ssim_window())


_SSIM_C1 = (SSIM_K1 * SSIM_DYNAMIC_RANGE) ** 2
_SSIM_C2 = (SSIM_K2 * SSIM_DYNAMIC_RANGE) ** 2


@_metric("ssim")
def ssim(r: np.ndarray, x: np.ndarray, m: np.ndarray) -> float:
    """Structural similarity of the Rec. 709 luminances, averaged over the mask.

    Luminance ``Y = 0.2126 R + 0.7152 G + 0.0722 B`` of both images divided by the reference's
    mean. Local statistics use a Gaussian window (σ = 1.5 px, radius 5, ``scipy.ndimage``
    ``reflect`` borders); ``C1 = (0.01 L)²``, ``C2 = (0.03 L)²`` with ``L = 1``, i.e. the dynamic
    range is taken to be the reference's mean. The SSIM map covers the whole image and is
    averaged over the masked pixels.

    Parameters
    ----------
    reference, test : ndarray, shape (H, W, 3)
        Linear-sRGB radiance.
    mask : ndarray of bool, shape (H, W), optional
        Pixels to average; all when omitted.

    Returns
    -------
    float
        Dimensionless, at most 1 (1 for identical images).
    """
    # Wang et al. 2004 (SSIM), eq. 13 with Gaussian-weighted local statistics.
    scale = _reference_mean(r, m)
    yr = (r @ LUMINANCE_WEIGHTS) / scale
    yx = (x @ LUMINANCE_WEIGHTS) / scale
    mu_r, mu_x = _blur(yr), _blur(yx)
    var_r = _blur(yr * yr) - mu_r * mu_r
    var_x = _blur(yx * yx) - mu_x * mu_x
    cov = _blur(yr * yx) - mu_r * mu_x
    c1, c2 = _SSIM_C1, _SSIM_C2
    ssim_map = ((2.0 * mu_r * mu_x + c1) * (2.0 * cov + c2)) / (
        (mu_r * mu_r + mu_x * mu_x + c1) * (var_r + var_x + c2)
    )
    return float(ssim_map[m].mean())


def _flip_map(reference: np.ndarray, test: np.ndarray, mode: str, parameters: dict) -> np.ndarray:
    """Run ``flip_evaluator`` and return its (H, W) error map.

    The package's Python layer calls ``sys.exit`` on bad arguments; that becomes an InputError.
    Its native layer calls ``exit()`` on some (start exposure above stop exposure), which cannot
    be caught, so callers validate those beforehand.
    """
    ref32 = np.ascontiguousarray(reference, dtype=np.float32)
    test32 = np.ascontiguousarray(test, dtype=np.float32)
    try:
        error_map, _, _ = flip_evaluator.evaluate(
            ref32,
            test32,
            mode,
            applyMagma=False,
            computeMeanError=False,
            parameters=dict(parameters),
        )
    except SystemExit as exc:
        raise InputError(f"flip_evaluator rejected its arguments (exit status {exc.code})") from exc
    return np.asarray(error_map, dtype=np.float64).reshape(reference.shape[:2])


def _flip_hdr_parameters(
    start_exposure: float, stop_exposure: float, num_exposures: int, ppd: float | None
) -> dict:
    if not (math.isfinite(start_exposure) and math.isfinite(stop_exposure)):
        raise InputError("FLIP exposures must be finite")
    if not start_exposure < stop_exposure:
        raise InputError(
            f"FLIP start exposure {start_exposure} must be below stop exposure {stop_exposure}"
        )
    # With one exposure and start < stop the native code divides by zero and reports 0 error.
    if int(num_exposures) != num_exposures or num_exposures < 2:
        raise InputError(f"FLIP needs an integer number of exposures >= 2, got {num_exposures}")
    parameters = {
        "startExposure": float(start_exposure),
        "stopExposure": float(stop_exposure),
        "numExposures": int(num_exposures),
        "tonemapper": FLIP_TONEMAPPER,
    }
    parameters.update(_flip_ppd(ppd))
    return parameters


def _flip_ppd(ppd: float | None) -> dict:
    if ppd is None:
        return {}
    if not (math.isfinite(ppd) and ppd > 0):
        raise InputError(f"FLIP pixels per degree must be positive, got {ppd}")
    return {"ppd": float(ppd)}


@_metric("flip_hdr")
def flip_hdr(
    r: np.ndarray,
    x: np.ndarray,
    m: np.ndarray,
    *,
    start_exposure: float = FLIP_START_EXPOSURE,
    stop_exposure: float = FLIP_STOP_EXPOSURE,
    num_exposures: int = FLIP_NUM_EXPOSURES,
    ppd: float | None = None,
) -> float:
    """Mean HDR-FLIP error over the mask.

    Both images are divided by the reference's mean and clamped at 0, then FLIP runs with the
    ACES tone mapper at ``num_exposures`` exposures evenly spaced from ``start_exposure`` to
    ``stop_exposure`` (stops: exposure c scales the normalised image by 2**c), fixed rather than
    derived from the reference's maximum and median.

    Parameters
    ----------
    reference, test : ndarray, shape (H, W, 3)
        Linear-sRGB radiance.
    mask : ndarray of bool, shape (H, W), optional
        Pixels to average the error map over; all when omitted.
    start_exposure, stop_exposure : float
        Exposure range in stops, start < stop (default −4 … +3).
    num_exposures : int
        Number of exposures, ≥ 2 (default 8, one per stop).
    ppd : float, optional
        Pixels per degree of visual angle; FLIP's default viewing conditions (≈ 67) if omitted.

    Returns
    -------
    float
        Dimensionless, in [0, 1].
    """
    # Andersson et al. 2021 (HDR-FLIP, "Visualizing errors in rendered high dynamic range images").
    parameters = _flip_hdr_parameters(start_exposure, stop_exposure, num_exposures, ppd)
    scale = _reference_mean(r, m)
    # FLIP takes non-negative HDR input; negatives only arise in synthetic noisy images.
    rn = np.maximum(r / scale, 0.0)
    xn = np.maximum(x / scale, 0.0)
    return float(_flip_map(rn, xn, "HDR", parameters)[m].mean())


def flip_hdr_map(
    reference: np.ndarray, test: np.ndarray, *, mask: np.ndarray | None = None
) -> np.ndarray:
    """Per-pixel HDR-FLIP error (H, W) in [0, 1], normalised and exposed as :func:`flip_hdr`
    (whose value is this map's mean over the mask); for error images in reports."""
    r, x = _as_pair(reference, test)
    m = _as_mask(mask, r.shape)
    scale = _reference_mean(r, m)
    parameters = _flip_hdr_parameters(
        FLIP_START_EXPOSURE, FLIP_STOP_EXPOSURE, FLIP_NUM_EXPOSURES, None
    )
    return _flip_map(np.maximum(r / scale, 0.0), np.maximum(x / scale, 0.0), "HDR", parameters)


def _tonemap_ldr(image: np.ndarray, scale: float) -> np.ndarray:
    """Reinhard global operator (key LDR_KEY) then the sRGB transfer function, in [0, 1]."""
    # Reinhard et al. 2002, eqs. 2–3, per channel; IEC 61966-2-1 (sRGB) encoding.
    y = np.maximum(LDR_KEY * image / scale, 0.0)
    linear = y / (1.0 + y)
    return np.clip(colour.models.eotf_inverse_sRGB(linear), 0.0, 1.0)


@_metric("flip_ldr")
def flip_ldr(r: np.ndarray, x: np.ndarray, m: np.ndarray, *, ppd: float | None = None) -> float:
    """Mean LDR-FLIP error over the mask, on tone-mapped images.

    Each image is divided by the reference's mean ``μ``, tone mapped per channel with Reinhard's
    global operator ``y = 0.18 x / μ``, ``y / (1 + y)``, clipped to [0, 1] and sRGB-encoded;
    FLIP then compares the two sRGB images.

    Parameters
    ----------
    reference, test : ndarray, shape (H, W, 3)
        Linear-sRGB radiance.
    mask : ndarray of bool, shape (H, W), optional
        Pixels to average the error map over; all when omitted.
    ppd : float, optional
        Pixels per degree of visual angle; FLIP's default viewing conditions (≈ 67) if omitted.

    Returns
    -------
    float
        Dimensionless, in [0, 1].
    """
    # Andersson et al. 2020 (LDR-FLIP, "FLIP: a difference evaluator for alternating images").
    parameters = _flip_ppd(ppd)
    scale = _reference_mean(r, m)
    error_map = _flip_map(_tonemap_ldr(r, scale), _tonemap_ldr(x, scale), "LDR", parameters)
    return float(error_map[m].mean())


@_metric("delta_e2000_mean", "delta_e2000_p95")
def delta_e2000(r: np.ndarray, x: np.ndarray, m: np.ndarray) -> tuple[float, float]:
    """CIEDE2000 colour difference per pixel: its mean and 95th percentile over the mask.

    Both images are divided by one constant chosen so the reference's mean Rec. 709 luminance
    over the mask becomes Y = 0.18, then converted linear sRGB → XYZ → CIE L*a*b* (D65
    whitepoint, white Y = 1 ↦ L* = 100) with colour-science.

    Parameters
    ----------
    reference, test : ndarray, shape (H, W, 3)
        Linear-sRGB radiance.
    mask : ndarray of bool, shape (H, W), optional
        Pixels to use; all when omitted.

    Returns
    -------
    mean, p95 : float
        ΔE00 units (≈ 1 is a just-noticeable difference); p95 by linear interpolation.
    """
    # Sharma et al. 2005 (CIEDE2000), via colour-science; CIE 15:2004 (XYZ → L*a*b*, D65).
    _reference_mean(r, m)
    y_mean = float((r[m] @ LUMINANCE_WEIGHTS).mean())
    if not y_mean > 0.0:
        raise InputError(f"reference mean luminance over the mask is {y_mean:g}; ΔE needs > 0")
    k = DELTA_E_MEAN_LUMINANCE / y_mean
    lab_r = colour.XYZ_to_Lab(colour.RGB_to_XYZ(r[m] * k, "sRGB"), _D65)
    lab_x = colour.XYZ_to_Lab(colour.RGB_to_XYZ(x[m] * k, "sRGB"), _D65)
    de = np.asarray(colour.delta_E(lab_r, lab_x, method="CIE 2000"), dtype=np.float64)
    return float(de.mean()), float(np.percentile(de, 95.0))


def metric_library_versions() -> dict[str, str]:
    """The installed version of each of :data:`METRIC_LIBRARIES`, by distribution name."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in METRIC_LIBRARIES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


# --------------------------------------------------------------------------------------------
# Reference noise


def _stderr(passes: np.ndarray) -> np.ndarray:
    return passes.std(axis=0, ddof=1, dtype=np.float64) / math.sqrt(passes.shape[0])


def stderr_from_passes(reference_passes: np.ndarray) -> np.ndarray:
    """Per-pixel standard error of the mean of K passes: ``std(passes, ddof=1) / √K``.

    Parameters
    ----------
    reference_passes : ndarray, shape (K, H, W, 3)
        K ≥ 2 independent renders of the reference, radiance.

    Returns
    -------
    ndarray, shape (H, W, 3), float64
        Radiance units; its square is an unbiased estimate of the variance of the mean.
    """
    return _stderr(_as_passes(reference_passes, None))


@_metric()
def mse_corrected(r: np.ndarray, x: np.ndarray, m: np.ndarray, s: np.ndarray) -> float:
    """MSE minus the reference's own noise: ``MSE − mean(stderr²)``.

    With reference ``r = t + n`` (truth ``t``, zero-mean noise of variance ``stderr²``,
    independent of the deterministic test ``x``), ``E[(x − r)²] = (x − t)² + stderr²``, so this is
    an unbiased estimate of the squared bias ``mean((x − t)²)``. It can come out negative when
    the bias is below the noise; it is not clipped, which would bias it.

    Parameters
    ----------
    reference, test : ndarray, shape (H, W, 3)
        Linear-sRGB radiance.
    reference_stderr : ndarray, shape (H, W, 3)
        Standard error of each reference pixel, radiance units.
    mask : ndarray of bool, shape (H, W), optional
        Pixels to use; all when omitted.

    Returns
    -------
    float
        Squared radiance units.
    """
    return mse.unchecked(r, x, m) - float(np.mean(s[m] ** 2))


@_metric("relmse_corrected")
def relmse_corrected(
    r: np.ndarray, x: np.ndarray, m: np.ndarray, s: np.ndarray, *, epsilon: float = RELMSE_EPSILON
) -> float:
    """relMSE with the reference's noise removed, to second order in the noise.

    In normalised units (both images and the stderr divided by the reference mean), with
    ``f(r) = 1/(r² + ε)``, ``d = x − r`` and ``s`` the stderr::

        relmse_corrected = mean(d² f(r) − s² [f(r) − 2 d f'(r) + ½ d² f''(r)])

    The leading term ``s² f(r)`` is the plain subtraction; the other two remove the bias that
    the noisy reference in the denominator adds (of order ``d s²``, as large as the plain
    correction's own error when the bias and the noise are comparable). The result estimates
    ``mean((x − t)² / (t² + ε))`` against the noiseless truth ``t`` with an error of order
    ``s⁴ f²``; it is not clipped at 0.

    Parameters
    ----------
    reference, test : ndarray, shape (H, W, 3)
        Linear-sRGB radiance.
    reference_stderr : ndarray, shape (H, W, 3)
        Standard error of each reference pixel, radiance units.
    mask : ndarray of bool, shape (H, W), optional
        Pixels to use; all when omitted.
    epsilon : float
        Regulariser in normalised units (default 0.01).

    Returns
    -------
    float
        Dimensionless.
    """
    scale = _reference_mean(r, m)
    rn, xn, sn = r[m] / scale, x[m] / scale, s[m] / scale
    d = xn - rn
    f = 1.0 / (rn**2 + epsilon)
    f1 = -2.0 * rn * f**2
    f2 = (6.0 * rn**2 - 2.0 * epsilon) * f**3
    # Second-order delta method: E[(d − n)² f(t + n)] = d² f + σ² (f − 2 d f' + ½ d² f'') + O(σ⁴);
    # the bracket, evaluated at the observed reference, is unbiased to the same order.
    noise = sn**2 * (f - 2.0 * d * f1 + 0.5 * d**2 * f2)
    return float(np.mean(d**2 * f - noise))


def _noise_fields(
    reference: np.ndarray,
    passes: np.ndarray | None,
    stderr: np.ndarray | None,
    n_draws: int,
    seed: int,
) -> Iterator[np.ndarray]:
    """Yield ``n_draws`` synthetic noise images with the reference mean's noise statistics."""
    rng = np.random.default_rng(seed)
    if passes is not None:
        k = passes.shape[0]
        a = k // 2
        b = k - a
        # Split-half: mean(A) − mean(B) has variance σ²(1/a + 1/b) = σ² K/(ab) per pixel, so
        # √(ab)/K times it has σ²/K, the variance of the K-pass mean, with the passes' own
        # spatial and cross-channel correlations. It is uncorrelated with the full mean.
        c = math.sqrt(a * b) / k
        for _ in range(n_draws):
            order = rng.permutation(k)
            half_a = passes[order[:a]].mean(axis=0, dtype=np.float64)
            half_b = passes[order[a:]].mean(axis=0, dtype=np.float64)
            yield c * (half_a - half_b)
    else:
        for _ in range(n_draws):
            yield stderr * rng.standard_normal(reference.shape)


def _ssim_floor(
    r: np.ndarray, m: np.ndarray, passes: np.ndarray | None, stderr: np.ndarray | None
) -> float:
    """Expected SSIM of the noisy reference ``R = t + n`` against the noiseless ``t``.

    A synthetic ``R + η`` shares ``R``'s own noise pattern, which SSIM's covariance term reads
    as structure, so draws overstate the floor badly; this uses SSIM's local statistics instead.
    With ``v_win`` the expected windowed variance of the noise and ``v_mean`` the expected square
    of its windowed mean, ``R``'s windowed variance is ``var_t + v_win`` and its covariance with
    ``t`` is ``var_t``, so the structure term is ``(2 var_t + C2) / (2 var_t + v_win + C2)`` with
    ``var_t = max(var_R − v_win, 0)``, and the luminance term is ``1 − v_mean / (2 μ² + C1)``.
    """
    scale = _reference_mean(r, m)
    y = (r @ LUMINANCE_WEIGHTS) / scale
    if passes is not None:
        # Residuals of the passes' luminance about their mean: Σ d_k d_kᵀ / (K (K − 1)) is an
        # unbiased estimate of the covariance of the mean, spatial and cross-channel included.
        k = passes.shape[0]
        lum = np.stack([frame @ LUMINANCE_WEIGHTS for frame in passes]) / scale
        resid = lum - lum.mean(axis=0)
        norm = 1.0 / (k * (k - 1))
        noise_var = norm * np.sum(resid**2, axis=0)
        v_mean = norm * sum(_blur(d) ** 2 for d in resid)
    else:
        # Independent channels and pixels: Var(Y) = Σ w_c² s_c², E[(Σ w n)²] = Σ w² s².
        noise_var = (stderr / scale) ** 2 @ LUMINANCE_WEIGHTS**2
        v_mean = _window_filter(noise_var, _ssim_window() ** 2)
    v_win = _blur(noise_var) - v_mean
    mu = _blur(y)
    var_t = np.maximum(_blur(y * y) - mu * mu - v_win, 0.0)
    luminance_term = 1.0 - v_mean / (2.0 * mu * mu + _SSIM_C1)
    structure_term = (2.0 * var_t + _SSIM_C2) / (2.0 * var_t + v_win + _SSIM_C2)
    return float((luminance_term * structure_term)[m].mean())


#: The noise floors :func:`noise_floor` accepts: the registry's metrics with a floor, and the
#: two public metrics here that ``metrics.json`` does not report (their floors are drawn).
#: energy_ratio has none: a perfect image's ratio is 1 in expectation, and the reference's noise
#: shows as a spread around it, not as an offset.
FLOOR_METRICS = (*FLOOR_KEYS, "mse", "rmse_relative")

#: The floors estimated in closed form rather than by draws (``"modelled"`` in the registry).
_MODELLED_FLOORS = {"ssim": _ssim_floor}


def _drawn_functions(names: Sequence[str], epsilon: float) -> dict[Callable, list]:
    """The functions of (r, x, m) the draws evaluate for ``names``, each once: ``{function:
    [(name, item of its tuple or None), ...]}`` (ΔE's mean and p95 share one evaluation)."""
    unreported = {"mse": mse.unchecked, "rmse_relative": rmse_relative.unchecked}
    groups: dict[Callable, list] = {}
    for name in names:
        if name in _MODELLED_FLOORS:
            continue
        if name == "relmse":
            function, item = functools.partial(relmse.unchecked, epsilon=epsilon), None
        elif name in unreported:
            function, item = unreported[name], None
        else:
            function, item = _FUNCTIONS[name]
        groups.setdefault(function, []).append((name, item))
    return groups


def _floors(
    names: tuple[str, ...],
    reference: object | None,
    reference_passes: object | None,
    reference_stderr: object | None,
    mask: object | None,
    n_draws: int,
    seed: int,
    epsilon: float,
) -> dict[str, float]:
    unknown = [n for n in names if n not in FLOOR_METRICS]
    if unknown:
        raise InputError(f"no noise floor for {unknown[0]!r}; known: {', '.join(FLOOR_METRICS)}")
    if int(n_draws) != n_draws or n_draws < 1:
        raise InputError(f"n_draws must be a positive integer, got {n_draws}")
    passes = None
    stderr = None
    given = None if reference is None else _as_image(reference, "reference")
    if reference_passes is not None:
        passes = _as_passes(reference_passes, None if given is None else given.shape)
        r = passes.mean(axis=0, dtype=np.float64) if given is None else given
    elif reference_stderr is not None:
        if given is None:
            raise InputError("a noise floor from reference_stderr also needs the reference image")
        r = given
        stderr = _as_stderr(reference_stderr, r.shape)
    else:
        raise InputError("a noise floor needs reference_passes or reference_stderr")
    m = _as_mask(mask, r.shape)
    _reference_mean(r, m)
    groups = _drawn_functions(names, epsilon)
    sums: dict[Callable, np.ndarray] = {}
    for eta in _noise_fields(r, passes, stderr, int(n_draws), seed):
        x = r + eta
        for function in groups:
            sums[function] = sums.get(function, 0.0) + np.asarray(
                function(r, x, m), dtype=np.float64
            )
    means: dict[str, Any] = {}
    for function, members in groups.items():
        mean = sums[function] / n_draws
        for name, item in members:
            means[name] = mean if item is None else mean[item]
    for name in names:
        if name in _MODELLED_FLOORS:
            means[name] = _MODELLED_FLOORS[name](r, m, passes, stderr)
    return {name: float(means[name]) for name in names}


def noise_floor(
    metric: str,
    reference_passes: np.ndarray | None = None,
    *,
    reference: np.ndarray | None = None,
    reference_stderr: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    n_draws: int = DEFAULT_FLOOR_DRAWS,
    seed: int = DEFAULT_FLOOR_SEED,
    epsilon: float = RELMSE_EPSILON,
) -> float:
    """The value ``metric`` would take for a perfect test image, given the reference's noise.

    The floor is ``E_η[metric(R, R + η)]``: the reference ``R`` against a synthetic image that
    differs from it only by noise ``η`` with the statistics of ``R``'s own error, averaged over
    ``n_draws`` seeded draws. For MSE this is exactly ``mean(stderr²)`` in expectation; the
    others follow the same noise through their nonlinearity. It stands in for the target,
    ``E[metric(t + n, t)]`` with ``t`` the unknown truth: the two agree to first order in the
    noise variance (the synthetic pair's difference has the right distribution, and the level of
    ``R`` replaces that of ``t``). relMSE's floor misses the second-order term ``s⁴ f''`` and so
    reads low where the relative stderr is large (≈ 5 % low in a synthetic test whose relative
    stderr reaches 20 %).

    SSIM is the exception: ``R`` and ``R + η`` share ``R``'s noise, which SSIM's covariance term
    counts as matching structure, so draws would put its floor far too close to 1. Its floor is
    computed in closed form from ``R``'s local statistics and the noise's windowed variance
    (see ``_ssim_floor``); ``n_draws`` and ``seed`` do not affect it.

    * From passes (preferred): split-half. Each draw shuffles the K passes, splits them into
      halves A (⌊K/2⌋ passes) and B (the rest), and takes ``η = √(ab)/K · (mean_A − mean_B)``,
      whose per-pixel covariance equals that of the K-pass mean (σ²/K) and which keeps the
      noise's real spatial and cross-channel correlations and, being a mean of K/2 passes, a
      near-Gaussian shape like the mean's. ``R`` defaults to the mean of the passes.
    * From ``reference_stderr`` only: ``η ~ N(0, stderr²)`` independently per pixel and channel.
      This ignores the correlation of path-tracing noise across channels, which matters for the
      luminance- and colour-based metrics.

    Floors shrink as K grows (as 1/K for MSE and relMSE, 1/√K for RMSE and MAE). For SSIM the
    floor is a ceiling:
    the best value a perfect image can reach.

    Parameters
    ----------
    metric : str
        One of :data:`FLOOR_METRICS`.
    reference_passes : ndarray, shape (K, H, W, 3), optional
        K ≥ 2 independent passes of the reference, radiance.
    reference : ndarray, shape (H, W, 3), optional
        The reference; required with ``reference_stderr``, defaults to the passes' mean.
    reference_stderr : ndarray, shape (H, W, 3), optional
        Per-pixel standard error of the reference, radiance; used when no passes are given.
    mask : ndarray of bool, shape (H, W), optional
        Pixels to use; all when omitted.
    n_draws : int
        Number of synthetic images averaged (default 8).
    seed : int
        Seed of the ``numpy.random.Generator`` that draws the splits or the Gaussian noise.
    epsilon : float
        relMSE regulariser in normalised units.

    Returns
    -------
    float
        In the metric's units.
    """
    return _floors(
        (metric,), reference, reference_passes, reference_stderr, mask, n_draws, seed, epsilon
    )[metric]


def compute_floors(
    reference: np.ndarray,
    *,
    reference_stderr: np.ndarray | None = None,
    reference_passes: np.ndarray | None = None,
    mask: np.ndarray | str | None = "auto",
    n_draws: int = DEFAULT_FLOOR_DRAWS,
    seed: int = DEFAULT_FLOOR_SEED,
) -> dict[str, float]:
    """Noise floors of the :func:`compute_metrics` metrics, from one shared set of draws.

    See :func:`noise_floor` for the estimator; passes are used when given, else the stderr.
    The metrics with a floor are those of
    :data:`~experiments.comparison.metric_registry.FLOOR_KEYS`; ``energy_ratio`` (1 for a perfect
    image in expectation) and the values about the reference's noise (``relmse_floor``,
    ``relmse_corrected``, ``energy_ratio_stderr``) have none.

    Parameters
    ----------
    reference : ndarray, shape (H, W, 3)
        The reference, radiance.
    reference_stderr : ndarray, shape (H, W, 3), optional
        Per-pixel standard error of the reference.
    reference_passes : ndarray, shape (K, H, W, 3), optional
        K ≥ 2 independent passes of the reference.
    mask : ndarray of bool, shape (H, W), ``"auto"`` or None
        Pixels to use: ``"auto"`` (default) :func:`medium_mask` of the reference (its non-zero
        pixels), None every pixel.
    n_draws : int
        Number of synthetic images averaged.
    seed : int
        Seed of the noise draws.

    Returns
    -------
    dict
        ``{name + "_floor": float}`` for each name of ``FLOOR_KEYS`` (relmse, rmse, mae, smape,
        ssim, flip_hdr, flip_ldr, delta_e2000_mean and delta_e2000_p95), in that order.
    """
    mask = _resolve_mask(mask, _as_image(reference, "reference"))
    floors = _floors(
        FLOOR_KEYS,
        reference,
        reference_passes,
        reference_stderr,
        mask,
        n_draws,
        seed,
        RELMSE_EPSILON,
    )
    return {f"{name}_floor": value for name, value in floors.items()}


def compute_metrics(
    reference: np.ndarray,
    test: np.ndarray,
    *,
    reference_stderr: np.ndarray | None = None,
    reference_passes: np.ndarray | None = None,
    mask: np.ndarray | str | None = "auto",
    floor_draws: int = DEFAULT_FLOOR_DRAWS,
    floor_seed: int = DEFAULT_FLOOR_SEED,
) -> dict[str, float | None]:
    """Every metric of a test image against the reference, keyed as in :data:`METRIC_KEYS`.

    ``relmse_floor`` is :func:`noise_floor` for relMSE (from the passes when given, else from the
    stderr); ``relmse_corrected`` is :func:`relmse_corrected` and ``energy_ratio_stderr``
    :func:`energy_ratio_stderr` with the given stderr, else the one computed from the passes.
    All three are None when neither is given.

    By default the metrics are averaged over :func:`medium_mask` ``(reference, test)``: the
    pixels that see the medium, as ``ivrom compare`` scores them.

    Parameters
    ----------
    reference, test : ndarray, shape (H, W, 3)
        Linear-sRGB radiance.
    reference_stderr : ndarray, shape (H, W, 3), optional
        Per-pixel standard error of the reference.
    reference_passes : ndarray, shape (K, H, W, 3), optional
        K ≥ 2 independent passes of the reference.
    mask : ndarray of bool, shape (H, W), ``"auto"`` or None
        Pixels to use: ``"auto"`` (default) :func:`medium_mask` of the two images, None every
        pixel.
    floor_draws, floor_seed : int
        Draws and seed of the relMSE noise floor.

    Returns
    -------
    dict
        ``relmse, relmse_floor, relmse_corrected`` (dimensionless), ``rmse, mae`` (radiance),
        ``smape, ssim, flip_hdr, flip_ldr`` (dimensionless), ``delta_e2000_mean,
        delta_e2000_p95`` (ΔE00), ``energy_ratio, energy_ratio_stderr`` (dimensionless).
    """
    r, x = _as_pair(reference, test)
    m = _resolve_mask(mask, r, x)
    _reference_mean(r, m)
    stderr = None
    if reference_stderr is not None:
        stderr = _as_stderr(reference_stderr, r.shape)
    passes = None if reference_passes is None else _as_passes(reference_passes, r.shape)
    if stderr is None and passes is not None:
        stderr = _stderr(passes)
    values: dict[str, float | None] = {}
    # One evaluation per function: ΔE's mean and p95 are the two items of one result.
    results: dict[Callable, Any] = {}
    for record in METRICS:
        if record.needs_stderr and stderr is None:
            values[record.key] = None
        elif record.floor_of is not None:
            floor_of = record.floor_of
            floors = _floors(
                (floor_of,), r, passes, stderr, m, floor_draws, floor_seed, RELMSE_EPSILON
            )
            values[record.key] = floors[floor_of]
        else:
            function, item = _FUNCTIONS[record.key]
            if function not in results:
                args = (r, x, m, stderr) if record.needs_stderr else (r, x, m)
                results[function] = function(*args)
            value = results[function]
            values[record.key] = value if item is None else value[item]
    return values


def _check_registry() -> None:
    """Every record of the metric registry has exactly one way to be computed here, and needs the
    stderr exactly where its function takes it (checked once, at import)."""
    for record in METRICS:
        registered = record.key in _FUNCTIONS
        if registered == (record.floor_of is not None):
            raise RuntimeError(
                f"metric {record.key!r} needs one function in experiments.comparison.metrics "
                "(@_metric) or a floor_of, not both or neither"
            )
        if registered:
            function = _FUNCTIONS[record.key][0]
            takes_stderr = "s" in inspect.signature(function).parameters
            if takes_stderr != record.needs_stderr:
                raise RuntimeError(
                    f"metric {record.key!r}: needs_stderr disagrees with its function"
                )
        if record.floor == "modelled" and record.key not in _MODELLED_FLOORS:
            raise RuntimeError(f"metric {record.key!r}: a modelled floor needs its closed form")
    extra = sorted(set(_FUNCTIONS) - {record.key for record in METRICS})
    if extra:
        raise RuntimeError(
            f"experiments.comparison.metrics registers {extra[0]!r}, which has no record"
        )


_check_registry()
