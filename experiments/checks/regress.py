"""``ivrom regress``: stored baselines of the comparator's error metrics, and checks against them.

A *suite* is a folder ``<baselines>/<suite>/``. Each *case* in it is two files:

- ``<case>.toml``, written by hand: the scene (a built-in name or a scene file, plus ``--set``
  overrides, or an inline scene) and the comparison's settings (spp, passes, the K reference
  seeds, the rows);
- ``<case>.json``, written by ``ivrom regress --update``: the baseline. For every row and every
  metric of :data:`TOLERANCES` it holds the mean over the K seeds, their standard deviation σ,
  each seed's value and the metric's noise floor; per row the SHA-256 of the IVROM image; the
  scene's TOML; provenance (versions, Mitsuba variant, commit, date).

A check re-runs :func:`experiments.comparison.compare.compare` with the baseline's seeds and, where
it works here, its Mitsuba variant, so that unchanged code reproduces every value exactly (the
references are bit-identical, from the cache or rendered again, and IVROM is deterministic), and
compares each metric's new mean with the stored one under ``max(k·σ, rtol·|baseline|, atol)`` (each
metric's :class:`~experiments.comparison.metric_registry.Tolerance`, in its record of
:mod:`experiments.comparison.metric_registry` with the reasons for k and rtol). Out of tolerance in
either direction fails: worse is a regression, better is a change that must be acknowledged with
``--update``.

Changes of the IVROM image hash, of the scene against the baseline's, of the variant or of
versions are reported and do not fail by themselves: the metrics decide.
"""

from __future__ import annotations

import copy
import datetime
import hashlib
import json
import math
import subprocess
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from experiments.comparison import metric_registry
from experiments.comparison.metric_registry import CHECKED_METRICS, METRICS, Tolerance, badness
from ivrom.errors import InputError
from ivrom.fingerprint import volume_digest
from ivrom.scene import Scene, load_scene, scene_from_dict

if TYPE_CHECKING:
    from reference.context import ReferenceContext

__all__ = [
    "BASELINE_FORMAT",
    "CHECKED_METRICS",
    "DEFAULT_SUITE",
    "TOLERANCES",
    "Case",
    "CaseReport",
    "CaseSettings",
    "MetricCheck",
    "RegressReport",
    "Tolerance",
    "baseline_for_comparison",
    "baseline_text",
    "check_metric",
    "default_baselines_dir",
    "format_report",
    "image_sha256",
    "junit_xml",
    "load_case",
    "make_baseline",
    "measure_case",
    "read_baseline",
    "run_regress",
    "scene_differences",
]

BASELINE_FORMAT = 1
DEFAULT_SUITE = "default"

#: Provenance keys left out when two baselines are compared (``--update`` keeps a file whose
#: content differs only in these, so regenerating with the same seeds rewrites nothing).
VOLATILE_PROVENANCE = ("commit", "created")


#: The tolerance rule of every checked metric (the records of
#: :mod:`experiments.comparison.metric_registry` with one; why the numbers are what they are is
#: written beside ``SEED_NOISE`` there).
TOLERANCES: dict[str, Tolerance] = {m.key: m.tolerance for m in METRICS if m.tolerance is not None}


def default_baselines_dir() -> Path:
    """``experiments/baselines``, the folder of the shipped suites."""
    return Path(__file__).resolve().parent.parent / "baselines"


# --------------------------------------------------------------------------------------------
# Cases


@dataclass(frozen=True)
class CaseSettings:
    """The comparison a case runs: reference spp and passes, the K seeds, the rows.

    Attributes
    ----------
    spp, passes : int
        The reference's total samples per pixel and independent passes (per seed).
    seeds : tuple of int
        The K reference seeds; K ≥ 2 so that σ exists (3–4 recommended).
    rows : tuple of str
        Row names of :data:`experiments.comparison.compare.ROWS`, in the table's order.
    """

    spp: int
    passes: int
    seeds: tuple[int, ...]
    rows: tuple[str, ...]

    def to_json(self) -> dict[str, Any]:
        return {
            "spp": self.spp,
            "passes": self.passes,
            "seeds": list(self.seeds),
            "rows": list(self.rows),
        }


@dataclass(frozen=True)
class Case:
    """One case of a suite: its name (the file's stem), scene and settings."""

    name: str
    path: Path
    description: str
    scene: Scene
    settings: CaseSettings


