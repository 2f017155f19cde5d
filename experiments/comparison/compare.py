"""The comparator: IVROM's decomposed approximations scored against Mitsuba, with noise floors.

docs/design.md §5: each row pairs one IVROM model with the Mitsuba estimator it approximates.

| row           | IVROM                   | reference estimator   |
|---------------|-------------------------|-----------------------|
| shadow        | direct, w_direct = 0    | single                |
| direct        | direct                  | single                |
| indirect      | indirect                | multiple − single     |
| ivrom         | ivrom                   | multiple              |
| blinn-phong   | blinn-phong             | multiple              |
| absorption    | absorption              | multiple              |

Opt-in rows (``--rows``; not in :data:`ROWS`, so the default comparison, ``ivrom regress``'s
baselines and ``make test`` are unchanged): the alternatives to IVROM's indirect term, each
against multiple − single like ``indirect`` (docs/tracking.md).

| row           | IVROM                   | reference estimator   |
|---------------|-------------------------|-----------------------|
| kniss         | kniss                   | multiple − single     |
| oz            | oz                      | multiple − single     |
"""

from __future__ import annotations

import platform
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from experiments.comparison import metrics as _metrics
from experiments.comparison.metrics import compute_floors, compute_metrics, metric_library_versions
from ivrom import __version__, prepare, render
from ivrom.errors import InputError
from ivrom.models import INDIRECT_MODELS
from ivrom.provenance import project_commit
from ivrom.scene import Scene

if TYPE_CHECKING:
    from reference.context import ReferenceContext
    from reference.settings import ReferenceSettings

__all__ = ["EXTRA_ROWS", "ROWS", "Comparison", "Row", "RowResult", "compare", "medium_mask"]


@dataclass(frozen=True)
class Row:
    """One line of the decomposition: an IVROM model, its overrides, the matching estimator."""

    name: str
    ivrom_model: str
    reference_estimator: str
    overrides: tuple[str, ...] = ()


ROWS: tuple[Row, ...] = (
    Row("shadow", "direct", "single", ("ivrom.w_direct=0",)),
    Row("direct", "direct", "single"),
    Row("indirect", "indirect", "multiple_only"),
    Row("ivrom", "ivrom", "multiple"),
    Row("blinn-phong", "blinn-phong", "multiple"),
    Row("absorption", "absorption", "multiple"),
)
#: Rows run only when named (``--rows``, a sweep file's ``rows``): see the module. One per
#: indirect model besides IVROM's own (:data:`ivrom.models.INDIRECT_MODELS`), so that a model
#: registered there is a row, scored by ``ivrom study``, without a line here.
EXTRA_ROWS: tuple[Row, ...] = tuple(
    Row(m, m, "multiple_only")
    for m in INDIRECT_MODELS
    if m not in {r.ivrom_model for r in ROWS if not r.overrides}
)
ROW_NAMES = tuple(r.name for r in ROWS)
ALL_ROW_NAMES = ROW_NAMES + tuple(r.name for r in EXTRA_ROWS)


@dataclass(frozen=True)
class RowResult:
    """A row's IVROM image and its metrics against the reference estimator.

    Attributes
    ----------
    image : ndarray, shape (H, W, 3)
        The IVROM radiance.
    metrics : dict
        :func:`experiments.comparison.metrics.compute_metrics` keys.
    floors : dict
        ``{metric + "_floor": value}``: what each metric reads for a perfect image, given the
        reference's noise (:func:`experiments.comparison.metrics.compute_floors`).
    """

    row: Row
    image: np.ndarray
    ivrom_seconds: float
    metrics: dict[str, float | None]
    floors: dict[str, float]

    @property
    def name(self) -> str:
        return self.row.name


def _truncation(prov: dict[str, Any]) -> dict[str, Any]:
    """The reference's truncation bound for ``metrics.json`` (reference.estimators.roulette):
    ``max_depth`` of the multiple estimator and the bound in radiance and relative to its mean
    (``null`` radiance: no bound); nothing for a reference made before the bound was recorded."""
    bound = prov.get("truncation_bound")
    if not isinstance(bound, dict):
        return {}
    return {
        "max_depth": int(prov.get("max_depth", {}).get("multiple", -1)),
        "truncation_bound": {"radiance": bound.get("radiance"), "relative": bound.get("relative")},
    }


