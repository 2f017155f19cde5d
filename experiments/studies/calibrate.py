"""``ivrom calibrate``: fit IVROM's free parameters to Mitsuba's multiple scattering.

The paper sets IVROM's weights by hand. Here they are fitted to physics: the ``ivrom`` model
against the reference's ``multiple`` estimator (docs/design.md §5, the "overall" row) on a few
training views, then scored on held-out views, so that what is left of the error is the model's
form rather than its parameters.

Fitted (all existing scene keys, so the result is an ordinary scene TOML):

| key                        | range         | scale  | what it does                            |
|----------------------------|---------------|--------|-----------------------------------------|
| ``ivrom.w_direct``         | 0 … 16        | log1p  | factor on ``w_D ∝ |∇v|`` (eq. 10)       |
| ``ivrom.w_indirect``       | 0 … 16        | log1p  | factor on ``w_I ∝ v`` (eq. 12)          |
| ``transfer.sigma_i_ratio`` | 0 … 4         | linear | ``σ_i / σ_t``, the indirect attenuation |
| ``ivrom.specular_exponent``| 1 … 1024      | log    | ``n`` of eq. (8)                        |
| ``ivrom.indirect_post``    | true, false   |        | eq. (20) with or without ``I_post``     |

Optimiser: the four continuous parameters are mapped onto the unit cube (see :class:`Parameter`
for the scales) and fitted by bounded Powell (``scipy.optimize.minimize``: derivative-free,
deterministic, each line search a bounded Brent search over the whole line, so a poor start on
one axis is not a trap), started from the scene's own values, once for each value of
``indirect_post``; the branch with the lower training objective wins. The result is rounded to
4 significant digits and scored again, so the written TOML reproduces the reported numbers
exactly.

References come through the cache (:func:`reference.reference_cached`); IVROM renders are the
inner loop (a few tens of milliseconds per view for the 64³ phantom at 128²).

The blur radius of the indirect buffer tied to a forward-scattering cone angle and the slice
spacing (Kniss et al. 2003) is the ``kniss`` model's parameter, fitted over a tracking sweep's
conditions by :mod:`experiments.studies.heldout`, not here.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from experiments.comparison.compare import medium_mask
from experiments.comparison.metrics import flip_hdr, noise_floor, relmse
from ivrom import prepare, render
from ivrom.errors import InputError
from ivrom.scene import Scene
from reference.context import ReferenceContext
from reference.settings import ReferenceSettings

__all__ = [
    "OBJECTIVES",
    "PARAMETERS",
    "Branch",
    "CalibrationResult",
    "CalibrationSettings",
    "Parameter",
    "Scores",
    "Split",
    "View",
    "calibrate",
    "default_views",
    "parse_views",
    "score_views",
    "summary_lines",
]

#: ``--objective`` name → the metric key it minimises.
OBJECTIVES = {"relmse": "relmse", "flip": "flip_hdr"}
#: The metrics every report shows, whatever the objective.
REPORTED = ("relmse", "flip_hdr")
#: Significant digits of the written parameters.
DIGITS = 4


SCALES = ("linear", "log", "log1p")


@dataclass(frozen=True)
class Parameter:
    """One fitted scene key and its search range.

    Attributes
    ----------
    key : str
        ``TABLE.KEY`` as ``--set`` spells it.
    lower, upper : float
        The range, in the key's units (bounds of the search).
    scale : str
        How the unit interval maps onto the range: ``linear``; ``log`` (for a key whose effect
        is multiplicative, like an exponent; needs ``lower > 0``); ``log1p``,
        ``lower + expm1(u·log1p(upper − lower))`` (fine steps near ``lower``, still reaching a
        far ``upper``: for a weight whose 0 is meaningful and whose effect saturates).
    """

    key: str
    lower: float
    upper: float
    scale: str = "linear"

    def __post_init__(self) -> None:
        if self.scale not in SCALES or not self.lower < self.upper:
            raise ValueError(f"bad search range for {self.key}")
        if self.scale == "log" and self.lower <= 0:
            raise ValueError(f"{self.key}: a log scale needs a positive lower bound")

    def to_unit(self, value: float) -> float:
        """The value as a position in [0, 1] along the search range (clipped to it)."""
        value = min(max(value, self.lower), self.upper)
        if self.scale == "log":
            return math.log(value / self.lower) / math.log(self.upper / self.lower)
        if self.scale == "log1p":
            return math.log1p(value - self.lower) / math.log1p(self.upper - self.lower)
        return (value - self.lower) / (self.upper - self.lower)

    def from_unit(self, u: float) -> float:
        """The value at position ``u`` in [0, 1] (clipped)."""
        u = min(max(float(u), 0.0), 1.0)
        if self.scale == "log":
            return self.lower * (self.upper / self.lower) ** u
        if self.scale == "log1p":
            return self.lower + math.expm1(u * math.log1p(self.upper - self.lower))
        return self.lower + u * (self.upper - self.lower)


# w_D = w_direct·|∇v|/max|∇v| and w_I = w_indirect·v/max v are clipped at 1, so large factors
# saturate: most gradients are a few per cent of the skull's edge, and the phantom's weakest
# medium (v = 400 of 4095, where σ_t starts) saturates w_I at w_indirect ≈ 10. The ranges reach
# past that (16), on a log1p scale so that small weights are still resolved finely. Beyond
# n ≈ 1000 the highlight |N·h|^n is gone except at exact alignment.
PARAMETERS: tuple[Parameter, ...] = (
    Parameter("ivrom.w_direct", 0.0, 16.0, "log1p"),
    Parameter("ivrom.w_indirect", 0.0, 16.0, "log1p"),
    Parameter("transfer.sigma_i_ratio", 0.0, 4.0),
    Parameter("ivrom.specular_exponent", 1.0, 1024.0, "log"),
)
POST_KEY = "ivrom.indirect_post"
#: The fitted keys the Blinn–Phong baseline reads (it has no light buffer).
BLINN_PHONG_KEYS = ("ivrom.w_direct", "ivrom.specular_exponent")


@dataclass(frozen=True)
class View:
    """One camera of a training or test set: the paper's angles, degrees (docs/design.md §1)."""

    alpha_deg: float
    beta_deg: float

    @property
    def label(self) -> str:
        """``α/β`` in degrees, as ``--train-views`` takes it."""
        return f"{self.alpha_deg:g}/{self.beta_deg:g}"

    def apply(self, scene: Scene) -> Scene:
        """The scene seen from this view: an explicit ``camera.direction`` gives way to the
        angles (otherwise it would override them)."""
        camera = replace(
            scene.camera,
            alpha_deg=float(self.alpha_deg),
            beta_deg=float(self.beta_deg),
            direction=None,
        )
        return scene.replace(camera=camera)


