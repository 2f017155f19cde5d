"""``ivrom heldout``: fit each indirect model's parameters on half of a tracking sweep's
conditions and score how it tracks multiple − single scattering on the other half.

The tracking study (docs/tracking.md) measures, over a sweep of media and lights, how an
indirect model's energy follows Mitsuba's multiple-only energy. This asks whether a model's
parameters can make up for its form: they are fitted on the *training* conditions and the
tracking numbers are reported on the *held-out* ones, before (the scene's parameters) and after.

- **Split**: a checkerboard of the sweep's grid: a point trains when the sum of its axis indices
  is even. Every value of every axis appears in both halves (on ``tracking.toml``: 18 and 18).
- **Objective**: the mean over the training points of ``(ln E_model − ln E_mitsuba)²``, energies
  being the mean luminances over the medium's pixels that the sweep records
  (:func:`experiments.studies.sweep.worker.mean_luminance`); it is zero only for a model that tracks
  with no bias.
- **Fitted keys** (:data:`MODEL_PARAMETERS`, each indirect model's ranges as its record in
  :mod:`ivrom.models` declares them): ``indirect``: ``ivrom.w_indirect`` (0–16, log1p)
  and ``transfer.sigma_i_ratio`` (0–4), with ``ivrom.indirect_post = false``
  (docs/calibration.md's better form); ``kniss``: ``ivrom.kniss_cone_deg`` (0–89°) and
  ``ivrom.kniss_forward`` (0–1); ``oz``: ``ivrom.oz_a`` (0.01–1, log) and ``ivrom.oz_b``
  (0–0.99), ``N`` and ``c`` as the scene sets them.
- **Optimiser**: bounded Powell on the unit square, as :mod:`experiments.studies.calibrate`
  (``xtol`` 1e-3, ``ftol`` 1e-4, at most ``--max-evals`` evaluations), from the scene's values; the
  fit is rounded to 4 significant digits and scored again.

References come from the cache the sweep filled (:func:`reference.reference_cached`: the medium
mask needs the reference's ``multiple`` image); Mitsuba's energies are the sweep's records.
Each model is also scored, before and after, on the semi-infinite slab's closed form
(:func:`experiments.checks.slab_law.slab_law`).
"""

from __future__ import annotations

import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from experiments.checks.slab_law import slab_law
from experiments.comparison.compare import medium_mask
from experiments.studies.calibrate import Parameter
from experiments.studies.sweep.spec import point_scene
from experiments.studies.sweep.worker import mean_luminance
from experiments.studies.tracking import load_sweep_results
from ivrom import prepare, render
from ivrom.errors import InputError
from ivrom.models import REGISTRY
from ivrom.scene import Scene, scene_from_dict

if TYPE_CHECKING:
    from reference.context import ReferenceContext

__all__ = [
    "MODEL_PARAMETERS",
    "heldout",
    "summary_lines",
    "sweep_base_scene",
    "tracking_numbers",
]

#: The keys fitted per indirect model, from its record's ranges
#: (:meth:`ivrom.models.Model.fit_ranges`), and what each fit holds fixed (module docstring).
MODEL_PARAMETERS: dict[str, tuple[Parameter, ...]] = {
    name: tuple(Parameter(r.key, r.lower, r.upper, r.scale) for r in m.fit_ranges())
    for name, m in REGISTRY.items()
    if m.indirect_model and m.fit_ranges()
}
_FIXED = {name: m.fit_fixed for name, m in REGISTRY.items() if m.fit_fixed}
#: The row each model is scored as in a sweep's records.
_ESTIMATOR = "multiple_only"


@dataclass
class _Point:
    scene: Scene
    mask: np.ndarray
    reference: float
    train: bool
    prepared: Any = None


def tracking_numbers(e_model: np.ndarray, e_ref: np.ndarray) -> dict[str, float | None]:
    """``log_slope`` (of ln E_model on ln E_ref), ``log_r`` and the ratio's median, min, max."""
    x, y = np.log(e_ref), np.log(e_model)
    slope = float(np.polyfit(x, y, 1)[0]) if np.ptp(x) > 0 else None
    r = float(np.corrcoef(x, y)[0, 1]) if np.ptp(x) > 0 and np.ptp(y) > 0 else None
    ratio = np.exp(y - x)
    return {
        "log_slope": slope,
        "log_r": r,
        "median": float(np.median(ratio)),
        "min": float(ratio.min()),
        "max": float(ratio.max()),
    }


