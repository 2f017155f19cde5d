"""The JSON Schema of ``metrics.json`` (:meth:`experiments.comparison.compare.Comparison.to_json`),
generated.

The metrics' part comes from :mod:`experiments.comparison.metric_registry` (each key, its type,
range and whether it may be null), the rows' names and models from
:data:`experiments.comparison.compare.ROWS` and
:data:`~experiments.comparison.compare.EXTRA_ROWS`, the variants from
:data:`reference.variant.VARIANTS` and the library versions from
:data:`experiments.comparison.metrics.METRIC_LIBRARIES`: nothing is written twice.
``experiments/schemas/metrics.schema.json`` is this schema as a file, for readers outside Python;
``tests/test_metric_registry.py`` holds it to :func:`schema_text`, and

    python -m experiments.comparison.metrics_schema > experiments/schemas/metrics.schema.json

rewrites it after a change of the metrics, the variants or the libraries. The file names no
rows or models (strings there): the model registry extends them, so a new model is one file and
one registry line, and :func:`metrics_schema` fills their names in for validation, as
:func:`experiments.convergence.converge.converge_schema` does for ``converge.json``.
"""

from __future__ import annotations

import json
from typing import Any

from experiments.comparison.metric_registry import FLOOR_KEYS, METRICS, Metric

__all__ = ["metrics_schema", "schema_text", "validate_metrics_json"]

_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"


def _metric_schema(m: Metric) -> dict[str, Any]:
    """One metric's value: a number in its range, or null where it needs the reference's stderr."""
    out: dict[str, Any] = {"type": ["number", "null"] if m.needs_stderr else "number"}
    for bound, value in (("minimum", m.minimum), ("maximum", m.maximum)):
        if value is not None:
            out[bound] = int(value) if float(value).is_integer() else value
    return out


def _row_schema(named: bool) -> dict[str, Any]:
    """One row of ``metrics.json``; ``named``: its name, model and estimator enumerated from the
    rows the code compares (the file leaves them strings)."""
    from experiments.comparison.compare import EXTRA_ROWS, ROWS

    rows = (*ROWS, *EXTRA_ROWS)
    names = {
        "name": [r.name for r in rows],
        "ivrom_model": list(dict.fromkeys(r.ivrom_model for r in rows)),
        "reference_estimator": list(dict.fromkeys(r.reference_estimator for r in rows)),
    }
    return {
        "type": "object",
        "required": ["name", "ivrom_model", "reference_estimator", "ivrom_seconds", "metrics"],
        "properties": {
            **{k: {"enum": v} if named else {"type": "string"} for k, v in names.items()},
            "overrides": {"type": "array", "items": {"type": "string"}},
            "ivrom_seconds": {"type": "number", "minimum": 0},
            "metrics": {
                "type": "object",
                "required": [m.key for m in METRICS],
                "additionalProperties": False,
                "properties": {m.key: _metric_schema(m) for m in METRICS},
            },
            "floors": {
                "type": "object",
                "additionalProperties": False,
                "properties": {f"{key}_floor": {"type": ["number", "null"]} for key in FLOOR_KEYS},
            },
        },
    }


def metrics_schema(named: bool = True) -> dict[str, Any]:
    """The JSON Schema of ``metrics.json``, from the registries it describes; ``named=False``
    leaves the rows' names, models and estimators strings (the file's form)."""
    from experiments.comparison.metrics import METRIC_LIBRARIES
    from reference.variant import VARIANTS

    return {
        "$schema": _SCHEMA_DIALECT,
        "title": "ivrom compare: metrics.json",
        "type": "object",
        "required": ["scene", "scene_hash", "versions", "reference", "rows"],
        "properties": {
            "scene": {"type": "string"},
            "scene_hash": {"type": "string", "pattern": "^[0-9a-f]{16}$"},
            "versions": {
                "type": "object",
                "required": ["ivrom", "commit", "mitsuba", "drjit", *METRIC_LIBRARIES],
                "additionalProperties": {"type": "string"},
            },
            "mask_pixels": {"type": "integer", "minimum": 1},
            "reference": {
                "type": "object",
                "required": [
                    "spp",
                    "passes",
                    "seed",
                    "integrator",
                    "variant",
                    "mitsuba",
                    "seconds",
                ],
                "properties": {
                    "spp": {"type": "integer", "minimum": 1},
                    "passes": {"type": "integer", "minimum": 1},
                    "seed": {"type": "integer", "minimum": 0},
                    "integrator": {"type": "string"},
                    "variant": {"type": "string", "enum": list(VARIANTS)},
                    "mitsuba": {"type": "string"},
                    "commit": {"type": "string"},
                    "seconds": {"type": "number", "minimum": 0},
                    "cached": {"type": "boolean"},
                    "key": {"type": "string"},
                    "max_depth": {"type": "integer", "minimum": -1},
                    "truncation_bound": {
                        "type": "object",
                        "required": ["radiance", "relative"],
                        "properties": {
                            "radiance": {"type": ["number", "null"], "minimum": 0},
                            "relative": {"type": ["number", "null"], "minimum": 0},
                        },
                    },
                },
            },
            "rows": {"type": "array", "minItems": 1, "items": _row_schema(named)},
        },
    }


def schema_text() -> str:
    """:func:`metrics_schema` without the rows' names: the text of
    ``experiments/schemas/metrics.schema.json``."""
    return json.dumps(metrics_schema(named=False), indent=2, ensure_ascii=False) + "\n"


def validate_metrics_json(data: dict[str, Any]) -> None:
    """Raise ``jsonschema.ValidationError`` unless ``data`` follows :func:`metrics_schema`."""
    import jsonschema

    jsonschema.validate(data, metrics_schema())


if __name__ == "__main__":
    print(schema_text(), end="")