DEFAULT_TRAIN_BETAS = (0.0, 90.0, 180.0)
DEFAULT_TEST_BETAS = (45.0, 135.0, 270.0)


def default_views(scene: Scene) -> tuple[tuple[View, ...], tuple[View, ...]]:
    """Training views β = 0°, 90°, 180° and test views β = 45°, 135°, 270° at the scene's α.

    At the paper's α = −90° these circle the volume's z axis (a turntable,
    :func:`ivrom.frames.camera_frame`); the test views lie between and beyond the training ones.
    """
    a = scene.camera.alpha_deg
    return (
        tuple(View(a, b) for b in DEFAULT_TRAIN_BETAS),
        tuple(View(a, b) for b in DEFAULT_TEST_BETAS),
    )


def _angle(text: str, where: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"{where}: {text!r} is not an angle in degrees") from None
    if not math.isfinite(value):
        raise InputError(f"{where}: {text!r} is not a finite angle")
    return value


def parse_views(text: str, alpha_deg: float, *, where: str = "--views") -> tuple[View, ...]:
    """Views from their command-line spelling.

    A comma-separated list; each item is ``BETA`` (degrees, at ``alpha_deg``) or
    ``ALPHA/BETA``; a leading ``beta:`` is allowed for readability. Examples:
    ``beta:0,90,180``, ``0,90,180``, ``-90/0,-60/90``.

    Parameters
    ----------
    text : str
    alpha_deg : float
        The α of items that give β alone (the scene's).
    where : str
        The flag's name, for messages.

    Raises
    ------
    InputError
        An empty list, an item that is not a number or a pair, or a view given twice.
    """
    body = text.strip()
    if body.lower().startswith("beta:"):
        body = body[len("beta:") :]
    items = [item.strip() for item in body.split(",")]
    if not body.strip() or any(not item for item in items):
        raise InputError(f"{where}: expected a comma-separated list of BETA or ALPHA/BETA")
    views = []
    for item in items:
        parts = item.split("/")
        if len(parts) == 1:
            views.append(View(float(alpha_deg), _angle(parts[0], where)))
        elif len(parts) == 2:
            views.append(View(_angle(parts[0], where), _angle(parts[1], where)))
        else:
            raise InputError(f"{where}: {item!r} is neither BETA nor ALPHA/BETA")
    labels = [v.label for v in views]
    for label in labels:
        if labels.count(label) > 1:
            raise InputError(f"{where}: view {label} is given twice")
    return tuple(views)