_CASE_KEYS = {"description", "scene", "compare"}
_SCENE_KEYS = {"source", "set", "inline"}
_COMPARE_KEYS = {"spp", "passes", "seeds", "rows"}


def _unknown(where: str, table: dict[str, Any], known: set[str]) -> None:
    extra = sorted(set(table) - known)
    if extra:
        raise InputError(f"{where}: unknown key {extra[0]!r} (known: {', '.join(sorted(known))})")


def _int(where: str, key: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise InputError(f"{where}: {key} must be an integer ≥ {minimum}, got {value!r}")
    return int(value)


def load_case(path: str | Path) -> Case:
    """Read a case file.

    Parameters
    ----------
    path : str or Path
        ``<case>.toml`` with a ``description``, a ``[scene]`` table (``source`` = built-in name or
        scene ``.toml`` relative to the case file, or ``[scene.inline]`` = a whole scene's tables;
        optional ``set`` = a list of ``TABLE.KEY=VALUE`` overrides) and a ``[compare]`` table
        (``spp``, ``passes``, ``seeds``, optional ``rows``).

    Returns
    -------
    Case

    Raises
    ------
    InputError
        Unreadable or malformed file, unknown keys, bad values, an invalid scene.
    """
    from experiments.comparison.compare import select_rows

    path = Path(path)
    where = f"case file {path}"
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{where}: {getattr(e, 'strerror', None) or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{where}: malformed TOML: {e}") from None
    _unknown(where, raw, _CASE_KEYS)
    description = raw.get("description", "")
    if not isinstance(description, str):
        raise InputError(f"{where}: description must be a string")

    sc = raw.get("scene")
    if not isinstance(sc, dict):
        raise InputError(f"{where}: needs a [scene] table")
    _unknown(f"{where} [scene]", sc, _SCENE_KEYS)
    overrides = sc.get("set", [])
    if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
        raise InputError(f"{where}: scene.set must be a list of 'TABLE.KEY=VALUE' strings")
    if ("source" in sc) == ("inline" in sc):
        raise InputError(f"{where}: [scene] needs exactly one of source or inline")
    try:
        if "inline" in sc:
            if not isinstance(sc["inline"], dict):
                raise InputError("scene.inline must be a table of scene tables")
            scene = scene_from_dict(sc["inline"], name=path.stem, base_dir=str(path.parent))
            scene = scene.with_overrides(overrides) if overrides else scene
        else:
            source = sc["source"]
            if not isinstance(source, str):
                raise InputError("scene.source must be a string")
            relative = path.parent / source
            target = str(relative) if source.endswith(".toml") and relative.exists() else source
            scene = load_scene(target, overrides)
    except InputError as e:
        raise InputError(f"{where}: {e}") from None

    cmp = raw.get("compare")
    if not isinstance(cmp, dict):
        raise InputError(f"{where}: needs a [compare] table")
    _unknown(f"{where} [compare]", cmp, _COMPARE_KEYS)
    for key in ("spp", "passes", "seeds"):
        if key not in cmp:
            raise InputError(f"{where}: compare.{key} is required")
    seeds = cmp["seeds"]
    if not isinstance(seeds, list) or len(seeds) < 2:
        raise InputError(f"{where}: compare.seeds must list at least 2 seeds (σ needs them)")
    seeds = tuple(_int(where, "compare.seeds[]", s, 0) for s in seeds)
    if len(set(seeds)) != len(seeds):
        raise InputError(f"{where}: compare.seeds must be distinct")
    rows = cmp.get("rows")
    if rows is not None and (
        not isinstance(rows, list) or not all(isinstance(r, str) for r in rows)
    ):
        raise InputError(f"{where}: compare.rows must be a list of row names")
    try:
        chosen = select_rows(rows)
    except InputError as e:
        raise InputError(f"{where}: {e}") from None
    settings = CaseSettings(
        spp=_int(where, "compare.spp", cmp["spp"], 1),
        passes=_int(where, "compare.passes", cmp["passes"], 1),
        seeds=seeds,
        rows=tuple(r.name for r in chosen),
    )
    return Case(path.stem, path, description, scene, settings)


# --------------------------------------------------------------------------------------------
# Measuring


def image_sha256(image: np.ndarray) -> str:
    """SHA-256 of an image's shape and little-endian float32 pixels."""
    a = np.ascontiguousarray(image, dtype="<f4")
    h = hashlib.sha256(repr(a.shape).encode())
    h.update(a.tobytes())
    return h.hexdigest()


def _finite(value: Any) -> float | None:
    if value is None:
        return None
    v = float(value)
    if not math.isfinite(v):
        raise InputError(f"a metric is not finite ({v}); cannot store or compare it")
    return v


def _stats(values: Sequence[float | None]) -> tuple[float | None, float | None]:
    """Mean and sample standard deviation (ddof = 1) over seeds; None if any value is None."""
    if any(v is None for v in values):
        return None, None
    a = np.asarray(values, dtype=np.float64)
    return float(a.mean()), float(a.std(ddof=1))


def measure_case(
    case: Case,
    *,
    overrides: Sequence[str] = (),
    context: ReferenceContext | None = None,
) -> dict[str, Any]:
    """Run a case's comparison at each of its seeds and summarise every metric.

    Parameters
    ----------
    case : Case
    overrides : sequence of str
        Extra ``--set`` items applied to the case's scene (to see what a change does).
    context : ReferenceContext, optional
        Passed to :func:`experiments.comparison.compare.compare`, without progress (many
        references).

    Returns
    -------
    dict
        ``{"rows": {row: {...}}, "variant": str, "versions": dict, "image_consistent": bool}``,
        rows as stored in a baseline.
    """
    from experiments.comparison.compare import compare
    from reference.context import ReferenceContext
    from reference.settings import ReferenceSettings

    quiet = (context if context is not None else ReferenceContext()).replace(progress=False)
    scene = case.scene.with_overrides(overrides) if overrides else case.scene
    per_seed: list[dict[str, Any]] = []
    variants: set[str] = set()
    versions: dict[str, str] = {}
    for seed in case.settings.seeds:
        c = compare(
            scene,
            rows=case.settings.rows,
            # Only spp, passes and seed come from the case: the scene's [reference] table does
            # not enter a baseline.
            settings=ReferenceSettings(
                spp=case.settings.spp, passes=case.settings.passes, seed=seed
            ),
            context=quiet,
        )
        variants.add(str(c.reference.provenance.get("variant", "")))
        versions = dict(c.versions)
        per_seed.append({r.name: r for r in c.rows})
    rows: dict[str, Any] = {}
    consistent = True
    for name in case.settings.rows:
        results = [s[name] for s in per_seed]
        hashes = {image_sha256(r.image) for r in results}
        consistent &= len(hashes) == 1
        metrics = {}
        for metric in CHECKED_METRICS:
            values = [_finite(r.metrics.get(metric)) for r in results]
            floor_key = f"{metric}_floor"
            floors = [_finite(r.floors.get(floor_key)) for r in results]
            mean, sigma = _stats(values)
            metrics[metric] = {
                "value": mean,
                "sigma": sigma,
                "floor": _stats(floors)[0],
                "per_seed": values,
            }
        row = results[0].row
        rows[name] = {
            "ivrom_model": row.ivrom_model,
            "reference_estimator": row.reference_estimator,
            "overrides": list(row.overrides),
            "image_sha256": sorted(hashes)[0],
            "metrics": metrics,
        }
    return {
        "rows": rows,
        "variant": ",".join(sorted(variants)),
        "versions": versions,
        "image_consistent": consistent,
    }


def _commit() -> str:
    """``git rev-parse HEAD`` of the checkout this module lives in, or ``"unknown"``."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    text = out.stdout.strip()
    return text if out.returncode == 0 and text else "unknown"


def _volume_sha256(scene: Scene) -> str | None:
    # Every byte the volume is read from, checked against its headers first; for one file, the
    # SHA-256 of its contents as before.
    path = scene.volume_path()
    return None if path is None else volume_digest(path)


def make_baseline(case: Case, measurement: dict[str, Any]) -> dict[str, Any]:
    """The baseline record of a case (what ``<case>.json`` holds)."""
    return {
        "format": BASELINE_FORMAT,
        "case": case.name,
        "description": case.description,
        "scene": {
            "name": case.scene.name,
            "toml": case.scene.to_toml(),
            "volume_sha256": _volume_sha256(case.scene),
        },
        "settings": case.settings.to_json(),
        "rows": measurement["rows"],
        "provenance": {
            "versions": measurement["versions"],
            "variant": measurement["variant"],
            "commit": _commit(),
            "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        },
    }


def baseline_for_comparison(baseline: dict[str, Any]) -> dict[str, Any]:
    """A baseline without its :data:`VOLATILE_PROVENANCE` (commit and date)."""
    out = copy.deepcopy(baseline)
    for key in VOLATILE_PROVENANCE:
        out.get("provenance", {}).pop(key, None)
    return out


def baseline_text(baseline: dict[str, Any]) -> str:
    """Deterministic JSON: sorted keys, floats as Python's shortest round-trip repr.

    Floats are not rounded: with the same seeds every value is reproduced bit for bit, so the
    full precision costs no churn, and rounding would make a stored value differ from the one the
    check computes.
    """
    return (
        json.dumps(baseline, indent=1, sort_keys=True, ensure_ascii=False, allow_nan=False) + "\n"
    )


#: Metrics whose value may be negative: SSIM (in [-1, 1]) and the noise-corrected relMSE
#: (relMSE minus its floor). Every other metric and every σ is non-negative.
SIGNED_METRICS = frozenset({"ssim", "relmse_corrected"})
#: A baseline file's size: the stored suites' are under 100 KB.
MAX_BASELINE_BYTES = 16 << 20


def _not_json(constant: str):
    raise ValueError(f"{constant} is not a number a baseline may hold")


def _check_metric_entry(where: str, metric: str, entry: Any) -> None:
    """A baseline metric ``{"value", "sigma", ...}``: each a finite number or null, σ ≥ 0, the
    value ≥ 0 unless the metric is signed (:data:`SIGNED_METRICS`). A σ of Infinity would pass
    every value, NaN none."""
    if not isinstance(entry, dict):
        raise InputError(f"{where}: {metric} is not a table of value and sigma")
    for key in ("value", "sigma"):
        x = entry.get(key)
        if x is None:
            continue
        if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
            raise InputError(f"{where}: {metric}.{key} must be a finite number, got {x!r}")
        if x < 0 and (key == "sigma" or metric not in SIGNED_METRICS):
            raise InputError(f"{where}: {metric}.{key} must not be negative, got {x!r}")


def read_baseline(path: Path) -> dict[str, Any]:
    """Read ``<case>.json``; raise InputError if unreadable, of another format, or holding a
    metric's value or σ that is not a finite number (non-negative but for signed metrics)."""
    try:
        if path.stat().st_size > MAX_BASELINE_BYTES:
            raise InputError(f"baseline {path}: larger than {MAX_BASELINE_BYTES} bytes")
        data = json.loads(path.read_text(encoding="utf-8"), parse_constant=_not_json)
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise InputError(f"baseline {path}: {getattr(e, 'strerror', None) or e}") from None
    if not isinstance(data, dict) or data.get("format") != BASELINE_FORMAT:
        raise InputError(f"baseline {path}: not a format-{BASELINE_FORMAT} baseline")
    for key in ("settings", "rows", "scene"):
        if not isinstance(data.get(key), dict):
            raise InputError(f"baseline {path}: missing {key!r}")
    for row, record in data["rows"].items():
        metrics = record.get("metrics") if isinstance(record, dict) else None
        if not isinstance(metrics, dict):
            raise InputError(f"baseline {path}: row {row} has no metrics table")
        for metric in CHECKED_METRICS:
            if metric in metrics:
                _check_metric_entry(f"baseline {path}: row {row}", metric, metrics[metric])
    return data


# --------------------------------------------------------------------------------------------
# Checking


@dataclass(frozen=True)
class MetricCheck:
    """One metric of one row against its baseline.

    ``status``: ``ok``; ``worse`` or ``better`` (beyond the limit; both fail); ``changed``
    (beyond the limit, neither better nor worse); ``missing`` (no value on one side; fails).
    """

    row: str
    metric: str
    baseline: float | None
    new: float | None
    sigma: float | None
    limit: float | None
    status: str

    @property
    def failed(self) -> bool:
        return self.status != "ok"

    def to_json(self) -> dict[str, Any]:
        return {
            "row": self.row,
            "metric": self.metric,
            "baseline": self.baseline,
            "new": self.new,
            "sigma": self.sigma,
            "limit": self.limit,
            "status": self.status,
        }


def check_metric(
    row: str, metric: str, baseline: dict[str, Any] | None, new: float | None
) -> MetricCheck:
    """Compare a new value with a baseline entry ``{"value", "sigma", ...}`` (see TOLERANCES)."""
    tol = TOLERANCES[metric]
    base = None if baseline is None else baseline.get("value")
    sigma = None if baseline is None else baseline.get("sigma")
    if base is None or new is None:
        status = "ok" if base is None and new is None and baseline is not None else "missing"
        return MetricCheck(row, metric, base, new, sigma, None, status)
    limit = tol.limit(float(sigma or 0.0), float(base))
    if abs(new - base) <= limit:
        status = "ok"
    else:
        before, after = badness(metric, base), badness(metric, new)
        status = "worse" if after > before else "better" if after < before else "changed"
    return MetricCheck(row, metric, base, new, sigma, limit, status)


@dataclass(frozen=True)
class CaseReport:
    """The outcome of one case.

    ``status``: ``pass``, ``fail`` (a metric out of tolerance, or the settings differ),
    ``missing`` (no baseline, or no case file), ``updated``/``new``/``unchanged`` (``--update``).
    ``notes`` are reported without failing; ``problems`` are why it failed.
    """

    name: str
    status: str
    checks: tuple[MetricCheck, ...] = ()
    images: tuple[dict[str, Any], ...] = ()
    notes: tuple[str, ...] = ()
    problems: tuple[str, ...] = ()
    changes: tuple[str, ...] = ()

    @property
    def failed(self) -> bool:
        return self.status in ("fail", "missing")

    def to_json(self) -> dict[str, Any]:
        return {
            "case": self.name,
            "status": self.status,
            "checks": [c.to_json() for c in self.checks],
            "images": list(self.images),
            "notes": list(self.notes),
            "problems": list(self.problems),
            "changes": list(self.changes),
        }


@dataclass(frozen=True)
class RegressReport:
    """The outcome of a suite; ``failed`` decides the exit status."""

    suite: str
    folder: str
    update: bool
    cases: tuple[CaseReport, ...] = field(default_factory=tuple)

    @property
    def failed(self) -> bool:
        return any(c.failed for c in self.cases)

    def to_json(self) -> dict[str, Any]:
        return {
            "suite": self.suite,
            "folder": self.folder,
            "update": self.update,
            "passed": not self.failed,
            "tolerances": {
                m: {
                    "k": t.k,
                    "rtol": t.rtol,
                    "atol": t.atol,
                    "direction": metric_registry.metric(m).direction,
                }
                for m, t in TOLERANCES.items()
            },
            "cases": [c.to_json() for c in self.cases],
        }


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, f"{key}."))
        else:
            out[key] = v
    return out


