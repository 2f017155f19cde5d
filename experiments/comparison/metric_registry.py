"""What each metric of ``ivrom compare`` is, written once: one :class:`Metric` record per key.

Everything that reads a metric by name reads it here:
:func:`experiments.comparison.metrics.compute_metrics` (which key, in which order, which need the
reference's stderr, which is whose noise floor), :mod:`experiments.comparison.verdict`
(which way is better), :mod:`experiments.checks.regress` (the tolerance rule of each checked
metric), :mod:`experiments.comparison.report` (the table's columns) and the JSON Schema of
``metrics.json`` (:mod:`experiments.comparison.metrics_schema`: type, range, nullability). How a
metric is computed is its function in :mod:`experiments.comparison.metrics`, registered under
the record's key there.

This module imports nothing beyond the standard library, so that reading a record costs nothing.

Adding a metric: one record below, and its function in :mod:`experiments.comparison.metrics`
decorated with ``@_metric("KEY")`` (docs/design.md §9 shows the whole diff).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = [
    "ARROWS",
    "CHECKED_METRICS",
    "FLOOR_KEYS",
    "METRICS",
    "METRIC_KEYS",
    "SCORES",
    "SEED_NOISE",
    "Direction",
    "Floor",
    "Metric",
    "Tolerance",
    "badness",
    "metric",
]

#: Which way is better: ``"lower"``, ``"higher"`` or ``"one"`` (closest to 1).
Direction = Literal["lower", "higher", "one"]
#: How a metric's noise floor (its value for a perfect image, given the reference's noise) is
#: estimated: ``"drawn"``, the mean of the metric over synthetic noisy copies of the reference
#: (:func:`experiments.comparison.metrics.noise_floor`); ``"modelled"``, in closed form from the
#: noise's windowed statistics (SSIM, whose covariance term would read shared noise as structure).
Floor = Literal["drawn", "modelled"]

#: The report's sign for each direction.
ARROWS: dict[str, str] = {"lower": "↓", "higher": "↑", "one": "→ 1"}


@dataclass(frozen=True)
class Tolerance:
    """How far a metric may move from its ``ivrom regress`` baseline before the check fails:
    ``|new − baseline| > max(k·σ, rtol·|baseline|, atol)``, in either direction.

    Attributes
    ----------
    k : float
        Allowed change in units of σ, the metric's standard deviation over the K reference seeds.
    rtol : float
        Allowed change relative to the baseline value (the floor when σ is tiny).
    atol : float
        Absolute floor, for values at or near 0.
    """

    k: float
    rtol: float
    atol: float

    def limit(self, sigma: float, baseline: float) -> float:
        """``max(k·σ, rtol·|baseline|, atol)``."""
        return max(self.k * sigma, self.rtol * abs(baseline), self.atol)


# Why these numbers. At check time the references are those of the baseline (same seeds, same
# variant: bit-identical) and IVROM is deterministic, so with unchanged code every value is
# reproduced exactly and a change of IVROM moves a metric by exactly its effect, without noise.
# σ, the spread of a metric over K references that differ only in their seeds, is how much the
# metric moves with reference noise alone: a change below k·σ is one that re-rendering the
# reference with another seed could fake, so it is not called real. σ is measured per case, row
# and metric, so each limit already scales with that metric's own variance.
#
# k = 4 for every metric. Each one averages a per-pixel (or per-window) error over the 200–400
# masked pixels of a default case, or is a ratio of such sums (energy), or a percentile of those
# per-pixel values (ΔE p95): close to Gaussian over seeds. Measured over 16 seeds on the default
# suite's scenes (15 rows), the median excess kurtosis of every metric lies between −0.8 and
# +0.5, inside what 16 Gaussian draws give (−1.3 … +1.6 for 95 % of them; one SSIM row reached
# 5): no heavy tails, the percentile included, so one k serves all.
#
# Where the reference itself changes (a Mitsuba or DrJit upgrade, another variant: fresh noise),
# the difference of two K-seed means has standard deviation σ·√(2/K), and σ comes from K − 1
# degrees of freedom (a 4-seed σ was as low as 0.06 of the 16-seed one). In the same measurement,
# baseline and check from disjoint groups of 4 seeds flagged 0–4 % of the checks per metric at
# k = 4 (0–2 % at k = 6): expect a few flags then, review them, and --update. A larger k would
# cost sensitivity: ivrom.w_indirect = 1.5 moves ΔE p95 and SMAPE of every row it changes by at
# least 4σ and 5σ, SSIM by 8σ, and the other eight metrics by at least 20σ.
#
# rtol = 1e-6: only binds when σ is tiny (e.g. an all-black row, where some metrics are exact
# constants). Reordering float32 arithmetic moves an image by ~1e-7 relative, and a metric that is a
# mean over many pixels by less, so 1e-6 absorbs rounding while anything larger than that is a
# real change of an exactly reproducible value. atol = 1e-9 does the same for values at 0.
SEED_NOISE = Tolerance(k=4.0, rtol=1e-6, atol=1e-9)


@dataclass(frozen=True)
class Metric:
    """One metric of ``metrics.json``: its key and everything the readers of that key need.

    Attributes
    ----------
    key : str
        The key in ``metrics.json``'s ``metrics``, in
        :func:`~experiments.comparison.metrics.compute_metrics`'s result and in the regression
        baselines; also the name of the function in
        :mod:`experiments.comparison.metrics` that computes it, where there is one of that name.
    title : str
        How the report and the verdict name it.
    unit : str
        ``"dimensionless"``, ``"radiance"`` (the renderers' physical units) or ``"ΔE00"``.
    direction : Direction or None
        Which way is better; None for a value that describes the reference's noise rather than
        the test image (a floor, a standard error): it is never ranked or checked.
    minimum, maximum : float or None
        The metric's range, where it has one (the schema refuses values outside it).
    floor : Floor or None
        How its noise floor is estimated (:func:`~experiments.comparison.metrics.compute_floors`
        returns ``KEY_floor`` for each metric with one); None: no floor.
    tolerance : Tolerance or None
        ``ivrom regress``'s rule for it; None: not checked (every ranked metric is).
    needs_stderr : bool
        Computed only from the reference's standard error (None without one).
    floor_of : str or None
        This value *is* the noise floor of that metric, reported beside it.
    fmt : str
        The report table's format of its values.
    """

    key: str
    title: str
    unit: str
    direction: Direction | None = None
    minimum: float | None = None
    maximum: float | None = None
    floor: Floor | None = None
    tolerance: Tolerance | None = None
    needs_stderr: bool = False
    floor_of: str | None = None
    fmt: str = "{:.3f}"

    @property
    def column(self) -> str:
        """The report table's heading: the title, which way is better, and ``(ceiling)`` where
        the floor of a higher-is-better metric bounds it from above."""
        ceiling = " (ceiling)" if self.floor is not None and self.direction == "higher" else ""
        return f"{self.title} {ARROWS[self.direction]}{ceiling}" if self.direction else self.title

    @property
    def floor_word(self) -> str:
        """``"ceiling"`` for a higher-is-better metric's floor (the best a perfect image
        reaches), else ``"floor"``."""
        return "ceiling" if self.direction == "higher" else "floor"


#: Every metric of ``metrics.json``, in its order (the report's columns follow it).
METRICS: tuple[Metric, ...] = (
    Metric(
        "relmse",
        "relMSE",
        "dimensionless",
        "lower",
        minimum=0.0,
        floor="drawn",
        tolerance=SEED_NOISE,
        fmt="{:.4f}",
    ),
    Metric(
        "relmse_floor",
        "relMSE floor",
        "dimensionless",
        minimum=0.0,
        needs_stderr=True,
        floor_of="relmse",
    ),
    Metric(
        "relmse_corrected",
        "relMSE − noise",
        "dimensionless",
        "lower",
        tolerance=SEED_NOISE,
        needs_stderr=True,
        fmt="{:.4f}",
    ),
    Metric(
        "rmse",
        "RMSE",
        "radiance",
        "lower",
        minimum=0.0,
        floor="drawn",
        tolerance=SEED_NOISE,
        fmt="{:.2e}",
    ),
    Metric(
        "mae",
        "MAE",
        "radiance",
        "lower",
        minimum=0.0,
        floor="drawn",
        tolerance=SEED_NOISE,
        fmt="{:.2e}",
    ),
    Metric(
        "smape",
        "SMAPE",
        "dimensionless",
        "lower",
        minimum=0.0,
        maximum=2.0,
        floor="drawn",
        tolerance=SEED_NOISE,
    ),
    Metric(
        "ssim",
        "SSIM",
        "dimensionless",
        "higher",
        minimum=-1.0,
        maximum=1.0,
        floor="modelled",
        tolerance=SEED_NOISE,
    ),
    Metric(
        "flip_hdr",
        "HDR-FLIP",
        "dimensionless",
        "lower",
        minimum=0.0,
        maximum=1.0,
        floor="drawn",
        tolerance=SEED_NOISE,
    ),
    Metric(
        "flip_ldr",
        "LDR-FLIP",
        "dimensionless",
        "lower",
        minimum=0.0,
        maximum=1.0,
        floor="drawn",
        tolerance=SEED_NOISE,
    ),
    Metric(
        "delta_e2000_mean",
        "ΔE00 mean",
        "ΔE00",
        "lower",
        minimum=0.0,
        floor="drawn",
        tolerance=SEED_NOISE,
        fmt="{:.2f}",
    ),
    Metric(
        "delta_e2000_p95",
        "ΔE00 p95",
        "ΔE00",
        "lower",
        minimum=0.0,
        floor="drawn",
        tolerance=SEED_NOISE,
        fmt="{:.2f}",
    ),
    Metric(
        "energy_ratio",
        "energy Σx/Σr",
        "dimensionless",
        "one",
        minimum=0.0,
        tolerance=SEED_NOISE,
    ),
    Metric(
        "energy_ratio_stderr",
        "energy ratio's standard error",
        "dimensionless",
        minimum=0.0,
        needs_stderr=True,
    ),
)

_BY_KEY = {m.key: m for m in METRICS}

#: The keys of :data:`METRICS`, in order: what
#: :func:`~experiments.comparison.metrics.compute_metrics` returns.
METRIC_KEYS: tuple[str, ...] = tuple(_BY_KEY)
#: The metrics that score the test image (those with a direction): ranked by the verdict, shown
#: in the report's table, checked by ``ivrom regress``.
SCORES: tuple[Metric, ...] = tuple(m for m in METRICS if m.direction is not None)
#: The keys ``ivrom regress`` checks, in the baselines' order.
CHECKED_METRICS: tuple[str, ...] = tuple(m.key for m in METRICS if m.tolerance is not None)
#: The metrics with a noise floor, in order: :func:`~experiments.comparison.metrics.compute_floors`
#: returns ``KEY_floor`` for each.
FLOOR_KEYS: tuple[str, ...] = tuple(m.key for m in METRICS if m.floor is not None)


def metric(key: str) -> Metric:
    """The record of ``key``; KeyError names the known keys."""
    try:
        return _BY_KEY[key]
    except KeyError:
        raise KeyError(f"unknown metric {key!r} (metrics: {', '.join(METRIC_KEYS)})") from None


def badness(key: str, value: float) -> float:
    """``value`` of metric ``key`` on one scale where lower is better: the value itself, its
    negative (higher is better) or its distance from 1."""
    direction = metric(key).direction
    if direction == "lower":
        return value
    if direction == "higher":
        return -value
    if direction == "one":
        return abs(value - 1.0)
    raise ValueError(f"metric {key!r} has no direction: it is not ranked")