@dataclass(frozen=True)
class CalibrationSettings:
    """What to fit, on what, and how hard.

    Attributes
    ----------
    train_views, test_views : tuple of View
        Fitted on the first, scored on both; they must not share a view.
    objective : str
        ``relmse`` or ``flip`` (HDR-FLIP): the mean over training views of the metric of
        ``ivrom`` against the reference's ``multiple``, over :func:`medium_mask`.
    reference : ReferenceSettings
        The references' settings; ``max_depth`` must be −1 (the fit is against every order).
    max_evals : int
        Evaluation cap of each Powell run (one run per ``indirect_post`` value).
    xtol : float
        Powell's tolerance on the parameters, in units of their search range.
    ftol : float
        Powell's relative tolerance on the objective.
    fit_indirect_post : bool
        Try both values of ``ivrom.indirect_post``; ``False`` keeps the scene's.
    parameters : tuple of Parameter
        The continuous keys fitted, with their ranges.
    """

    train_views: tuple[View, ...]
    test_views: tuple[View, ...]
    objective: str = "relmse"
    reference: ReferenceSettings = field(default_factory=ReferenceSettings)
    max_evals: int = 200
    xtol: float = 1e-3
    ftol: float = 1e-4
    fit_indirect_post: bool = True
    parameters: tuple[Parameter, ...] = PARAMETERS

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise InputError(
                f"unknown objective {self.objective!r} (choose from {', '.join(OBJECTIVES)})"
            )
        if not self.train_views or not self.test_views:
            raise InputError("calibrate needs at least one training and one test view")
        shared = {v.label for v in self.train_views} & {v.label for v in self.test_views}
        if shared:
            raise InputError(
                f"view {sorted(shared)[0]} is both a training and a test view: "
                "held-out views must be held out"
            )
        if self.max_evals < 1:
            raise InputError("calibrate: max_evals must be positive")
        if self.reference.max_depth != -1:
            raise InputError(
                "reference.max_depth: ivrom calibrate fits the unbounded estimator only (use -1)"
            )


@dataclass(frozen=True)
class _ViewData:
    """A view's scene, its reference and the pixels scored.

    Attributes
    ----------
    view : View
    scene : Scene
        The input scene seen from ``view``.
    reference, stderr : ndarray, shape (H, W, 3)
        The reference's ``multiple`` estimator and its per-pixel standard error, radiance.
    mask : ndarray of bool, shape (H, W)
        :func:`~experiments.comparison.compare.medium_mask`: pixels that see the medium.
    reference_key : str
        The reference's cache key.
    """

    view: View
    scene: Scene
    reference: np.ndarray
    stderr: np.ndarray
    mask: np.ndarray
    reference_key: str


@dataclass(frozen=True)
class Scores:
    """Per-view metrics of one parameter set on one set of views.

    Attributes
    ----------
    views : tuple of View
    values : dict of str to tuple of float
        ``relmse`` and ``flip_hdr`` (dimensionless), one value per view, in ``views`` order.
    """

    views: tuple[View, ...]
    values: dict[str, tuple[float, ...]]

    def mean(self, metric: str) -> float:
        """The metric's mean over the views."""
        return float(np.mean(self.values[metric]))

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {m: self.mean(m) for m in self.values}
        out["views"] = [
            {
                "alpha_deg": v.alpha_deg,
                "beta_deg": v.beta_deg,
                **{m: vals[i] for m, vals in self.values.items()},
            }
            for i, v in enumerate(self.views)
        ]
        return out