def sweep_base_scene(spec: dict[str, Any]) -> Scene:
    """The base scene of a sweep's ``sweep.json``, its relative paths (``volume.source``)
    resolved where the sweep's base scene was (``base_dir``), not in the working folder; a
    ``sweep.json`` of an older ivrom, without ``base_dir``, resolves them in the working folder
    as it did."""
    return scene_from_dict(
        tomllib.loads(spec["base_toml"]),
        name=spec.get("name") or "sweep",
        base_dir=str(spec.get("base_dir") or "."),
    )


def _points(out: Path, context: ReferenceContext | None, engine: str | None) -> list[_Point]:
    from reference import reference_cached
    from reference.settings import ReferenceSettings

    spec, records = load_sweep_results(out)
    ok = [r for r in records if r.get("status") == "ok"]
    if not ok:
        raise InputError(f"{out}: no finished point")
    base = sweep_base_scene(spec)
    axes = spec.get("axes", [])
    points = []
    for rec in ok:
        row = rec["rows"].get("indirect")
        if row is None or not (row["energy"]["reference"] or 0) > 0:
            continue
        index = sum(
            next(i for i, v in enumerate(a["values"]) if v == rec["params"][a["key"]]) for a in axes
        )
        scene = point_scene(base, rec["params"])
        if engine is not None:
            scene = scene.with_overrides([f"ivrom.engine={engine!r}"])
        ref, _ = reference_cached(scene, ReferenceSettings.from_scene(scene), context)
        prepared = prepare(scene)
        absorption = render(scene, "absorption", prepared=prepared).image
        mask = medium_mask(absorption, ref.mean["multiple"])
        if int(mask.sum()) != rec["mask_pixels"]:
            raise InputError(f"{out}: point {rec['id']}: the cached reference is not the sweep's")
        points.append(_Point(scene, mask, row["energy"]["reference"], index % 2 == 0, prepared))
    return points


def _energies(points: list[_Point], model: str, overrides: tuple[str, ...]) -> np.ndarray:
    out = []
    for p in points:
        scene = p.scene.with_overrides(overrides) if overrides else p.scene
        out.append(mean_luminance(render(scene, model, prepared=p.prepared).image, p.mask)[0])
    return np.array(out)


def _score(points, e_model: np.ndarray) -> dict[str, Any]:
    e_ref = np.array([p.reference for p in points])
    split = {}
    for name, keep in (
        ("train", [p.train for p in points]),
        ("test", [not p.train for p in points]),
        ("all", [True] * len(points)),
    ):
        k = np.array(keep)
        good = k & (e_model > 0)
        split[name] = {
            "n": int(k.sum()),
            **(tracking_numbers(e_model[good], e_ref[good]) if good.sum() > 1 else {}),
        }
        if good.sum() < k.sum():
            split[name]["dark_points"] = int(k.sum() - good.sum())
    return split


def _fit_model(points, model: str, max_evals: int) -> dict[str, Any]:
    from scipy.optimize import minimize

    params = MODEL_PARAMETERS[model]
    fixed = _FIXED.get(model, ())
    base = points[0].scene
    start = {p.key: float(_value(base, p.key)) for p in params}
    train = [p for p in points if p.train]
    e_ref = np.log([p.reference for p in train])
    memo: dict[tuple, float] = {}

    def overrides(values: dict[str, float]) -> tuple[str, ...]:
        return (*fixed, *(f"{k}={v!r}" for k, v in values.items()))

    def objective(u: np.ndarray) -> float:
        values = {p.key: p.from_unit(x) for p, x in zip(params, u, strict=True)}
        key = tuple(round(v, 12) for v in values.values())
        if key not in memo:
            e = _energies(train, model, overrides(values))
            memo[key] = float(np.mean((np.log(np.maximum(e, 1e-300)) - e_ref) ** 2))
        return memo[key]

    t0 = time.perf_counter()
    x0 = np.array([p.to_unit(start[p.key]) for p in params])
    res = minimize(
        objective,
        x0,
        method="Powell",
        bounds=[(0.0, 1.0)] * len(params),
        options={"xtol": 1e-3, "ftol": 1e-4, "maxfev": max_evals},
    )
    fitted = {p.key: float(f"{p.from_unit(x):.4g}") for p, x in zip(params, res.x, strict=True)}
    seconds = time.perf_counter() - t0
    before = _energies(points, model, ())
    after = _energies(points, model, overrides(fitted))
    return {
        "model": model,
        "start": start,
        "fitted": fitted,
        "fixed": list(fixed),
        "evaluations": len(memo),
        "fit_seconds": seconds,
        "objective_before": objective(x0),
        "before": _score(points, before),
        "after": _score(points, after),
    }


