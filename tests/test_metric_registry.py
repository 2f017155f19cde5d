"""The metric registry: one record per metric, read by the metrics, the verdict, ``ivrom
regress``, the report and the generated JSON Schema of ``metrics.json``."""

from __future__ import annotations

import dataclasses
import json
from importlib import resources

import jsonschema
import numpy as np
import pytest

from experiments.checks.regress import TOLERANCES, check_metric
from experiments.comparison import metric_registry, metrics
from experiments.comparison.compare import ALL_ROW_NAMES, EXTRA_ROWS, ROWS
from experiments.comparison.metric_registry import (
    CHECKED_METRICS,
    FLOOR_KEYS,
    METRIC_KEYS,
    METRICS,
    SCORES,
    Metric,
    badness,
)
from experiments.comparison.metrics_schema import metrics_schema, schema_text
from experiments.comparison.report import TABLE_COLUMNS
from experiments.comparison.verdict import best_of
from experiments.convergence.converge import converge_schema


def _schema_file(name: str) -> str:
    return (resources.files("experiments") / "schemas" / name).read_text(encoding="utf-8")


def test_the_schema_file_is_the_generated_schema():
    # Regenerate:
    # python -m experiments.comparison.metrics_schema > experiments/schemas/metrics.schema.json
    assert _schema_file("metrics.schema.json") == schema_text()


def test_the_schemas_name_every_row_of_the_comparison():
    names = [r.name for r in (*ROWS, *EXTRA_ROWS)]
    assert names == list(ALL_ROW_NAMES)
    row = metrics_schema()["properties"]["rows"]["items"]["properties"]
    assert row["name"]["enum"] == names
    assert set(row["ivrom_model"]["enum"]) == {r.ivrom_model for r in (*ROWS, *EXTRA_ROWS)}
    assert converge_schema()["properties"]["rows"]["propertyNames"]["enum"] == names
    # The file lists no rows of its own: they come from the code, as a new model's row does.
    converge = json.loads(_schema_file("converge.schema.json"))
    assert "enum" not in converge["properties"]["rows"]["propertyNames"]
    stored = json.loads(_schema_file("metrics.schema.json"))["properties"]["rows"]["items"]
    for key in ("name", "ivrom_model", "reference_estimator"):
        assert stored["properties"][key] == {"type": "string"}


def test_every_consumer_reads_the_registry():
    assert tuple(m.key for m in METRICS) == METRIC_KEYS == metrics.METRIC_KEYS
    assert tuple(TOLERANCES) == CHECKED_METRICS
    assert all(TOLERANCES[m.key] is m.tolerance for m in SCORES)
    assert [key for key, _, _ in TABLE_COLUMNS] == [m.key for m in SCORES]
    # Every value that scores the image is ranked, shown and checked; the rest describe the
    # reference's noise and are none of these.
    assert {m.key for m in SCORES} == set(CHECKED_METRICS)
    schema = metrics_schema()["properties"]["rows"]["items"]["properties"]
    assert list(schema["metrics"]["properties"]) == list(METRIC_KEYS)
    assert list(schema["floors"]["properties"]) == [f"{k}_floor" for k in FLOOR_KEYS]


def _images(seed: int = 0, size: int = 12):
    rng = np.random.default_rng(seed)
    reference = 0.08 * (0.2 + rng.random((size, size, 3)))
    test = reference * (1.0 + 0.2 * rng.standard_normal(reference.shape))
    return reference, np.abs(test), 0.004 * np.ones_like(reference)


def test_compute_metrics_and_floors_follow_the_registry():
    reference, test, stderr = _images()
    plain = metrics.compute_metrics(reference, test)
    noisy = metrics.compute_metrics(reference, test, reference_stderr=stderr)
    assert tuple(plain) == tuple(noisy) == METRIC_KEYS
    for m in METRICS:
        assert (plain[m.key] is None) == m.needs_stderr, m.key
        assert isinstance(noisy[m.key], float), m.key
    floors = metrics.compute_floors(reference, reference_stderr=stderr)
    assert tuple(floors) == tuple(f"{k}_floor" for k in FLOOR_KEYS)
    # A record's floor_of value is that metric's floor from the same draws.
    for m in METRICS:
        if m.floor_of is not None:
            assert noisy[m.key] == floors[f"{m.floor_of}_floor"]


def _document(rows: list[dict]) -> dict:
    return {
        "scene": "test",
        "scene_hash": "0123456789abcdef",
        "versions": dict.fromkeys(
            ["ivrom", "commit", "mitsuba", "drjit", *metrics.METRIC_LIBRARIES], "1"
        ),
        "reference": {
            "spp": 4,
            "passes": 4,
            "seed": 0,
            "integrator": "volpath",
            "variant": "scalar_rgb",
            "mitsuba": "3",
            "seconds": 1.0,
        },
        "rows": rows,
    }


def _row(name: str, model: str, values: dict, floors: dict) -> dict:
    return {
        "name": name,
        "ivrom_model": model,
        "reference_estimator": "multiple_only",
        "ivrom_seconds": 0.1,
        "metrics": values,
        "floors": floors,
    }


def test_the_schema_takes_computed_metrics_and_the_opt_in_rows():
    reference, test, stderr = _images(1)
    noisy = metrics.compute_metrics(reference, test, reference_stderr=stderr)
    plain = metrics.compute_metrics(reference, test)
    floors = metrics.compute_floors(reference, reference_stderr=stderr)
    rows = [_row("oz", "oz", noisy, floors), _row("kniss", "kniss", plain, {})]
    jsonschema.validate(_document(rows), metrics_schema())


