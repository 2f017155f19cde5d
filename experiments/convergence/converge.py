"""``ivrom converge``: IVROM's error split into its optical model's part and its discretization's.

IVROM's error against the Mitsuba reference mixes what its optical model leaves out with what the
Shear-Warp's grids (one-voxel slabs, one intermediate pixel per voxel column, light buffers on
the voxel grid) add. ``ivrom.refine = m`` (:mod:`ivrom.refinement`) refines every one of those
grids together on the field Mitsuba interpolates, with every length of the model itself kept in
world units, so each row's images converge to one continuum image as ``m → ∞``. This module
renders every row of the comparison (:data:`experiments.comparison.compare.ROWS`, and the opt-in
rows when named) at a few levels ``m`` against *one* reference, scores every level on the same
pixels (the coarsest level's mask), and extrapolates the *images*
(:mod:`experiments.convergence.continuum`):

- **model error**: every metric of the continuum image against the reference, with the
  reference's noise floor; an error within :data:`experiments.comparison.verdict.RESOLVED_FACTOR`
  floors is reported as not resolved (never below zero);
- **discretization** of level ``m``: the metric of that level's image against the continuum.

Both are non-negative. relMSE's split adds up with its cross term, all in the reference's
weights: ``relMSE(I_m, R) = model + discretization + cross`` exactly
(:func:`experiments.convergence.continuum.split_error`); the energy ratio splits as a product.

Reading the numbers
-------------------
The images are deterministic, so the continuum carries none of the reference's noise; the model
error does, and moves from one reference seed to the next by about the row's ``relmse_floor``.
The order is fitted from the finest three levels' image differences,
``‖I_a − I_b‖ / ‖I_b − I_c‖ = r^p``; its per-pixel quartiles (``order_spread``) say how
uniformly the image converges, and with four levels or more ``orders`` gives the order of every
three successive levels, so that a coarse level outside the asymptotic range shows. Where the
differences do not shrink, or shrink slower than first order
(:data:`experiments.convergence.continuum.MIN_ORDER`), no order is fitted, the finest level stands
for the continuum and the row is flagged: add a finer level (``--levels 1,2,4,8``).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import sys
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from experiments.comparison.compare import (
    ALL_ROW_NAMES,
    Comparison,
    compare,
    select_rows,
)
from experiments.comparison.metrics import compute_metrics
from experiments.comparison.verdict import RESOLVED_FACTOR
from experiments.convergence.continuum import (
    ASSUMED_ORDER,
    DIFFERENCE_RTOL,
    MIN_ALIGNMENT,
    ImageExtrapolation,
    Split,
    extrapolate_images,
    relative_weights,
    split_error,
)
from ivrom.errors import InputError
from ivrom.refinement import MAX_REFINE
from ivrom.render import check_budget
from ivrom.scene import Scene

if TYPE_CHECKING:
    from reference.settings import ReferenceSettings

__all__ = [
    "ASSUMED_ORDER",
    "DEFAULT_LEVELS",
    "DIFFERENCE_RTOL",
    "MIN_ORDER",
    "QUANTITIES",
    "Convergence",
    "Extrapolation",
    "LevelResult",
    "RowConvergence",
    "check_levels",
    "converge",
    "converge_schema",
    "format_table",
    "parse_levels",
    "richardson",
    "row_figure",
    "write_continuum_images",
    "write_plots",
]

#: The refinement levels compared by default: constant ratio 2, cost 1 + 8 + 64 + 512 level-1
#: renders. Four levels, because level 1 is often outside the asymptotic range (its silhouettes
#: oscillate against level 2's: docs/convergence.md §3): the continuum comes from 2, 4, 8.
DEFAULT_LEVELS = (1, 2, 4, 8)

#: The quantities of the split's summary (:func:`experiments.comparison.metrics.compute_metrics`
#: keys).
QUANTITIES = ("relmse_corrected", "energy_ratio")


#: Observed orders of a scalar below this are not trusted (:func:`richardson`): a squared
#: metric of a first-order scheme converges at an order between 1 and 2, a linear one at 1 at
#: worst, and half of that is the least the formula is trusted with.
MIN_ORDER = 0.5


# --------------------------------------------------------------------------------------------
# Richardson extrapolation of a scalar
@dataclass(frozen=True)
class Extrapolation:
    """A scalar sequence extrapolated to ``m → ∞`` (:func:`richardson`).

    Attributes
    ----------
    order : float or None
        The convergence order ``p`` used (observed from three levels, or assumed from two);
        ``None`` where none could be fitted.
    continuum : float or None
        The extrapolated value (the finest level's where no order was fitted); ``None`` where a
        level's value is missing.
    order_assumed : bool
        Whether ``order`` is :data:`ASSUMED_ORDER` rather than observed (two levels only).
    converged : bool or None
        Whether the differences between successive levels shrink (``True`` also when the last
        difference is zero to :data:`DIFFERENCE_RTOL`); ``None`` where two levels cannot tell.
    """

    order: float | None
    continuum: float | None
    order_assumed: bool
    converged: bool | None


def richardson(
    values: Sequence[float | None],
    ratio: float,
    *,
    assumed_order: float = ASSUMED_ORDER,
    rtol: float = DIFFERENCE_RTOL,
) -> Extrapolation:
    """Richardson extrapolation of a scalar sequence computed at levels of constant ratio.

    The scalar form of :func:`experiments.convergence.continuum.extrapolate_images`, for one
    quantity measured at each level (a metric that is linear in the image, such as an energy,
    extrapolates to the same value as the image does). ``ivrom converge`` extrapolates the images,
    not its metrics: a squared metric's levels mix the model's error with the grid's
    (``|e|² + 2⟨e, C⟩hᵖ + |C|²h²ᵖ``) and its extrapolation does not split them.

    Models ``e_m = e∞ + C·m^(−p)``. From the last three values ``e_a, e_b, e_c`` (coarse to
    fine), with ``q = (e_a − e_b) / (e_b − e_c)``::

        p  = log(q) / log(r)
        e∞ = e_c − (e_b − e_c) / (r^p − 1)      (r^p = q)

    The cases:

    - three or more levels, ``q > 1`` (same-sign differences that shrink): the observed order and
      ``e∞``; ``converged`` is true;
    - ``|e_b − e_c|`` zero to ``rtol`` of the largest |value|: no order, ``e∞ = e_c``,
      ``converged`` true (the sequence has stopped moving);
    - ``q ≤ 0`` (the differences change sign, or the first is zero while the last is not): no
      order, ``e∞ = e_c``; ``converged`` tells whether ``|e_b − e_c| < |e_a − e_b|``;
    - ``0 < q < r^MIN_ORDER`` (same-sign differences that do not shrink, or shrink slower than
      order ``MIN_ORDER``: not yet in the asymptotic range, where the formula would extrapolate
      far beyond the data, e.g. the phantom's shadow energy 0.9895, 0.9942, 0.9986 gives
      ``p = 0.14`` and ``e∞ = 1.04``): no order, ``e∞ = e_c``, ``converged`` false;
    - two levels: the order cannot be observed, so ``p = assumed_order`` (first order, the slab
      and pixel discretizations' own) with ``order_assumed`` true and ``converged`` ``None``;
      a quantity converging faster (relMSE of an exact model goes as ``h^{2p}``) is then
      over-extrapolated, which three levels avoid. A zero difference gives no order and
      ``e∞ = e_b`` as above.

    Parameters
    ----------
    values : sequence of float or None, length ≥ 2
        The quantity at each level, coarse to fine (dimensionless).
    ratio : float
        The constant ratio ``r > 1`` between successive levels.
    assumed_order : float
        ``p`` used with two levels.
    rtol : float
        Differences below ``rtol · max|values|`` count as zero.

    Returns
    -------
    Extrapolation
        All ``None`` (flags false) when a value is missing.
    """
    if len(values) < 2:
        raise InputError("richardson: needs at least two levels")
    if not ratio > 1:
        raise InputError(f"richardson: the level ratio must exceed 1, got {ratio}")
    if any(v is None or not math.isfinite(v) for v in values):
        return Extrapolation(order=None, continuum=None, order_assumed=False, converged=None)
    e = [float(v) for v in values]
    tol = rtol * max(abs(v) for v in e)
    d_last = e[-2] - e[-1]
    if len(e) == 2:
        if abs(d_last) <= tol:
            return Extrapolation(None, e[-1], order_assumed=False, converged=True)
        continuum = e[-1] - d_last / (ratio**assumed_order - 1)
        return Extrapolation(assumed_order, continuum, order_assumed=True, converged=None)
    e_a, e_b, e_c = e[-3:]
    d_first = e_a - e_b
    if abs(d_last) <= tol:
        return Extrapolation(None, e_c, order_assumed=False, converged=True)
    q = d_first / d_last
    if q <= 0:
        shrinking = abs(d_last) < abs(d_first)
        return Extrapolation(None, e_c, order_assumed=False, converged=shrinking)
    if q < ratio**MIN_ORDER:
        return Extrapolation(None, e_c, order_assumed=False, converged=False)
    # r^p equals q exactly; dividing by q − 1 rather than r**p − 1 skips a log/exp round trip.
    return Extrapolation(
        order=math.log(q) / math.log(ratio),
        continuum=e_c - d_last / (q - 1),
        order_assumed=False,
        converged=True,
    )


def check_levels(levels: Sequence[int], *, where: str = "levels") -> tuple[int, ...]:
    """Validate refinement levels: ≥ 2 strictly increasing integers in ``1..MAX_REFINE`` with a
    constant ratio (``1,2,4``, ``2,4,8`` or ``1,2,4,8``; any two, such as ``1,3``).

    Parameters
    ----------
    levels : sequence of int
    where : str
        What the message names (``--levels`` on the command line).

    Raises
    ------
    InputError
        A one-line message naming the problem.
    """
    levels = tuple(levels)
    shown = ",".join(str(m) for m in levels)
    if any(isinstance(m, bool) or not isinstance(m, int) for m in levels):
        raise InputError(f"{where}: expected integers, got {shown}")
    if len(levels) < 2:
        raise InputError(f"{where}: need at least two refinement levels, got {shown!r}")
    if any(not 1 <= m <= MAX_REFINE for m in levels):
        raise InputError(f"{where}: every level must lie in 1..{MAX_REFINE}, got {shown}")
    if any(b <= a for a, b in itertools.pairwise(levels)):
        raise InputError(f"{where}: levels must be strictly increasing, got {shown}")
    # Integer test of l[i]/l[i−1] == l[i+1]/l[i], exact where a float ratio would not be.
    if any(b * b != a * c for a, b, c in zip(levels, levels[1:], levels[2:], strict=False)):
        raise InputError(
            f"{where}: Richardson extrapolation needs a constant ratio between levels "
            f"(e.g. 1,2,4 or 2,4,8), got {shown}"
        )
    return levels


def parse_levels(text: str, *, where: str = "--levels") -> tuple[int, ...]:
    """``"1,2,4"`` → ``(1, 2, 4)``, validated by :func:`check_levels`.

    Raises
    ------
    InputError
        A one-line message naming the problem.
    """
    levels = []
    for item in text.split(","):
        try:
            levels.append(int(item.strip()))
        except ValueError:
            raise InputError(
                f"{where}: expected comma-separated integers such as 1,2,4, got {item.strip()!r}"
            ) from None
    return check_levels(levels, where=where)


# --------------------------------------------------------------------------------------------
# The study
@dataclass(frozen=True)
class LevelResult:
    """One row at one level.

    Attributes
    ----------
    refine : int
        The level ``m``.
    relmse, relmse_corrected : float or None
        relMSE against the reference estimator, and with the reference's noise removed
        (dimensionless).
    energy_ratio : float or None
        ``Σ IVROM / Σ reference`` over the scored pixels (dimensionless; 1 is unbiased).
    seconds : float
        The row's IVROM render time at this level, s (its preprocessing excluded).
    split : Split or None
        The level's relMSE split at the continuum image
        (:func:`experiments.convergence.continuum.split_error`).
    discretization : dict
        Every metric of this level against the continuum image (the continuum as the
        reference; ``relmse`` in the reference's weights, :attr:`split`'s); empty where the
        continuum is black.
    """

    refine: int
    relmse: float | None
    relmse_corrected: float | None
    energy_ratio: float | None
    seconds: float
    split: Split | None = None
    discretization: dict[str, float | None] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        s = self.split
        return {
            "refine": self.refine,
            "relmse": self.relmse,
            "relmse_corrected": self.relmse_corrected,
            "energy_ratio": self.energy_ratio,
            "seconds": self.seconds,
            "discretization": dict(self.discretization),
            "cross": None if s is None else s.cross,
            "share": None if s is None else s.share,
        }


@dataclass(frozen=True)
class RowConvergence:
    """One row across the levels: its continuum image and the split of its error.

    Attributes
    ----------
    name : str
        The row (:data:`experiments.comparison.compare.ROWS` or an opt-in row).
    levels : tuple of LevelResult
        Coarse to fine.
    extrapolation : ImageExtrapolation
        The continuum image and the order it was extrapolated with.
    model : dict
        Every metric of the continuum image against the reference estimator, with the
        reference's noise floor (:func:`experiments.comparison.metrics.compute_metrics` keys): the
        model's own error.
    relmse_floor : float or None
        What relMSE reads for a perfect image given the reference's noise (one reference, one
        mask: the same at every level).
    """

    name: str
    levels: tuple[LevelResult, ...]
    extrapolation: ImageExtrapolation
    model: dict[str, float | None]
    relmse_floor: float | None

    def values(self, quantity: str) -> list[float | None]:
        """A level quantity (``relmse_corrected``, ``energy_ratio``, …) at each level."""
        return [getattr(level, quantity) for level in self.levels]

    @property
    def model_resolved(self) -> bool | None:
        """Whether the continuum's noise-corrected relMSE exceeds
        :data:`experiments.comparison.verdict.RESOLVED_FACTOR` times the noise floor; None without
        one."""
        corrected, floor = self.model.get("relmse_corrected"), self.relmse_floor
        if corrected is None or floor is None:
            return None
        return corrected > RESOLVED_FACTOR * floor

    def continuum(self, quantity: str) -> float | None:
        """The model's error: the continuum image's ``quantity`` against the reference;
        ``relmse_corrected`` is clipped at 0 (an error below the reference's noise)."""
        value = self.model.get(quantity)
        if quantity == "relmse_corrected" and value is not None:
            return max(value, 0.0)
        return value

    def discretization(self, quantity: str) -> float | None:
        """The coarsest level's discretization: its relMSE against the continuum image
        (``relmse_corrected``: the continuum has no noise to remove) or its energy over the
        continuum's (``energy_ratio``)."""
        split = self.levels[0].split
        if split is None:
            return None
        if quantity == "energy_ratio":
            return split.energy_discretization
        return split.discretization

    def to_json(self) -> dict[str, Any]:
        ex = self.extrapolation
        return {
            "levels": [level.to_json() for level in self.levels],
            "order": ex.order,
            "orders": list(ex.orders),
            "order_assumed": ex.order_assumed,
            "alignment": ex.alignment,
            "order_spread": None if ex.order_spread is None else list(ex.order_spread),
            "converged": ex.converged,
            "differences": list(ex.differences),
            "clipped": ex.clipped,
            "model": dict(self.model),
            "model_resolved": self.model_resolved,
            "continuum": {q: self.continuum(q) for q in QUANTITIES},
            "discretization": {q: self.discretization(q) for q in QUANTITIES},
            "relmse_floor": self.relmse_floor,
        }


@dataclass(frozen=True)
class Convergence:
    """Every chosen row at every level against one reference.

    Attributes
    ----------
    scene : Scene
        The scene at its own ``ivrom.refine`` (each level overrides it).
    levels : tuple of int
        The refinement levels, coarse to fine.
    rows : tuple of RowConvergence
        In :data:`experiments.comparison.compare.ROWS` order, then the opt-in rows.
    reference : dict
        ``spp, passes, variant, key, cached`` of the one reference (``cached``: whether the
        coarsest level found it in the cache).
    comparisons : tuple of Comparison
        The comparison at each level (images, mask, reference).
    """

    scene: Scene
    levels: tuple[int, ...]
    rows: tuple[RowConvergence, ...]
    reference: dict[str, Any]
    comparisons: tuple[Comparison, ...]

    def row(self, name: str) -> RowConvergence:
        for r in self.rows:
            if r.name == name:
                return r
        raise KeyError(name)

    def to_json(self) -> dict[str, Any]:
        """``converge.json`` (schema: ``experiments/schemas/converge.schema.json``)."""
        return {
            "rows": {r.name: r.to_json() for r in self.rows},
            "reference": dict(self.reference),
            "scene": self.scene.name,
            "scene_hash": self.scene.content_hash(),
            "levels": list(self.levels),
        }


def converge_schema() -> dict[str, Any]:
    """The JSON Schema of ``converge.json``: ``experiments/schemas/converge.schema.json`` with
    the rows' names (:data:`experiments.comparison.compare.ALL_ROW_NAMES`, which the model registry
    extends) filled in."""
    text = (resources.files("experiments") / "schemas" / "converge.schema.json").read_text()
    schema = json.loads(text)
    schema["properties"]["rows"]["propertyNames"] = {"enum": list(ALL_ROW_NAMES)}
    return schema


@contextlib.contextmanager
def _reference_store(cache_dir, use_cache: bool) -> Iterator[tuple[Any, bool]]:
    """The cache folder the levels share, and whether to use it.

    Without the cache every level would render its own reference; a temporary folder, removed
    afterwards, makes the first level's render the one every later level scores against while
    storing nothing.
    """
    if use_cache:
        yield cache_dir, True
        return
    with tempfile.TemporaryDirectory(prefix="ivrom-converge-") as tmp:
        yield tmp, True


def _note(enabled: bool, message: str) -> None:
    if enabled:
        print(f"ivrom converge: {message}", file=sys.stderr, flush=True)


def _against_continuum(continuum: np.ndarray, image: np.ndarray, mask: np.ndarray, split: Split):
    """Every metric of a level against the continuum image, ``relmse`` in the reference's
    weights (so that it is :attr:`Split.discretization`); empty where the continuum is black."""
    if not float(continuum[mask].mean()) > 0.0:
        return {}
    values = compute_metrics(continuum, image, mask=mask)
    values["relmse"] = split.discretization
    return {k: v for k, v in values.items() if v is not None}


def _row_convergence(name: str, levels, comparisons: Sequence[Comparison]) -> RowConvergence:
    """One row's continuum image, model error and per-level split."""
    first = comparisons[0]
    row = first.row(name)
    estimator = row.row.reference_estimator
    target = first.reference.mean[estimator]
    stderr = first.reference.stderr[estimator]
    mask = first.mask
    weights = relative_weights(target, mask)
    images = [c.row(name).image for c in comparisons]
    ratio = levels[1] / levels[0]
    ex = extrapolate_images(images, ratio, weights)
    model = compute_metrics(target, ex.continuum, reference_stderr=stderr, mask=mask)
    per_level = []
    for m, c, image in zip(levels, comparisons, images, strict=True):
        r = c.row(name)
        split = split_error(image, ex.continuum, target, weights)
        per_level.append(
            LevelResult(
                refine=m,
                relmse=r.metrics["relmse"],
                relmse_corrected=r.metrics["relmse_corrected"],
                energy_ratio=r.metrics["energy_ratio"],
                seconds=float(r.ivrom_seconds),
                split=split,
                discretization=_against_continuum(ex.continuum, image, mask, split),
            )
        )
    floor = row.metrics.get("relmse_floor")
    if floor is None:
        floor = row.floors.get("relmse_floor")
    return RowConvergence(
        name=name,
        levels=tuple(per_level),
        extrapolation=ex,
        model=model,
        relmse_floor=floor,
    )


def converge(
    scene: Scene,
    *,
    levels: Sequence[int] = DEFAULT_LEVELS,
    rows: Sequence[str] | None = None,
    settings: ReferenceSettings | None = None,
    cache_dir=None,
    use_cache: bool = True,
    variant: str | None = None,
    threads: int | None = None,
    progress: bool | None = None,
) -> Convergence:
    """Render the comparison's rows at each refinement level and extrapolate their images to
    ``m → ∞`` (:mod:`experiments.convergence.continuum`).

    Each level is :func:`experiments.comparison.compare.compare` of the scene with ``ivrom.refine =
    m``; the reference's cache key ignores ``[ivrom]``, so every level scores against the one
    reference, and the later levels score the coarsest level's mask.

    Parameters
    ----------
    scene : Scene
    levels : sequence of int
        Refinement levels (:func:`check_levels`), coarse to fine.
    rows : sequence of str, optional
        Row names (default: all of :data:`experiments.comparison.compare.ROWS`; opt-in rows by
        name).
    settings : ReferenceSettings, optional
        The reference's settings; default :meth:`reference.ReferenceSettings.from_scene` (the
        scene's ``[reference]`` table).
    cache_dir, use_cache : optional
        The reference cache; without it the reference is rendered once into a temporary
        folder and stored nowhere.
    variant, threads
        Passed to :func:`experiments.comparison.compare.compare`.
    progress : bool, optional
        One line per level and row on stderr, and the reference's progress bar (default: when
        stderr is a terminal).

    Returns
    -------
    Convergence

    Raises
    ------
    InputError
        Bad levels, an unknown row, or a level the scene refuses (its image too large).
    """
    levels = check_levels(levels)
    chosen = [r.name for r in select_rows(rows)]
    # Every level's scene is validated, and its memory and work budgeted, before anything
    # renders: the finest level is the one a budget refuses.
    scenes = [scene.with_overrides([f"ivrom.refine={m}"]) for m in levels]
    for level_scene in scenes:
        check_budget(level_scene)
    show = sys.stderr.isatty() if progress is None else progress
    comparisons: list[Comparison] = []
    from reference.context import ReferenceContext

    with _reference_store(cache_dir, use_cache) as (store, cached_store):
        for m, level_scene in zip(levels, scenes, strict=True):
            c = compare(
                level_scene,
                rows=chosen,
                settings=settings,
                context=ReferenceContext(store, cached_store, variant, threads, progress),
                mask=comparisons[0].mask if comparisons else None,
            )
            if comparisons and c.reference_key != comparisons[0].reference_key:
                raise RuntimeError(
                    f"level {m} scored a different reference ({c.reference_key}) than level "
                    f"{levels[0]} ({comparisons[0].reference_key})"
                )
            comparisons.append(c)
            for r in c.rows:
                _note(
                    show,
                    f"level {m}: {r.name:11s} relmse_corrected "
                    f"{_fmt(r.metrics['relmse_corrected'])}  energy_ratio "
                    f"{_fmt(r.metrics['energy_ratio'])}  {r.ivrom_seconds:.3f} s",
                )
    results = [_row_convergence(name, levels, comparisons) for name in chosen]
    ref = comparisons[0].reference
    prov = ref.provenance
    reference = {
        "spp": int(prov["spp"]),
        "passes": int(prov["passes"]),
        "variant": str(prov.get("variant", "")),
        "key": comparisons[0].reference_key,
        "cached": bool(ref.cached),
    }
    return Convergence(
        scene=scene,
        levels=levels,
        rows=tuple(results),
        reference=reference,
        comparisons=tuple(comparisons),
    )


def write_continuum_images(convergence: Convergence, out_dir: str | Path) -> list[Path]:
    """Write every row's continuum image as ``continuum-ROW.exr`` (RGB radiance and the scored
    pixels as ``mask.Y``; the header records the levels and the order).

    Returns
    -------
    list of Path
    """
    from experiments.comparison.metrics import MASK_CHANNEL
    from ivrom.exr import write_exr

    mask = convergence.comparisons[0].mask.astype(np.float32)
    written = []
    for r in convergence.rows:
        path = Path(out_dir) / f"continuum-{r.name}.exr"
        image = r.extrapolation.continuum
        channels = {c: image[..., i] for i, c in enumerate("RGB")}
        channels[MASK_CHANNEL] = mask
        provenance = {
            "scene": convergence.scene.name,
            "scene_hash": convergence.scene.content_hash(),
            "row": r.name,
            "levels": list(convergence.levels),
            "order": r.extrapolation.order,
            "order_assumed": r.extrapolation.order_assumed,
            "reference_key": convergence.reference["key"],
        }
        write_exr(path, channels, {"ivrom_continuum": provenance})
        written.append(path)
    return written


# --------------------------------------------------------------------------------------------
# Output: plots and the table
def _fmt(value: float | None, spec: str = ".4g") -> str:
    return "–" if value is None else format(value, spec)


def _positive(xs: Sequence[int], ys: Sequence[float | None]) -> tuple[list[int], list[float]]:
    pairs = [(x, y) for x, y in zip(xs, ys, strict=True) if y is not None and y > 0]
    return [p[0] for p in pairs], [p[1] for p in pairs]


def _log_axes(ax, levels, ylabel: str, title: str) -> None:
    from matplotlib.ticker import NullLocator

    ax.set_xscale("log")
    ax.set_xticks(list(levels), [str(m) for m in levels])
    # A log axis spanning under a decade labels its minor ticks too; the levels are the ticks.
    ax.xaxis.set_minor_locator(NullLocator())
    ax.set_xlabel("refinement level m", fontsize=9)
    ax.set_ylabel(ylabel, fontsize=9)
    ax.set_title(title, fontsize=9)
    ax.tick_params(labelsize=8)
    ax.grid(True, which="major", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")


def _error_panel(ax, levels, r: RowConvergence) -> None:
    """relMSE of each level against the reference and against the continuum, the model's error
    (dashed) and the reference's noise floor (dotted), log-log."""
    xs, total = _positive(levels, [lv.split.total if lv.split else None for lv in r.levels])
    if total:
        ax.plot(xs, total, "o-", color="C0", label="level vs reference")
    disc = [lv.split.discretization if lv.split else None for lv in r.levels]
    xs_d, shown = _positive(levels, disc)
    if shown:
        ax.plot(xs_d, shown, "s-", color="C2", label="level vs continuum")
    model = r.model.get("relmse")
    if model is not None and model > 0:
        ax.axhline(model, color="C1", linestyle="--", label=f"continuum vs reference {model:.3g}")
    floor = r.relmse_floor
    if floor is not None and floor > 0:
        ax.axhline(floor, color="0.4", linestyle=":", label=f"reference noise floor {floor:.3g}")
    if total or shown or (model or 0) > 0:
        ax.set_yscale("log")
    _log_axes(ax, levels, "relMSE", _title(r))


def _energy_panel(ax, levels, r: RowConvergence) -> None:
    """``|Σ I_m / Σ R − 1|`` per level and the continuum's, log-log."""
    energy = [None if e is None else abs(e - 1) for e in r.values("energy_ratio")]
    xs, shown = _positive(levels, energy)
    if shown:
        ax.plot(xs, shown, "o-", color="C0", label="level vs reference")
    cont = r.continuum("energy_ratio")
    if cont is not None and abs(cont - 1) > 0:
        ax.axhline(abs(cont - 1), color="C1", linestyle="--", label=f"continuum: ratio {cont:.3g}")
    if shown or (cont is not None and abs(cont - 1) > 0):
        ax.set_yscale("log")
    _log_axes(ax, levels, "|Σx / Σr − 1|", "energy ratio's distance from 1")


def row_figure(convergence: Convergence, name: str):
    """The convergence plot of one row, a ``matplotlib.figure.Figure`` at print size.

    Two log-log panels against the level: relMSE of each level against the reference (total)
    and against the continuum image (discretization), with the continuum's own relMSE (the
    model's error, dashed) and the reference's noise floor (dotted); and ``|energy_ratio − 1|``
    of each level with the continuum's. Every text is at least 8 pt.
    """
    from matplotlib.figure import Figure

    from experiments.figures import PAGE_WIDTH_IN, figure_style, plain_text

    r = convergence.row(name)
    levels = list(convergence.levels)
    with figure_style():
        fig = Figure(figsize=(PAGE_WIDTH_IN, 3.2), layout="constrained")
        ax_rel, ax_energy = fig.subplots(1, 2)
        _error_panel(ax_rel, levels, r)
        _energy_panel(ax_energy, levels, r)
        fig.suptitle(
            f"{plain_text(convergence.scene.name)}: row {r.name}, "
            "IVROM against its refinement levels"
        )
    return fig


def write_plots(convergence: Convergence, out_dir: str | Path) -> list[Path]:
    """Write :func:`row_figure` as ``converge-ROW.png`` and ``converge-ROW.svg`` for every row
    (:func:`experiments.figures.save_figure`).

    Returns
    -------
    list of Path
        The files written, PNG then SVG per row.
    """
    from experiments.figures import save_figure

    out = Path(out_dir)
    written = []
    for r in convergence.rows:
        written += save_figure(row_figure(convergence, r.name), out / f"converge-{r.name}.png")
    return written


def _order_text(ex: ImageExtrapolation) -> str:
    if ex.order is None:
        if ex.converged is False:
            return "no order, not converging"
        if ex.alignment is not None and ex.alignment < MIN_ALIGNMENT:
            return f"no order: levels oscillate (cosine {ex.alignment:.2f})"
        return "no order"
    text = f"order {ex.order:.2f}" + (" (assumed)" if ex.order_assumed else "")
    if ex.order_spread is not None:
        text += f", pixels {ex.order_spread[0]:.2f}–{ex.order_spread[1]:.2f}"
    if len(ex.orders) > 1:
        text += ", coarser " + "/".join(_fmt(p, ".2f") for p in ex.orders[:-1])
    return text


def _title(r: RowConvergence) -> str:
    return f"images: {_order_text(r.extrapolation)}"


def _model_cell(r: RowConvergence) -> str:
    value = r.continuum("relmse_corrected")
    if value is None:
        return "–"
    if r.model_resolved is False:
        floor = r.relmse_floor or 0.0
        return f"≤{RESOLVED_FACTOR * floor:.2g}"
    return _fmt(value, ".3g")


def format_table(convergence: Convergence) -> list[str]:
    """The compact table: per row the levels' noise-corrected relMSE, the order fitted from the
    images (with its per-pixel quartiles), the model's error (the continuum's relMSE, noise
    removed; ``≤ x`` where it is within the noise), the coarsest level's discretization (its
    relMSE against the continuum), the cross term that makes the two add up, the
    discretization's share, and the energy ratios of the coarsest level and of the continuum."""
    levels = convergence.levels
    head = f"{'row':12s} " + " ".join(f"{f'm={m}':>8s}" for m in levels)
    head += (
        f" {'order':>6s} {'cos':>5s} {'pixels':>11s} {'model':>8s} {'discret.':>8s} {'cross':>8s}"
        f" {'share':>6s} {'energy':>6s} {'cont.':>6s}"
    )
    lines = [head]
    for r in convergence.rows:
        ex = r.extrapolation
        vals = " ".join(f"{_fmt(v, '.3g'):>8s}" for v in r.values("relmse_corrected"))
        if ex.order is None and ex.converged is False:
            order = "–!"
        elif ex.order is None:
            # The finest triple's observed order, not used for the continuum.
            order = "–" if not ex.orders or ex.orders[-1] is None else f"({ex.orders[-1]:.2f})"
        else:
            order = f"{ex.order:.2f}" + ("*" if ex.order_assumed else "")
        spread = "–" if ex.order_spread is None else "{:.2f}–{:.2f}".format(*ex.order_spread)
        split = r.levels[0].split
        cross = "–" if split is None else _fmt(split.cross, ".2g")
        share = "–" if split is None or split.share is None else f"{100 * split.share:.0f}%"
        lines.append(
            f"{r.name:12s} {vals} {order:>6s} {_fmt(ex.alignment, '.2f'):>5s} {spread:>11s} "
            f"{_model_cell(r):>8s} "
            f"{_fmt(r.discretization('relmse_corrected'), '.3g'):>8s} {cross:>8s} {share:>6s} "
            f"{_fmt(r.values('energy_ratio')[0], '.3f'):>6s} "
            f"{_fmt(r.continuum('energy_ratio'), '.3f'):>6s}"
        )
    every = [r.extrapolation for r in convergence.rows]
    for r in convergence.rows:
        if len(r.extrapolation.orders) > 1:
            shown = ", ".join(_fmt(p, ".2f") for p in r.extrapolation.orders)
            lines.append(f"{r.name}: orders of successive level triples {shown}")
    if any(ex.order_assumed for ex in every):
        lines.append("* order assumed (two levels): give three levels to observe it")
    if any(ex.order is None and ex.converged is False for ex in every):
        lines.append("! not converging: the differences between levels do not shrink")
    if any(ex.order is None and ex.converged for ex in every):
        lines.append(
            "(p) or –: no order fitted, the levels are not in the asymptotic range (differences "
            f"shrink slower than first order or point different ways, cos < {MIN_ALIGNMENT:g}); "
            "(p) is the order their norms show; the finest level stands for the continuum: add a "
            "finer level (odd and even levels differ in sign, docs/convergence.md §3)"
        )
    if any(r.model_resolved is False for r in convergence.rows):
        lines.append(
            f"≤ x: the continuum is within {RESOLVED_FACTOR:g} noise floors of the reference "
            "(no model error resolved at this spp)"
        )
    return lines
