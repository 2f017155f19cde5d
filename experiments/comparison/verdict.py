"""The comparison's answer, computed from its numbers: per estimator, which row tracks it best,
by how much, whether that is beyond the reference's noise, and how much light each row misses.

Pure functions of a metric table: the ``rows`` of ``metrics.json``
(:meth:`experiments.comparison.compare.Comparison.to_json`), each a mapping with ``name``,
``reference_estimator``, ``metrics`` and ``floors``, optionally with ``converge.json``'s
``rows`` (:mod:`experiments.convergence.converge`) for the model / discretization split.

The rules
---------
- **Best row** of an estimator: the lowest relMSE among the rows scored against it (relMSE is
  the one metric with a noise floor and a noise-corrected value; the other metrics' winners are
  listed where they disagree).
- **Beyond noise**: a relMSE, or a difference between two rows' relMSEs against one reference,
  is resolved when it exceeds :data:`RESOLVED_FACTOR` times the estimator's relMSE floor; below
  that it is indistinguishable at the reference's spp.
- **Energy**: ``energy_ratio`` ``ρ = Σ IVROM / Σ reference`` with its standard error ``σ``
  (:func:`experiments.comparison.metrics.energy_ratio_stderr`); ``ρ`` differs from 1 when
  ``|ρ − 1| > RESOLVED_FACTOR · σ``: "too dark" below 1, "too bright" above.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from experiments.comparison.metric_registry import SCORES, badness, metric
from ivrom.models import REGISTRY

__all__ = [
    "CROSS_CHECKS",
    "ESTIMATOR_ORDER",
    "ESTIMATOR_TITLES",
    "RESOLVED_FACTOR",
    "SUBJECTS",
    "EnergyVerdict",
    "EstimatorVerdict",
    "best_of",
    "energy_verdict",
    "headline",
    "verdicts",
]

#: A value counts as beyond the reference's noise above this many noise floors. A relMSE moves
#: by about its floor from one reference seed to the next (docs/convergence.md: a spread of
#: ≈ 1.5 floors measured on a 24² shell), so one floor would call seed noise a result; the same
#: factor, in standard errors, for the energy ratio (a two-sided ≈ 95 % interval).
RESOLVED_FACTOR = 2.0

#: The estimators in the table's order, and how the report names them.
ESTIMATOR_ORDER = ("single", "multiple_only", "multiple")
ESTIMATOR_TITLES = {
    "single": "single scattering",
    "multiple_only": "multiple − single scattering",
    "multiple": "multiple scattering (all orders)",
}

#: What each row's image is, as a sentence's subject; a row not listed is named as itself.
SUBJECTS = {
    "shadow": "IVROM's shadow term",
    "direct": "IVROM's direct term",
    "indirect": "IVROM's indirect term",
    "ivrom": "IVROM",
    "blinn-phong": "the Blinn–Phong baseline",
    "absorption": "absorption + emission",
}
# The rows a model adds (experiments.comparison.compare.EXTRA_ROWS) are named by their model's
# record.
SUBJECTS.update({n: m.subject for n, m in REGISTRY.items() if n not in SUBJECTS})

#: The metrics whose winners the verdict names where they disagree with relMSE's: the noise-
#: corrected relMSE and the perceptual ones (the pixel-wise RMSE, MAE and SMAPE follow relMSE
#: or the energy, and the energy has its own verdict).
CROSS_CHECKS = ("relmse_corrected", "ssim", "flip_hdr", "flip_ldr", "delta_e2000_mean")


def _sentence(text: str) -> str:
    """``text`` with its first letter capitalised and a full stop (no other letter touched)."""
    return text[:1].upper() + text[1:] + ("" if text.endswith(".") else ".")


def _subject(name: str) -> str:
    return SUBJECTS.get(name, f"row {name}")


def best_of(rows: Sequence[Mapping[str, Any]], key: str) -> str | None:
    """The name of the row with the best value of metric ``key`` (its direction in
    :mod:`experiments.comparison.metric_registry`); the first in the table's order on a tie; None
    where no row has a value."""
    scored = [(r["metrics"].get(key), i, r["name"]) for i, r in enumerate(rows)]
    scored = [(badness(key, v), i, n) for v, i, n in scored if v is not None]
    return min(scored)[2] if scored else None


def _relmse_floor(row: Mapping[str, Any]) -> float | None:
    floor = row["metrics"].get("relmse_floor")
    if floor is None:
        floor = (row.get("floors") or {}).get("relmse_floor")
    return floor


def _percent(fraction: float) -> str:
    pct = 100.0 * abs(fraction)
    return f"{pct:.0f} %" if pct >= 10 else f"{pct:.1f} %" if pct >= 0.1 else f"{pct:.2f} %"


@dataclass(frozen=True)
class EnergyVerdict:
    """Whether a row returns the reference's light.

    Attributes
    ----------
    row : str
    ratio : float
        ``Σ IVROM / Σ reference`` over the scored pixels, dimensionless.
    stderr : float or None
        Its standard error from the reference's noise; None where unknown.
    resolved : bool or None
        ``|ratio − 1| > RESOLVED_FACTOR · stderr``; None where the stderr is unknown.
    """

    row: str
    ratio: float
    stderr: float | None
    resolved: bool | None

    @property
    def reading(self) -> str:
        """``too dark``, ``too bright`` or ``within noise`` (``unknown noise`` without stderr)."""
        if self.resolved is False:
            return "within noise"
        return "too dark" if self.ratio < 1.0 else "too bright"

    def sentence(self) -> str:
        """E.g. "IVROM's indirect term is 62 % too dark: energy ratio 0.377 ± 0.001"."""
        spread = "" if self.stderr is None else f" ± {self.stderr:.2g}"
        value = f"energy ratio {self.ratio:.3f}{spread}"
        subject = _subject(self.row)
        if self.resolved is False:
            return f"{subject} returns the reference's light within its noise: {value}"
        suffix = "" if self.resolved else " (the reference's noise unknown)"
        return f"{subject} is {_percent(self.ratio - 1.0)} {self.reading}: {value}{suffix}"


def energy_verdict(row: Mapping[str, Any]) -> EnergyVerdict | None:
    """The energy verdict of one table row; None where it has no energy ratio."""
    ratio = row["metrics"].get("energy_ratio")
    if ratio is None:
        return None
    stderr = row["metrics"].get("energy_ratio_stderr")
    resolved = None if stderr is None else abs(ratio - 1.0) > RESOLVED_FACTOR * stderr
    return EnergyVerdict(row=row["name"], ratio=float(ratio), stderr=stderr, resolved=resolved)


@dataclass(frozen=True)
class EstimatorVerdict:
    """The answer for the rows scored against one reference estimator.

    Attributes
    ----------
    estimator : str
        ``single``, ``multiple_only`` or ``multiple``.
    rows : tuple of str
        The rows scored against it, in the table's order.
    best : str
        The row of lowest relMSE.
    relmse : float
        Its relMSE (dimensionless).
    floor : float or None
        The estimator's relMSE noise floor; None where the reference has no stderr.
    runner_up : str or None
        The row of next-lowest relMSE; None where only one row is scored.
    margin : float or None
        The runner-up's relMSE minus the best's.
    margin_resolved : bool or None
        ``margin > RESOLVED_FACTOR · floor``; None where either is unknown.
    error_resolved : bool or None
        ``relmse > RESOLVED_FACTOR · floor``: the best row's error is beyond noise.
    best_by_metric : dict
        ``{metric: row}``, the best row by each metric that has a direction
        (:data:`experiments.comparison.metric_registry.SCORES`) and values.
    energy : tuple of EnergyVerdict
        One per row, in the table's order.
    model, discretization : float or None
        The best row's relMSE split by ``ivrom converge``: its continuum image's noise-corrected
        relMSE against the reference, and level 1's relMSE against the continuum image; None
        without convergence results.
    """

    estimator: str
    rows: tuple[str, ...]
    best: str
    relmse: float
    floor: float | None
    runner_up: str | None
    margin: float | None
    margin_resolved: bool | None
    error_resolved: bool | None
    best_by_metric: dict[str, str] = field(default_factory=dict)
    energy: tuple[EnergyVerdict, ...] = ()
    model: float | None = None
    discretization: float | None = None

    @property
    def times_floor(self) -> float | None:
        """The best row's relMSE ÷ its noise floor."""
        if self.floor is None or self.floor <= 0:
            return None
        return self.relmse / self.floor

    @property
    def disagreeing(self) -> dict[str, str]:
        """The metrics of :data:`CROSS_CHECKS` whose best row is not :attr:`best`,
        ``{metric: row}``."""
        return {
            m: r for m, r in self.best_by_metric.items() if m in CROSS_CHECKS and r != self.best
        }

    def sentences(self) -> list[str]:
        """The verdict in plain sentences, the best row's first."""
        floor = "" if self.floor is None else f", noise floor {self.floor:.2g}"
        if self.runner_up is None:
            lead = f"Only {self.best} is scored: relMSE {self.relmse:.3g}{floor}."
        else:
            if self.margin_resolved is None:
                noise = "the reference's noise unknown"
            elif self.margin_resolved:
                times = "" if self.floor is None else f", {self.margin / self.floor:.0f}× the floor"
                noise = f"beyond noise{times}"
            else:
                noise = "not beyond noise: the two are indistinguishable at this spp"
            lead = (
                f"{self.best} tracks it best: relMSE {self.relmse:.3g}{floor}, "
                f"{self.margin:.3g} below {self.runner_up} ({noise})."
            )
        out = [lead]
        if self.error_resolved is True:
            out.append(
                f"Its error is {self.times_floor:.0f}× its noise floor: an error of "
                f"{_subject(self.best)}, not the reference's noise."
            )
        elif self.error_resolved is False:
            out.append(
                f"Its error is within {RESOLVED_FACTOR:g}× its noise floor: indistinguishable "
                "from the reference at this spp."
            )
        if self.model is not None and self.discretization is not None:
            out.append(
                f"Split by ivrom converge: its continuum image reads relMSE {self.model:.3g} "
                f"against the reference (the optical model's error) and level 1 reads "
                f"{self.discretization:.3g} against the continuum (the grid's)."
            )
        if self.disagreeing:
            # Only the metrics the table reads beside relMSE; the others follow them.
            by_row: dict[str, list[str]] = {}
            for key, row in self.disagreeing.items():
                by_row.setdefault(row, []).append(metric(key).title)
            parts = [
                f"{', '.join(ms)} prefer{'s' if len(ms) == 1 else ''} {row}"
                for row, ms in by_row.items()
            ]
            out.append(_sentence("; ".join(parts)))
        out += [_sentence(e.sentence()) for e in self.energy]
        return out