@dataclass(frozen=True)
class Branch:
    """One Powell run: the model, the keys it held fixed, its best training objective, the
    parameters there, its new evaluations and Powell's stopping message."""

    model: str
    fixed: dict[str, Any]
    objective: float
    parameters: dict[str, float]
    evaluations: int
    seconds: float
    message: str


@dataclass(frozen=True)
class Split:
    """Before/after scores of one view set, with the noise floor and the Blinn–Phong baseline.

    ``floor`` holds what each metric reads for a perfect image given the reference's noise
    (:func:`experiments.comparison.metrics.noise_floor`, from the per-pixel stderr).
    ``blinn_before`` is the paper's baseline at the scene's parameters; ``blinn_after`` the same
    model with its own fitted ``w_direct`` and ``specular_exponent`` (the only fitted keys it
    reads).
    """

    before: Scores
    after: Scores
    floor: Scores
    blinn_before: Scores
    blinn_after: Scores

    def to_json(self) -> dict[str, Any]:
        return {
            "before": self.before.to_json(),
            "after": self.after.to_json(),
            "floor": self.floor.to_json(),
            "blinn_phong": {
                "before": self.blinn_before.to_json(),
                "after": self.blinn_after.to_json(),
            },
        }


@dataclass(frozen=True)
class CalibrationResult:
    """A finished calibration.

    Attributes
    ----------
    scene : Scene
        The input scene with the calibrated values (its own camera kept).
    settings : CalibrationSettings
    initial, parameters : dict
        The fitted keys (``TABLE.KEY``) before and after: the scene's values and IVROM's fit
        (the values the written TOML holds).
    blinn_phong_parameters : dict
        The Blinn–Phong baseline's own fit of the keys it reads.
    train, test : Split
    branches : tuple of Branch
        The Powell runs: IVROM once per ``indirect_post`` value tried, then Blinn–Phong.
    evaluations : int
        Distinct parameter sets rendered, fits and scoring together.
    reference_seconds, fit_seconds, seconds : float
        Wall time for the references (near 0 from the cache), the fits, and all.
    variant : str
        The references' Mitsuba variant.
    """

    scene: Scene
    settings: CalibrationSettings
    initial: dict[str, Any]
    parameters: dict[str, Any]
    blinn_phong_parameters: dict[str, Any]
    train: Split
    test: Split
    branches: tuple[Branch, ...]
    evaluations: int
    reference_seconds: float
    fit_seconds: float
    seconds: float
    variant: str
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """``--json``: ``parameters``, ``train``/``test`` (``before``, ``after``, ``floor``,
        ``blinn_phong``), ``seconds`` and the settings and provenance."""
        s = self.settings
        return {
            "scene": self.scene.name,
            "objective": s.objective,
            "parameters": self.parameters,
            "initial": self.initial,
            "blinn_phong_parameters": self.blinn_phong_parameters,
            "train": self.train.to_json(),
            "test": self.test.to_json(),
            "seconds": self.seconds,
            "reference_seconds": self.reference_seconds,
            "fit_seconds": self.fit_seconds,
            "evaluations": self.evaluations,
            "optimizer": {
                "method": "Powell",
                "max_evals": s.max_evals,
                "xtol": s.xtol,
                "ftol": s.ftol,
                "bounds": {p.key: [p.lower, p.upper] for p in s.parameters},
                "scales": {p.key: p.scale for p in s.parameters},
                "branches": [
                    {
                        "model": b.model,
                        "fixed": b.fixed,
                        "objective": b.objective,
                        "parameters": b.parameters,
                        "evaluations": b.evaluations,
                        "seconds": b.seconds,
                        "message": b.message,
                    }
                    for b in self.branches
                ],
            },
            "reference": {
                "estimator": "multiple",
                "spp": s.reference.spp,
                "passes": s.reference.passes,
                "seed": s.reference.seed,
                "variant": self.variant,
            },
            **self.extra,
        }

    def header(self) -> str:
        """The TOML's comment header: objective, views, errors, optimiser."""
        s = self.settings
        tr, te = self.train, self.test

        def pair(split: Split, metric: str) -> str:
            return (
                f"{split.before.mean(metric):.4g} -> {split.after.mean(metric):.4g} "
                f"(floor {split.floor.mean(metric):.2g})"
            )

        fitted = ", ".join(f"{k} = {_fmt(v)}" for k, v in self.parameters.items())
        lines = [
            f"ivrom calibrate: {self.scene.name} fitted to Mitsuba's multiple scattering",
            f"objective: mean {OBJECTIVES[s.objective]} over the training views, ivrom model, "
            "medium pixels",
            "train views (alpha/beta, deg): " + ", ".join(v.label for v in s.train_views),
            "test views (alpha/beta, deg): " + ", ".join(v.label for v in s.test_views),
            f"reference: {s.reference.spp} spp, {s.reference.passes} passes, seed "
            f"{s.reference.seed}, {self.variant}",
            f"held-out relmse {pair(te, 'relmse')}; flip_hdr {pair(te, 'flip_hdr')}",
            f"train relmse {pair(tr, 'relmse')}; flip_hdr {pair(tr, 'flip_hdr')}",
            "held-out blinn-phong (paper -> own fit) relmse "
            f"{te.blinn_before.mean('relmse'):.4g} -> {te.blinn_after.mean('relmse'):.4g}; "
            f"flip_hdr {te.blinn_before.mean('flip_hdr'):.4g} -> "
            f"{te.blinn_after.mean('flip_hdr'):.4g}",
            f"fitted: {fitted}",
            f"optimiser: bounded Powell from the scene's values, once per indirect_post; "
            f"{self.evaluations} evaluations, {self.seconds:.1f} s",
        ]
        return "".join(f"# {line}\n" for line in lines)

    def to_toml(self, out_dir: str | Path | None = None) -> str:
        """The calibrated scene as a full TOML with :meth:`header` on top.

        A relative volume file is rewritten relative to ``out_dir`` (the TOML's folder), so the
        written scene finds it.
        """
        scene = self.scene
        path = scene.volume_path()
        if path is not None and out_dir is not None and not Path(scene.volume.source).is_absolute():
            rel = os.path.relpath(path.resolve(), Path(out_dir).resolve())
            scene = scene.replace(volume=replace(scene.volume, source=rel))
        return self.header() + "\n" + scene.to_toml()


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return f"{v:g}"