def scene_differences(
    case: Case, baseline: dict[str, Any], overrides: Sequence[str] = ()
) -> list[str]:
    """Where the case's scene (with ``overrides``) differs from the one the baseline measured.

    The baseline's TOML is read with today's defaults, so a key added to the scene format since
    then (with a default that keeps the old behaviour) is no difference, and neither is the
    ``[reference]`` table, which the case's ``[compare]`` settings replace.
    """
    scene = case.scene.with_overrides(overrides) if overrides else case.scene
    stored = baseline["scene"]
    try:
        old = scene_from_dict(
            tomllib.loads(stored.get("toml", "")), name=scene.name, base_dir=scene.base_dir
        )
    except (InputError, tomllib.TOMLDecodeError) as e:
        return [f"the baseline's scene no longer loads ({e}); metrics compared anyway"]
    a, b = _flatten(old.to_dict()), _flatten(scene.to_dict())
    # The case's [compare] table, not the scene's [reference] defaults, sets the estimator.
    keys = sorted(
        k for k in set(a) | set(b) if a.get(k) != b.get(k) and not k.startswith("reference.")
    )
    notes = []
    if keys:
        shown = ", ".join(keys[:6]) + (", …" if len(keys) > 6 else "")
        notes.append(f"scene differs from the baseline's in {shown}")
    if stored.get("volume_sha256") != _volume_sha256(scene):
        notes.append("the volume file differs from the baseline's")
    return notes