@pytest.mark.parametrize(
    "change",
    [
        {"smape": 2.5},  # beyond its range [0, 2]
        {"ssim": None},  # only the values that need the stderr may be null
        {"psnr": 30.0},  # a key the registry does not have
    ],
)
def test_the_schema_refuses_what_the_registry_rules_out(change):
    reference, test, stderr = _images(2)
    values = {**metrics.compute_metrics(reference, test, reference_stderr=stderr), **change}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(_document([_row("ivrom", "ivrom", values, {})]), metrics_schema())


def test_a_missing_metric_is_refused_by_the_schema():
    reference, test, _ = _images(3)
    values = metrics.compute_metrics(reference, test)
    del values["energy_ratio_stderr"]
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(_document([_row("ivrom", "ivrom", values, {})]), metrics_schema())


@pytest.mark.parametrize(
    ("key", "values", "best"),
    [
        ("relmse", (0.3, 0.1, 0.2), "b"),
        ("ssim", (0.3, 0.1, 0.9), "c"),
        ("energy_ratio", (0.7, 1.2, 1.05), "c"),
    ],
)
def test_one_direction_serves_the_verdict_and_regress(key, values, best):
    rows = [{"name": n, "metrics": {key: v}} for n, v in zip("abc", values, strict=True)]
    assert best_of(rows, key) == best
    # regress calls the move towards the verdict's best "better", away from it "worse".
    winner = values["abc".index(best)]
    for value in values:
        if value == winner:
            continue
        entry = {"value": value, "sigma": 0.0}
        assert check_metric("row", key, entry, winner).status == "better"
        assert check_metric("row", key, {"value": winner, "sigma": 0.0}, value).status == "worse"
    assert badness(key, winner) == min(badness(key, v) for v in values)


def test_values_about_the_reference_noise_are_not_ranked():
    for m in METRICS:
        if m.direction is None:
            with pytest.raises(ValueError, match="no direction"):
                badness(m.key, 1.0)
            assert m.tolerance is None


def test_a_record_without_a_function_is_refused(monkeypatch):
    extra = Metric("psnr", "PSNR", "dB", "higher", tolerance=metric_registry.SEED_NOISE)
    monkeypatch.setattr(metrics, "METRICS", (*METRICS, extra))
    with pytest.raises(RuntimeError, match="'psnr' needs one function"):
        metrics._check_registry()


def test_a_record_disagreeing_with_its_function_on_the_stderr_is_refused(monkeypatch):
    changed = tuple(
        dataclasses.replace(m, needs_stderr=True) if m.key == "rmse" else m for m in METRICS
    )
    monkeypatch.setattr(metrics, "METRICS", changed)
    with pytest.raises(RuntimeError, match="'rmse': needs_stderr"):
        metrics._check_registry()


def test_the_public_metrics_take_images_and_show_their_signature():
    import inspect

    assert str(inspect.signature(metrics.relmse)).startswith("(reference: 'np.ndarray', test")
    assert "reference_stderr" in inspect.signature(metrics.relmse_corrected).parameters
    reference, test, stderr = _images(4)
    r = reference.astype(np.float64)
    x = test.astype(np.float64)
    m = np.ones(r.shape[:2], bool)
    # The public function is its unchecked form behind the checks, nothing more.
    assert metrics.relmse(reference, test) == metrics.relmse.unchecked(r, x, m)
    assert metrics.energy_ratio_stderr(
        reference, test, reference_stderr=stderr
    ) == metrics.energy_ratio_stderr.unchecked(r, x, m, stderr)


def _worked_example() -> dict[str, str]:
    """The added lines of docs/design.md §9's diff, per file."""
    from pathlib import Path

    text = (Path(__file__).resolve().parent.parent / "docs" / "design.md").read_text()
    block = text.split("## §9 Adding a metric")[1].split("```diff")[1].split("```")[0]
    added: dict[str, list[str]] = {}
    current = None
    for line in block.splitlines():
        if line.startswith("+++ b/"):
            current = line.removeprefix("+++ b/")
        elif line.startswith("+") and current is not None:
            added.setdefault(current, []).append(line[1:])
    return {path: "\n".join(lines) + "\n" for path, lines in added.items()}


def test_the_worked_example_of_adding_a_metric_is_all_it_takes():
    import subprocess
    import sys

    added = _worked_example()
    assert set(added) == {
        "experiments/comparison/metric_registry.py",
        "experiments/comparison/metrics.py",
    }
    code = f"""
import textwrap
import numpy as np
from experiments.comparison import metric_registry, metrics
record = eval(
    textwrap.dedent({added["experiments/comparison/metric_registry.py"]!r}).strip().rstrip(","),
    vars(metric_registry),
)
exec(textwrap.dedent({added["experiments/comparison/metrics.py"]!r}), vars(metrics))
metrics.METRICS = (*metric_registry.METRICS, record)
metrics._check_registry()
rng = np.random.default_rng(0)
r = 0.1 + rng.random((8, 8, 3))
x = r * (1.0 + 0.1 * rng.standard_normal(r.shape))
values = metrics.compute_metrics(r, x, reference_stderr=0.01 * np.ones_like(r))
print(record.key, values[record.key] == getattr(metrics, record.key)(r, x), record.column)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    key, same, *column = out.stdout.split()
    assert key == "mae_relative" and same == "True"
    assert " ".join(column) == "MAE ÷ mean ↓"