def _round(x: float, digits: int = DIGITS) -> float:
    """``x`` to ``digits`` significant digits (0 stays 0)."""
    if x == 0 or not math.isfinite(x):
        return float(x)
    return float(f"{x:.{digits - 1}e}")


def _current(scene: Scene, key: str) -> Any:
    table, name = key.split(".")
    return getattr(getattr(scene, table), name)


def _with_values(scene: Scene, values: dict[str, Any]) -> Scene:
    """``scene`` with ``TABLE.KEY`` values set (inside the search ranges every value is valid,
    so the scene is not validated again: this runs once per evaluation)."""
    tables: dict[str, dict[str, Any]] = {}
    for key, value in values.items():
        table, name = key.split(".")
        tables.setdefault(table, {})[name] = value
    return scene.replace(**{t: replace(getattr(scene, t), **kv) for t, kv in tables.items()})


def _load_views(
    scene: Scene,
    views: Sequence[View],
    *,
    settings: ReferenceSettings,
    context: ReferenceContext | None,
) -> tuple[list[_ViewData], str]:
    from reference import reference_cached

    out = []
    used = ""
    for view in views:
        vs = view.apply(scene)
        ref, key = reference_cached(vs, settings, context)
        used = str(ref.provenance.get("variant", used))
        target = ref.mean["multiple"]
        absorption = render(vs, "absorption", prepared=prepare(vs)).image
        mask = medium_mask(absorption, target)
        if not mask.any():
            raise InputError(f"view {view.label} sees no medium: nothing to calibrate against")
        out.append(_ViewData(view, vs, target, ref.stderr["multiple"], mask, key))
    return out, used


def _metric(name: str, data: _ViewData, image: np.ndarray) -> float:
    if name == "relmse":
        return relmse(data.reference, image, mask=data.mask)
    return flip_hdr(data.reference, image, mask=data.mask)