def _settings_problems(case: Case, baseline: dict[str, Any]) -> list[str]:
    stored = baseline["settings"]
    now = case.settings.to_json()
    return [
        f"compare.{k} is {now[k]} in the case file but {stored.get(k)} in the baseline "
        "(run ivrom regress --update)"
        for k in ("spp", "passes", "seeds", "rows")
        if stored.get(k) != now[k]
    ]


def _check_case(
    case: Case, baseline: dict[str, Any], measurement: dict[str, Any], overrides: Sequence[str]
) -> CaseReport:
    problems = _settings_problems(case, baseline)
    notes = scene_differences(case, baseline, overrides)
    prov = baseline.get("provenance", {})
    if prov.get("variant") and prov.get("variant") != measurement["variant"]:
        notes.append(
            f"reference variant {measurement['variant']} (baseline: {prov.get('variant')}): "
            "values carry fresh reference noise"
        )
    old_versions, new_versions = prov.get("versions", {}), measurement["versions"]
    for name in sorted(set(old_versions) | set(new_versions)):
        if old_versions.get(name) != new_versions.get(name):
            notes.append(f"{name} {new_versions.get(name)} (baseline: {old_versions.get(name)})")
    if not measurement["image_consistent"]:
        notes.append("an IVROM image differed between seeds: the renderer is not deterministic")
    checks: list[MetricCheck] = []
    images: list[dict[str, Any]] = []
    for row, new_row in measurement["rows"].items():
        old_row = baseline["rows"].get(row)
        if old_row is None:
            problems.append(f"row {row} has no baseline (run ivrom regress --update)")
            continue
        for metric in CHECKED_METRICS:
            checks.append(
                check_metric(
                    row,
                    metric,
                    old_row.get("metrics", {}).get(metric),
                    new_row["metrics"][metric]["value"],
                )
            )
        old_hash, new_hash = old_row.get("image_sha256"), new_row["image_sha256"]
        images.append(
            {"row": row, "baseline": old_hash, "new": new_hash, "changed": old_hash != new_hash}
        )
    # One line per row and status, e.g. "ivrom relmse, ssim: worse", so that a change that moves
    # every metric of a row does not bury the summary.
    grouped: dict[tuple[str, str], list[str]] = {}
    for c in checks:
        if c.failed:
            grouped.setdefault((c.row, c.status), []).append(c.metric)
    hints = {
        "better": " (improved beyond noise: acknowledge it with ivrom regress --update)",
        "missing": " (no value on one side)",
    }
    problems += [
        f"{row} {', '.join(metrics)}: {status}{hints.get(status, '')}"
        for (row, status), metrics in grouped.items()
    ]
    return CaseReport(
        name=case.name,
        status="fail" if problems else "pass",
        checks=tuple(checks),
        images=tuple(images),
        notes=tuple(notes),
        problems=tuple(problems),
    )