def _value(scene: Scene, key: str) -> Any:
    table, name = key.split(".")
    return getattr(getattr(scene, table), name)


def heldout(
    out: str | Path,
    models: tuple[str, ...] = tuple(MODEL_PARAMETERS),
    *,
    max_evals: int = 60,
    context: ReferenceContext | None = None,
    engine: str | None = None,
) -> dict[str, Any]:
    """Fit and score each model on the sweep folder ``out`` (module docstring), its points'
    references taken from the cache through ``context``.

    Returns
    -------
    dict
        ``{"sweep", "split", "models": {model: {"start", "fitted", "fixed", "evaluations",
        "fit_seconds", "before", "after", "slab_law"}}}``; ``before`` and ``after`` hold
        ``train``, ``test`` and ``all``, each ``{"n", "log_slope", "log_r", "median", "min",
        "max"}``; ``slab_law`` holds ``before`` and ``after``, each the model's ratio to the
        semi-infinite slab's multiple-only closed form per albedo
        (:func:`experiments.checks.slab_law.slab_law`).
    """
    unknown = [m for m in models if m not in MODEL_PARAMETERS]
    if unknown:
        raise InputError(
            f"unknown model {unknown[0]!r} (choose from {', '.join(MODEL_PARAMETERS)})"
        )
    points = _points(Path(out), context, engine)
    fits = {m: _fit_model(points, m, max_evals) for m in models}
    chosen = (f"ivrom.engine={engine!r}",) if engine is not None else ()
    for m, r in fits.items():
        fitted = (*chosen, *r["fixed"], *(f"{k}={v!r}" for k, v in r["fitted"].items()))
        r["slab_law"] = {
            "before": slab_law([m], overrides={m: chosen})[m],
            "after": slab_law([m], overrides={m: fitted})[m],
        }
    return {
        "sweep": str(out),
        "split": "checkerboard: a point trains when the sum of its axis indices is even",
        "points": {"train": sum(p.train for p in points), "test": sum(not p.train for p in points)},
        "models": fits,
    }


def summary_lines(result: dict[str, Any]) -> list[str]:
    """One line per model and split: slope, r and ratio range before → after."""

    def f(x) -> str:
        return "–" if x is None else f"{x:.3g}"

    lines = [f"held-out check on {result['sweep']} ({result['points']})"]
    for m, r in result["models"].items():
        lines.append(
            f"{m}: fitted {r['fitted']} (from {r['start']}, {r['evaluations']} evaluations)"
        )
        for split in ("train", "test"):
            b, a = r["before"][split], r["after"][split]
            lines.append(
                f"  {split:5s} slope {f(b.get('log_slope'))} → {f(a.get('log_slope'))}, "
                f"r {f(b.get('log_r'))} → {f(a.get('log_r'))}, median ratio "
                f"{f(b.get('median'))} [{f(b.get('min'))}, {f(b.get('max'))}] → "
                f"{f(a.get('median'))} [{f(a.get('min'))}, {f(a.get('max'))}]"
            )
        law = r.get("slab_law")
        if law:
            pairs = ", ".join(
                f"ω {w}: {law['before'][w]:.3g} → {law['after'][w]:.3g}" for w in law["before"]
            )
            lines.append(f"  slab law (model / closed form) {pairs}")
    return lines