def _score(
    scene: Scene, views: Sequence[_ViewData], metrics: Sequence[str], model: str = "ivrom"
) -> Scores:
    """Render ``model`` at each view with ``scene``'s parameters; the metrics per view."""
    values: dict[str, list[float]] = {m: [] for m in metrics}
    for data in views:
        vs = scene.replace(camera=data.scene.camera)
        # One Prepared per transfer table: prepare() caches it, so the views of one evaluation
        # (and every evaluation with the same sigma_i_ratio) share classification and gradients.
        image = render(vs, model, prepared=prepare(vs)).image
        for m in metrics:
            values[m].append(float(_metric(m, data, image)))
    return Scores(tuple(d.view for d in views), {m: tuple(v) for m, v in values.items()})


def _floors(views: Sequence[_ViewData]) -> Scores:
    values: dict[str, list[float]] = {m: [] for m in REPORTED}
    for d in views:
        for m in REPORTED:
            values[m].append(
                float(noise_floor(m, reference=d.reference, reference_stderr=d.stderr, mask=d.mask))
            )
    return Scores(tuple(d.view for d in views), {m: tuple(v) for m, v in values.items()})


def score_views(
    scene: Scene,
    views: Sequence[View],
    *,
    settings: ReferenceSettings | None = None,
    model: str = "ivrom",
    context: ReferenceContext | None = None,
) -> Scores:
    """``relmse`` and ``flip_hdr`` of ``model`` against ``multiple`` at each view, exactly as
    :func:`calibrate` scores them (to check a written TOML, or score a hand-made one).

    Parameters
    ----------
    scene : Scene
    views : sequence of View
    settings : ReferenceSettings, optional
        The references' settings; default :meth:`ReferenceSettings.from_scene`.
    model : str
        An IVROM model (:data:`ivrom.render.MODELS`).
    context : ReferenceContext, optional
        Passed to :func:`reference.reference_cached`.

    Returns
    -------
    Scores
    """
    data, _ = _load_views(
        scene,
        views,
        settings=settings if settings is not None else ReferenceSettings.from_scene(scene),
        context=context,
    )
    return _score(scene, data, REPORTED, model)


class _Objective:
    """One model's training objective over the unit cube of its parameters, memoised (Powell
    revisits points) and counted.

    Parameters
    ----------
    scene : Scene
        Supplies every key not being fitted.
    views : sequence of _ViewData
        The training views.
    metric : str
        ``relmse`` or ``flip_hdr``.
    model : str
        The IVROM model rendered.
    parameters : tuple of Parameter
        The keys searched, in the order of the unit-cube coordinates.
    tick : callable
        Called once per new evaluation (the progress bar).
    """

    def __init__(
        self,
        scene: Scene,
        views: Sequence[_ViewData],
        metric: str,
        model: str,
        parameters: tuple[Parameter, ...],
        tick: Callable[[], None],
    ) -> None:
        self.scene = scene
        self.views = views
        self.metric = metric
        self.model = model
        self.parameters = parameters
        self.keys = {p.key for p in parameters}
        self.tick = tick
        self.memo: dict[tuple, float] = {}
        # Per setting of the keys held fixed: the lowest value seen and its keys (first wins).
        self.best: dict[tuple, tuple[float, dict[str, Any]]] = {}
        self.fixed: dict[str, Any] = {}

    def values(self, u: np.ndarray) -> dict[str, float]:
        """The key values at unit-cube point ``u``, shape (n_parameters,)."""
        return {p.key: p.from_unit(x) for p, x in zip(self.parameters, u, strict=True)}

    def at(self, values: dict[str, Any]) -> float:
        """The objective (mean metric over the views) at these key values."""
        key = tuple(sorted(values.items()))
        hit = self.memo.get(key)
        if hit is None:
            scene = _with_values(self.scene, values)
            hit = _score(scene, self.views, (self.metric,), self.model).mean(self.metric)
            self.memo[key] = hit
            self.tick()
            group = tuple(sorted((k, v) for k, v in values.items() if k not in self.keys))
            if group not in self.best or hit < self.best[group][0]:
                self.best[group] = (hit, dict(values))
        return hit

    def __call__(self, u: np.ndarray) -> float:
        return self.at({**self.values(u), **self.fixed})

    def fit(
        self, start: dict[str, Any], fixed: dict[str, Any], settings: CalibrationSettings
    ) -> Branch:
        """One bounded Powell run from ``start`` with the keys in ``fixed`` held; the branch's
        best point (Powell's result, or the start if nothing beat it)."""
        from scipy.optimize import minimize

        self.fixed = dict(fixed)
        before = len(self.memo)
        t0 = time.perf_counter()
        self.at({**{k: start[k] for k in self.keys}, **self.fixed})
        x0 = np.array([p.to_unit(start[p.key]) for p in self.parameters])
        res = minimize(
            self,
            x0,
            method="Powell",
            bounds=[(0.0, 1.0)] * len(x0),
            options={"xtol": settings.xtol, "ftol": settings.ftol, "maxfev": settings.max_evals},
        )
        best_f, values = self.best[tuple(sorted(self.fixed.items()))]
        return Branch(
            model=self.model,
            fixed=dict(self.fixed),
            objective=float(best_f),
            parameters={k: v for k, v in values.items() if k in self.keys},
            evaluations=len(self.memo) - before,
            seconds=time.perf_counter() - t0,
            message=str(res.message),
        )