def _changes(old: dict[str, Any] | None, new: dict[str, Any]) -> list[str]:
    """What ``--update`` changed, one line each."""
    if old is None:
        return ["new baseline"]
    lines = []
    if old.get("settings") != new["settings"]:
        lines.append(f"settings {old.get('settings')} → {new['settings']}")
    if old.get("scene") != new["scene"]:
        lines.append("scene changed")
    if old.get("description") != new["description"]:
        lines.append("description changed")
    old_rows, new_rows = old.get("rows", {}), new["rows"]
    for row in sorted(set(old_rows) - set(new_rows)):
        lines.append(f"row {row} removed")
    for row, entry in new_rows.items():
        before = old_rows.get(row)
        if before is None:
            lines.append(f"row {row} added")
            continue
        for metric, m in entry["metrics"].items():
            b = before.get("metrics", {}).get(metric, {})
            if b.get("value") != m["value"] or b.get("sigma") != m["sigma"]:
                lines.append(
                    f"{row} {metric}: {_num(b.get('value'))} → {_num(m['value'])} "
                    f"(σ {_num(b.get('sigma'))} → {_num(m['sigma'])})"
                )
        if before.get("image_sha256") != entry["image_sha256"]:
            lines.append(
                f"{row} image hash {str(before.get('image_sha256'))[:12]} → "
                f"{entry['image_sha256'][:12]}"
            )
    old_p, new_p = old.get("provenance", {}), new["provenance"]
    for key in ("variant", "versions"):
        if old_p.get(key) != new_p.get(key):
            lines.append(f"{key} {old_p.get(key)} → {new_p.get(key)}")
    return lines