def verdicts(
    rows: Sequence[Mapping[str, Any]],
    convergence: Mapping[str, Any] | None = None,
) -> tuple[EstimatorVerdict, ...]:
    """The verdict of each estimator that has rows, in :data:`ESTIMATOR_ORDER`.

    Parameters
    ----------
    rows : sequence of mapping
        ``metrics.json``'s rows: ``name``, ``reference_estimator``, ``metrics`` (with
        ``relmse``, ``relmse_floor``, ``energy_ratio``, ``energy_ratio_stderr``, …) and
        ``floors``.
    convergence : mapping, optional
        ``converge.json``'s ``rows`` (row name → its ``continuum`` and ``discretization``).

    Returns
    -------
    tuple of EstimatorVerdict
    """
    order = {e: i for i, e in enumerate(ESTIMATOR_ORDER)}
    estimators = sorted({r["reference_estimator"] for r in rows}, key=lambda e: order.get(e, 99))
    out = []
    for estimator in estimators:
        group = [r for r in rows if r["reference_estimator"] == estimator]
        ranked = sorted(range(len(group)), key=lambda i: (group[i]["metrics"]["relmse"], i))
        best = group[ranked[0]]
        value = float(best["metrics"]["relmse"])
        floor = _relmse_floor(best)
        runner = group[ranked[1]] if len(ranked) > 1 else None
        margin = None if runner is None else float(runner["metrics"]["relmse"]) - value
        margin_resolved = None
        if margin is not None and floor is not None:
            margin_resolved = margin > RESOLVED_FACTOR * floor
        best_by_metric = {}
        for score in SCORES:
            winner = best_of(group, score.key)
            if winner is not None:
                best_by_metric[score.key] = winner
        model = discretization = None
        split = (convergence or {}).get(best["name"])
        if split is not None:
            model = split.get("continuum", {}).get("relmse_corrected")
            discretization = split.get("discretization", {}).get("relmse_corrected")
        out.append(
            EstimatorVerdict(
                estimator=estimator,
                rows=tuple(r["name"] for r in group),
                best=best["name"],
                relmse=value,
                floor=floor,
                runner_up=None if runner is None else runner["name"],
                margin=margin,
                margin_resolved=margin_resolved,
                error_resolved=None if floor is None else value > RESOLVED_FACTOR * floor,
                best_by_metric=best_by_metric,
                energy=tuple(e for e in map(energy_verdict, group) if e is not None),
                model=model,
                discretization=discretization,
            )
        )
    return tuple(out)


def headline(found: Sequence[EstimatorVerdict]) -> list[str]:
    """One line per estimator: its best row, the margin's standing and the best row's energy."""
    lines = []
    for v in found:
        title = ESTIMATOR_TITLES.get(v.estimator, v.estimator)
        energy = next((e for e in v.energy if e.row == v.best), None)
        times = "" if v.times_floor is None else f", {v.times_floor:.0f}× its noise floor"
        if v.runner_up is None:
            ranking = f"{v.best} (the only row), relMSE {v.relmse:.3g}{times}"
        else:
            standing = {True: "beyond noise", False: "within noise", None: "noise unknown"}
            ranking = (
                f"best {v.best}, relMSE {v.relmse:.3g}{times}, {v.margin:.3g} below "
                f"{v.runner_up} ({standing[v.margin_resolved]})"
            )
        tail = "" if energy is None else f"; {energy.sentence()}"
        lines.append(_sentence(f"{title}: {ranking}{tail}"))
    return lines