def _progress(total: int, enabled: bool | None):
    from tqdm import tqdm

    disable = not sys.stderr.isatty() if enabled is None else not enabled
    return tqdm(total=total, unit="eval", desc="calibrate", file=sys.stderr, disable=disable)


def _rounded(branch: Branch, objective: _Objective, start: dict[str, Any]) -> dict[str, Any]:
    """The branch's parameters rounded to :data:`DIGITS` digits, or ``start`` should rounding
    make the training objective worse than where the fit began (it never reports a
    regression on the views it was fitted to)."""
    out: dict[str, Any] = {k: _round(v) for k, v in branch.parameters.items()}
    out.update(branch.fixed)
    start_values = {k: start[k] for k in out}
    if objective.at(out) > objective.at(start_values):
        return start_values
    return out


def _initial(scene: Scene, settings: CalibrationSettings, log: Callable[[str], None]) -> dict:
    """The scene's values of the fitted keys and of ``indirect_post``: the fit's start (a value
    outside its search range is logged; the search clips it)."""
    initial = {p.key: _current(scene, p.key) for p in settings.parameters}
    initial[POST_KEY] = scene.ivrom.indirect_post
    for p in settings.parameters:
        if not p.lower <= initial[p.key] <= p.upper:
            log(f"{p.key} = {initial[p.key]:g} lies outside [{p.lower:g}, {p.upper:g}]: clipped")
    return initial


def _split(views: Sequence[_ViewData], before: Scene, after: Scene, blinn_after: Scene) -> Split:
    """The views' scores before and after the fit, their noise floor, and the Blinn–Phong
    baseline's before (at ``before``'s values) and after its own fit."""
    return Split(
        before=_score(before, views, REPORTED),
        after=_score(after, views, REPORTED),
        floor=_floors(views),
        blinn_before=_score(before, views, REPORTED, "blinn-phong"),
        blinn_after=_score(blinn_after, views, REPORTED, "blinn-phong"),
    )