def _pick_variant(context: ReferenceContext, baseline: dict[str, Any] | None) -> ReferenceContext:
    """The context to render a case with: its variant as requested, else its baseline's where
    that works here (so the references are bit-identical to the baseline's), else None (the best
    that works)."""
    if context.variant is not None or baseline is None:
        return context
    wanted = baseline.get("provenance", {}).get("variant")
    if not isinstance(wanted, str) or not wanted or "," in wanted:
        return context
    from reference.cache import ReferenceCache
    from reference.variant import probe_variant

    ok, _ = probe_variant(wanted, cache_dir=ReferenceCache(context.cache_dir).root)
    return context.replace(variant=wanted) if ok else context


def run_regress(
    folder: str | Path,
    *,
    update: bool = False,
    cases: Sequence[str] = (),
    overrides: Sequence[str] = (),
    context: ReferenceContext | None = None,
) -> RegressReport:
    """Check (or with ``update``, rewrite) every case of a suite folder.

    Parameters
    ----------
    folder : str or Path
        The suite: ``<case>.toml`` case files and their ``<case>.json`` baselines.
    update : bool
        Write the baselines anew (atomically); a file whose content would differ only in commit
        and date is left as it is.
    cases : sequence of str
        Only these cases (default: all). An unknown name is a missing case.
    overrides : sequence of str
        ``--set`` items applied to every case's scene (checks only: not with ``update``).
    context : ReferenceContext, optional
        Reference cache (``use_cache=False`` renders every reference anew and stores nothing),
        Mitsuba variant (default: each baseline's where it works) and DrJit threads.

    Returns
    -------
    RegressReport
        ``failed`` is true when a metric is out of tolerance, settings differ, or a case file or
        baseline is missing.

    Raises
    ------
    InputError
        The folder does not exist or holds no case, a case file is malformed, a baseline unreadable.
    """
    from ivrom.atomic import write_text_atomic
    from reference.context import ReferenceContext

    context = context if context is not None else ReferenceContext()
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"suite folder {folder} does not exist")
    if update and overrides:
        raise InputError("--set cannot be used with --update: baselines come from the case files")
    case_files = {p.stem: p for p in sorted(folder.glob("*.toml"))}
    baseline_files = {p.stem: p for p in sorted(folder.glob("*.json"))}
    if not case_files and not baseline_files:
        raise InputError(f"suite folder {folder} holds no case (<case>.toml) files")
    wanted = list(cases) or sorted(set(case_files) | set(baseline_files))

    reports: list[CaseReport] = []
    todo: list[tuple[Case, dict[str, Any] | None]] = []
    for name in wanted:
        if name not in case_files:
            why = (
                f"baseline {baseline_files[name].name} has no case file {name}.toml "
                "(restore it, or delete the baseline)"
                if name in baseline_files
                else f"no case {name} in {folder}"
            )
            reports.append(CaseReport(name, "missing", problems=(why,)))
            continue
        case = load_case(case_files[name])
        baseline = read_baseline(baseline_files[name]) if name in baseline_files else None
        if baseline is None and not update:
            why = f"no baseline {name}.json (run ivrom regress --update)"
            reports.append(CaseReport(name, "missing", problems=(why,)))
            continue
        todo.append((case, baseline))

    for case, baseline in todo:
        measurement = measure_case(
            case, overrides=overrides, context=_pick_variant(context, baseline)
        )
        if not update:
            reports.append(_check_case(case, baseline, measurement, overrides))
            continue
        new = make_baseline(case, measurement)
        if baseline is not None and baseline_for_comparison(baseline) == baseline_for_comparison(
            json.loads(baseline_text(new))
        ):
            reports.append(CaseReport(case.name, "unchanged"))
            continue
        write_text_atomic(folder / f"{case.name}.json", baseline_text(new))
        reports.append(
            CaseReport(
                case.name,
                "new" if baseline is None else "updated",
                changes=tuple(_changes(baseline, new)),
            )
        )
    order = {n: i for i, n in enumerate(wanted)}
    reports.sort(key=lambda r: order.get(r.name, len(order)))
    return RegressReport(folder.name, str(folder), update, tuple(reports))