@dataclass(frozen=True)
class Comparison:
    """The whole comparison of one scene: the reference, the rows, the mask and provenance."""

    scene: Scene
    reference: Any
    reference_key: str
    rows: tuple[RowResult, ...]
    mask: np.ndarray
    versions: dict[str, str]
    preprocess_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    def row(self, name: str) -> RowResult:
        for r in self.rows:
            if r.name == name:
                return r
        raise KeyError(name)

    def to_json(self) -> dict[str, Any]:
        """``metrics.json`` (schema: ``experiments/schemas/metrics.schema.json``)."""
        prov = self.reference.provenance
        return {
            "scene": self.scene.name,
            "scene_hash": self.scene.content_hash(),
            "versions": self.versions,
            "mask_pixels": int(self.mask.sum()),
            "reference": {
                "spp": int(prov.get("spp", 0)),
                "passes": int(prov.get("passes", 0)),
                "seed": int(prov.get("seed", 0)),
                "integrator": str(prov.get("integrator", "")),
                "variant": str(prov.get("variant", "")),
                "mitsuba": str(prov.get("mitsuba", "")),
                "commit": str(prov.get("commit", "unrecorded")),
                "seconds": float(self.reference.seconds),
                "cached": bool(self.reference.cached),
                "key": self.reference_key,
                **_truncation(prov),
            },
            "rows": [
                {
                    "name": r.name,
                    "ivrom_model": r.row.ivrom_model,
                    "reference_estimator": r.row.reference_estimator,
                    "overrides": list(r.row.overrides),
                    "ivrom_seconds": r.ivrom_seconds,
                    "metrics": r.metrics,
                    "floors": r.floors,
                }
                for r in self.rows
            ],
        }


def medium_mask(absorption: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Pixels that see the medium: where IVROM's absorption image or the reference is non-zero.

    The background is black in both renderers; leaving it in would dilute every mean-type metric
    by the frame's empty area, so metrics are averaged over these pixels only
    (:func:`experiments.comparison.metrics.medium_mask` of the two; ``ivrom compare`` writes it into
    its EXRs as the ``mask.Y`` channel, where ``ivrom metrics`` finds it).
    """
    return _metrics.medium_mask(absorption, reference)


def _versions() -> dict[str, str]:
    import drjit
    import mitsuba

    return {
        "ivrom": __version__,
        "commit": project_commit(),
        "python": platform.python_version(),
        "mitsuba": mitsuba.__version__,
        "drjit": drjit.__version__,
        **metric_library_versions(),
    }


def select_rows(names: Sequence[str] | None) -> tuple[Row, ...]:
    """Rows by name, in the table's order (:data:`ROWS`, then :data:`EXTRA_ROWS`); every name
    must be known. No names: :data:`ROWS`."""
    if not names:
        return ROWS
    unknown = [n for n in names if n not in ALL_ROW_NAMES]
    if unknown:
        raise InputError(f"unknown row {unknown[0]!r} (rows: {', '.join(ALL_ROW_NAMES)})")
    return tuple(r for r in ROWS + EXTRA_ROWS if r.name in set(names))


def compare(
    scene: Scene,
    *,
    rows: Sequence[str] | None = None,
    settings: ReferenceSettings | None = None,
    context: ReferenceContext | None = None,
    mask: np.ndarray | None = None,
) -> Comparison:
    """Compare IVROM's models with the Mitsuba reference of the same scene.

    Parameters
    ----------
    scene : Scene
    rows : sequence of str, optional
        Row names (default: all of :data:`ROWS`).
    settings : ReferenceSettings, optional
        The reference's settings; default :meth:`reference.ReferenceSettings.from_scene` (the
        scene's ``[reference]`` table).
    context : ReferenceContext, optional
        The reference's cache, variant, threads and progress, for
        :func:`reference.reference_cached` (default: its defaults).
    mask : ndarray of bool, shape (H, W), optional
        Pixels to score (default: :func:`medium_mask`).

    Returns
    -------
    Comparison
    """
    from reference import reference_cached

    chosen = select_rows(rows)
    ref, key = reference_cached(scene, settings, context)
    # A refined level (ivrom.refine > 1) prepares its own finer volume inside render().
    prepared = prepare(scene) if scene.ivrom.refine == 1 else None
    absorption = render(scene, "absorption", prepared=prepared).image
    if mask is None:
        mask = medium_mask(absorption, ref.mean["multiple"])
    elif mask.shape != absorption.shape[:2]:
        raise InputError(f"mask shape {mask.shape} does not match the image {absorption.shape[:2]}")
    results = []
    floors_by_estimator: dict[str, dict[str, float]] = {}
    for row in chosen:
        row_scene = scene.with_overrides(row.overrides) if row.overrides else scene
        r = render(row_scene, row.ivrom_model, prepared=prepared)
        target = ref.mean[row.reference_estimator]
        stderr = ref.stderr[row.reference_estimator]
        metrics = compute_metrics(target, r.image, reference_stderr=stderr, mask=mask)
        if row.reference_estimator not in floors_by_estimator:
            floors_by_estimator[row.reference_estimator] = compute_floors(
                target, reference_stderr=stderr, mask=mask
            )
        results.append(
            RowResult(
                row=row,
                image=r.image,
                ivrom_seconds=r.render_s,
                metrics=metrics,
                floors=floors_by_estimator[row.reference_estimator],
            )
        )
    return Comparison(
        scene=scene,
        reference=ref,
        reference_key=key,
        rows=tuple(results),
        mask=mask,
        versions=_versions(),
        preprocess_s=prepared.seconds if prepared is not None else 0.0,
    )