def calibrate(
    scene: Scene,
    settings: CalibrationSettings,
    *,
    context: ReferenceContext | None = None,
    log: Callable[[str], None] | None = None,
) -> CalibrationResult:
    """Fit IVROM's parameters to the reference's multiple scattering on the training views.

    The ``ivrom`` model is fitted over :attr:`CalibrationSettings.parameters` once per value of
    ``indirect_post``; the Blinn–Phong baseline is fitted too, over the keys it reads
    (``w_direct`` and ``specular_exponent``), so that its "after" is its own best, not IVROM's
    values.

    Parameters
    ----------
    scene : Scene
        Its values of the fitted keys are the start and the "before".
    settings : CalibrationSettings
    context : ReferenceContext, optional
        Passed to :func:`reference.reference_cached`; its ``progress`` also shows a tqdm bar of
        evaluations on stderr (default: when stderr is a terminal).
    log : callable, optional
        Receives one-line progress notes (default: stderr).

    Returns
    -------
    CalibrationResult
    """
    log = log or (lambda msg: print(f"ivrom calibrate: {msg}", file=sys.stderr, flush=True))
    t_start = time.perf_counter()
    progress = None if context is None else context.progress
    kw = dict(settings=settings.reference, context=context)
    train, used_variant = _load_views(scene, settings.train_views, **kw)
    test, _ = _load_views(scene, settings.test_views, **kw)
    reference_seconds = time.perf_counter() - t_start

    initial = _initial(scene, settings, log)
    posts = (initial[POST_KEY],)
    if settings.fit_indirect_post:
        posts += (not initial[POST_KEY],)
    blinn_parameters = tuple(p for p in settings.parameters if p.key in BLINN_PHONG_KEYS)
    metric = OBJECTIVES[settings.objective]

    t_fit = time.perf_counter()
    runs = len(posts) + (1 if blinn_parameters else 0)
    with _progress(settings.max_evals * runs, progress) as bar:
        tick = lambda: bar.update(1)  # noqa: E731
        objective = _Objective(scene, train, metric, "ivrom", settings.parameters, tick)
        branches = []
        for post in posts:
            branches.append(objective.fit(initial, {POST_KEY: post}, settings))
        # min() keeps the first of equals: a tie keeps the scene's own indirect_post.
        fitted = _rounded(min(branches, key=lambda b: b.objective), objective, initial)
        blinn_objective = _Objective(scene, train, metric, "blinn-phong", blinn_parameters, tick)
        blinn_fitted = {k: initial[k] for k in BLINN_PHONG_KEYS if k in initial}
        if blinn_parameters:
            branches.append(blinn_objective.fit(initial, {}, settings))
            blinn_fitted = _rounded(branches[-1], blinn_objective, initial)
    for b in branches:
        what = ", ".join(f"{k} = {_fmt(v)}" for k, v in b.fixed.items())
        log(
            f"{b.model}{f' ({what})' if what else ''}: {metric} {b.objective:.5g} after "
            f"{b.evaluations} evaluations, {b.seconds:.1f} s ({b.message})"
        )
    fit_seconds = time.perf_counter() - t_fit
    evaluations = len(objective.memo) + len(blinn_objective.memo)

    # The written scene carries the reference settings it was fitted against, so that
    # `ivrom compare` on it measures against the same reference by default.
    r = settings.reference
    used = replace(scene.reference, spp=r.spp, passes=r.passes, seed=r.seed)
    calibrated = _with_values(scene, fitted).replace(reference=used)
    before_scene = _with_values(scene, initial)
    blinn_scene = _with_values(scene, blinn_fitted)
    splits = {
        name: _split(views, before_scene, calibrated, blinn_scene)
        for name, views in (("train", train), ("test", test))
    }
    seconds = time.perf_counter() - t_start
    log(
        f"{evaluations} evaluations, fit {fit_seconds:.1f} s, references "
        f"{reference_seconds:.1f} s, total {seconds:.1f} s"
    )
    return CalibrationResult(
        scene=calibrated,
        settings=settings,
        initial=initial,
        parameters=fitted,
        blinn_phong_parameters=blinn_fitted,
        train=splits["train"],
        test=splits["test"],
        branches=tuple(branches),
        evaluations=evaluations,
        reference_seconds=reference_seconds,
        fit_seconds=fit_seconds,
        seconds=seconds,
        variant=used_variant,
    )


def summary_lines(result: CalibrationResult) -> list[str]:
    """The human-readable report: parameters before/after, then errors per split and model."""
    lines = [f"{'parameter':26s} {'before':>10s} {'after':>10s}"]
    for key, after in result.parameters.items():
        lines.append(f"{key:26s} {_fmt(result.initial[key]):>10s} {_fmt(after):>10s}")
    lines.append("")
    head = f"{'views':6s} {'model':12s}"
    for m in REPORTED:
        head += f" {m + ' before':>15s} {'after':>9s} {'floor':>9s}"
    lines.append(head)
    for name in ("train", "test"):
        split: Split = getattr(result, name)
        for model, b, a in (
            ("ivrom", split.before, split.after),
            ("blinn-phong", split.blinn_before, split.blinn_after),
        ):
            row = f"{name:6s} {model:12s}"
            for m in REPORTED:
                row += f" {b.mean(m):15.4g} {a.mean(m):9.4g} {split.floor.mean(m):9.2g}"
            lines.append(row)
    lines.append(
        f"objective {result.settings.objective}; {result.evaluations} evaluations; "
        f"{result.seconds:.1f} s (references {result.reference_seconds:.1f} s, "
        f"fit {result.fit_seconds:.1f} s)"
    )
    return lines