# --------------------------------------------------------------------------------------------
# Output


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def _num(v: float | None) -> str:
    return "–" if v is None else f"{v:.6g}"


def format_report(report: RegressReport, *, verbose: bool = False) -> list[str]:
    """The human-readable report, one string per line: the metrics out of tolerance and the
    failing cases (every metric, changed image and note with ``verbose``), then a one-line
    summary."""
    lines = []
    if report.update:
        for c in report.cases:
            lines.append(f"{c.name}: {c.status}")
            lines += [f"  {x}" for x in c.changes + c.problems]
        lines.append(
            f"regress --update {report.folder}: "
            + ", ".join(f"{c.name} {c.status}" for c in report.cases)
        )
        return lines
    header = (
        f"{'case':12s} {'row':12s} {'metric':17s} {'baseline':>12s} {'new':>12s} "
        f"{'limit':>11s}  status"
    )
    table = []
    n_checks = n_failed = n_images = n_notes = 0
    for c in report.cases:
        for m in c.checks:
            n_checks += 1
            n_failed += m.failed
            if not (m.failed or verbose):
                continue
            status = "improved — run --update" if m.status == "better" else m.status
            if m.failed:
                status = f"FAIL {status}"
            limit = "–" if m.limit is None else f"±{m.limit:.3g}"
            table.append(
                f"{c.name:12s} {m.row:12s} {m.metric:17s} {_num(m.baseline):>12s} "
                f"{_num(m.new):>12s} {limit:>11s}  {status}"
            )
        for img in c.images:
            if img["changed"]:
                n_images += 1
                if verbose:
                    table.append(
                        f"{c.name:12s} {img['row']:12s} {'image sha256':17s} "
                        f"{str(img['baseline'])[:12]:>12s} {img['new'][:12]:>12s} "
                        f"{'':>11s}  changed (reported, not a failure)"
                    )
    if table:
        lines += [header, "-" * len(header), *table, ""]
    for c in report.cases:
        n_notes += len(c.notes)
        if not (c.failed or verbose):
            continue
        verdict = {"pass": "pass", "fail": "FAIL", "missing": "FAIL (missing)"}[c.status]
        lines.append(f"{c.name}: {verdict}")
        lines += [f"  problem: {p}" for p in c.problems]
        lines += [f"  note: {n}" for n in c.notes]
    hidden = "" if verbose or not (n_notes or n_checks > n_failed) else " (--verbose: all)"
    notes = f", {_plural(n_notes, 'note')}" if n_notes else ""
    lines.append(
        f"regress {report.folder}: {_plural(len(report.cases), 'case')}, "
        f"{_plural(n_checks, 'metric')}, "
        f"{n_failed} out of tolerance, {n_images} IVROM images changed{notes}; "
        + ("FAILED" if report.failed else "passed")
        + hidden
    )
    return lines


def junit_xml(report: RegressReport) -> str:
    """The report as JUnit XML for CI: one test case per metric check (class: the regression
    case, name: ``row.metric``), and one per case for a problem outside the metrics (a missing
    baseline or case file, different settings)."""
    import xml.etree.ElementTree as ET

    suite = ET.Element("testsuite", name=f"ivrom regress {report.suite}")
    n_tests = n_failures = 0
    for c in report.cases:
        # The metrics' own problems read "ROW METRIC, ...: STATUS"; the rest are the case's.
        rows = {f"{m.row} " for m in c.checks}
        own = [p for p in c.problems if not any(p.startswith(r) for r in rows)]
        for m in c.checks:
            n_tests += 1
            case = ET.SubElement(suite, "testcase", classname=c.name, name=f"{m.row}.{m.metric}")
            if m.failed:
                n_failures += 1
                limit = "–" if m.limit is None else f"±{m.limit:.3g}"
                ET.SubElement(
                    case,
                    "failure",
                    message=f"{m.status}: baseline {_num(m.baseline)}, new {_num(m.new)}, "
                    f"limit {limit}",
                )
        if own or (c.failed and not c.checks):
            n_tests += 1
            case = ET.SubElement(suite, "testcase", classname=c.name, name="case")
            n_failures += 1
            ET.SubElement(case, "failure", message="; ".join(own) or c.status)
    notes = [f"{c.name}: {n}" for c in report.cases for n in c.notes]
    if notes:
        ET.SubElement(suite, "system-out").text = "\n".join(notes)
    suite.set("tests", str(n_tests))
    suite.set("failures", str(n_failures))
    suite.set("errors", "0")
    ET.indent(suite)
    return (
        '<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(suite, encoding="unicode") + "\n"
    )
