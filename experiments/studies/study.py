"""``ivrom study``: every indirect model scored against multiple − single scattering on a suite
of scene families beyond the tracking sweep's phantom (issue 25, docs/tracking.md).

Each family is a sweep file of ``experiments/sweeps/study/`` (:func:`family_files`): one kind
of medium or light (the phase's asymmetry, chromatic albedo, thin shells, layers, several
materials, a CT volume through a preset, the light's direction, the optical depth) with a few
points along its own axes. The study runs every family as a sweep
(:func:`experiments.studies.sweep.driver.run_sweep`, resumable, on one Dask cluster) with one row
per model of
:data:`ivrom.render.INDIRECT_MODELS`, read at run time, and scores (:func:`score_study`):

- every indirect model against Mitsuba's multiple − single estimator, and the whole ``ivrom``
  model against multiple scattering (:func:`scored_models`);
- per family and over all families: the energy ratio ``E_model / E_mitsuba`` (median, min,
  max; energies the mean luminance over the medium's pixels), the least-squares ``log_slope``
  of ``ln E_model`` on ``ln E_mitsuba`` and their correlation ``log_r``, the per-pixel
  correlation of the two luminance images (median over points, beside the ceiling the
  reference's noise puts on it) and the relMSE (median);
- **held out**, leave one family out: the one parameter the study fits, a global scale ``s``
  per model (the geometric mean of its energy ratio over the other families, which minimises
  their mean squared log ratio), applied to the held-out family's energies and images; the
  scores of every family so corrected, pooled. The slope and the pixel correlation do not
  change with a scale; the ratio's spread does only through the families' different ``s``.
- the issue's target (:data:`TARGET`) on the model as it is and held out.

Outputs, in ``--out``: ``families/NAME/`` (each family's ``sweep.json`` and ``results.jsonl``),
``study.json`` (schema ``experiments/schemas/study.schema.json``) and ``study-MODEL.png``
(``.svg``): per model its energies against Mitsuba's, coloured by family, and its ratio per
family, raw and held out.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ivrom.errors import InputError

if TYPE_CHECKING:
    from reference.context import ReferenceContext

__all__ = [
    "FAMILY_DIR",
    "STUDY_FILE",
    "TARGET",
    "family_files",
    "group_scores",
    "heldout_scores",
    "run_families",
    "run_study",
    "score_study",
    "scored_models",
    "select_families",
    "study_figure",
    "summary_lines",
    "validate_study_json",
    "write_study",
]

#: The families' sweep files.
FAMILY_DIR = Path(__file__).parent.parent / "sweeps" / "study"
STUDY_FILE = "study.json"
SCHEMA_FILE = Path(__file__).parent.parent / "schemas" / "study.schema.json"
#: Issue 25's target, on the held-out families: log slope at least this, median ratio within
#: this range, max / min ratio at most this, median per-pixel r at least this.
TARGET = {"log_slope": 0.9, "median_ratio": (0.8, 1.25), "ratio_spread": 3.0, "pixel_r": 0.8}


# -- the suite ----------------------------------------------------------------------------------
def family_files() -> dict[str, Path]:
    """Family name (the file's stem) → its sweep file, in name order."""
    return {p.stem: p for p in sorted(FAMILY_DIR.glob("*.toml"))}


def select_families(names: str | Sequence[str] | None) -> dict[str, Path]:
    """The families ``--families`` names (comma-separated or a list; ``None``: all).

    Raises
    ------
    InputError
        An unknown or empty name.
    """
    known = family_files()
    if names is None:
        return known
    wanted = [n.strip() for n in (names.split(",") if isinstance(names, str) else names)]
    if not wanted or not all(wanted):
        raise InputError("--families: expected comma-separated family names")
    unknown = [n for n in wanted if n not in known]
    if unknown:
        raise InputError(
            f"--families: unknown family {unknown[0]!r} (families: {', '.join(known)})"
        )
    return {n: known[n] for n in dict.fromkeys(wanted)}


def scored_models() -> dict[str, str]:
    """Model (a comparison row) → the Mitsuba estimator it is scored against: every model of
    :data:`ivrom.render.INDIRECT_MODELS` (read now, so that a model added there is scored)
    against ``multiple_only``, then ``ivrom`` against ``multiple``."""
    from ivrom.render import INDIRECT_MODELS

    return {**{m: "multiple_only" for m in INDIRECT_MODELS}, "ivrom": "multiple"}


def _extra_rows() -> tuple[str, ...]:
    """The opt-in rows (:data:`experiments.comparison.compare.EXTRA_ROWS`) the scored models
    need."""
    from experiments.comparison.compare import EXTRA_ROWS

    wanted = scored_models()
    return tuple(r.name for r in EXTRA_ROWS if r.name in wanted)


def run_families(
    families: dict[str, Path],
    out: Path,
    *,
    quick: bool = False,
    fresh: bool = False,
    workers: int | None = None,
    context: ReferenceContext | None = None,
) -> tuple[dict[str, list[dict[str, Any]]], dict[str, Any]]:
    """Run every family's sweep into ``out/families/NAME`` on one embedded Dask cluster.

    Parameters
    ----------
    families : dict
        Name → sweep file (:func:`select_families`).
    out : Path
        The study's folder.
    quick : bool
        Each family's ``--quick`` version (first and last value per axis, ``[quick].set``).
    fresh : bool
        Delete each family's results first (after a change of the renderer).
    workers : int, optional
        Workers of the cluster (default :func:`experiments.studies.sweep.driver.default_workers`).
    context : ReferenceContext, optional
        The reference cache, variant, threads and progress
        (:func:`experiments.studies.sweep.driver.run_sweep`).

    Returns
    -------
    (dict, dict)
        Family → the records of its finished points (grid order); and the run's facts:
        ``{"seconds", "points", "ran", "failed"}``.
    """
    from experiments.studies.sweep.driver import _client, pending_points, run_sweep
    from experiments.studies.sweep.spec import load_sweep
    from experiments.studies.tracking import load_sweep_results
    from reference.context import ReferenceContext

    context = context if context is not None else ReferenceContext()
    specs = {}
    for name, path in families.items():
        spec = load_sweep(path)
        spec = spec.quick_version() if quick else spec
        specs[name] = dataclasses.replace(spec, rows=_extra_rows())
    t0 = time.perf_counter()
    ran = failed = points = 0
    records: dict[str, list[dict[str, Any]]] = {}
    with contextlib.ExitStack() as stack:
        client = None
        for i, (name, spec) in enumerate(specs.items(), start=1):
            folder = out / "families" / name
            n = len(spec.points())
            todo = n if fresh else len(pending_points(spec, folder))
            print(
                f"study: family {i}/{len(specs)} {name}: {n} points, {todo} to run", file=sys.stderr
            )
            if todo and client is None:
                # One cluster for every family, started only if a point is to run.
                client = stack.enter_context(_client(None, workers, False))
            summary = run_sweep(spec, folder, client=client, context=context, fresh=fresh)
            points += summary.total
            ran += summary.ran
            failed += summary.failed
            records[name] = [r for r in load_sweep_results(folder)[1] if r.get("status") == "ok"]
    facts = {"seconds": time.perf_counter() - t0, "points": points, "ran": ran, "failed": failed}
    return records, facts


# -- scoring ------------------------------------------------------------------------------------
def _model_points(records: dict[str, list[dict[str, Any]]], model: str) -> list[dict[str, Any]]:
    """A model's scorable points: ``{"family", "e_model", "e_ref", "pixel_r",
    "pixel_r_ceiling", "relmse", "terms", "seconds"}`` per record whose row has positive
    energies on both sides."""
    out = []
    for family, recs in records.items():
        for r in recs:
            row = r.get("rows", {}).get(model)
            if row is None:
                continue
            e_model, e_ref = row["energy"]["ivrom"], row["energy"]["reference"]
            if not (e_model or 0) > 0 or not (e_ref or 0) > 0:
                continue
            pixels = row.get("pixels") or {}
            out.append(
                {
                    "family": family,
                    "e_model": float(e_model),
                    "e_ref": float(e_ref),
                    "pixel_r": pixels.get("r"),
                    "pixel_r_ceiling": pixels.get("r_ceiling"),
                    "relmse": row.get("metrics", {}).get("relmse"),
                    "terms": pixels.get("relmse_terms"),
                    "seconds": row.get("ivrom_seconds"),
                }
            )
    return out


def _median(values: Sequence[float | None]) -> float | None:
    known = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.median(known)) if known else None


def group_scores(points: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The tracking scores of a group of points.

    Parameters
    ----------
    points : sequence of dict
        Each with ``e_model`` and ``e_ref`` (the model's and Mitsuba's energies: mean luminance
        over the medium, radiance units, positive) and ``pixel_r``, ``pixel_r_ceiling``,
        ``relmse`` (float or ``None``: unknown;
        :func:`experiments.studies.sweep.worker.pixel_statistics`).

    Returns
    -------
    dict
        ``{"n", "log_slope", "log_r", "ratio": {"median", "min", "max"}, "pixel_r_median",
        "pixel_r_ceiling_median", "relmse_median"}``; ``log_slope`` and ``log_r`` are ``None``
        with fewer than two points or where either energy does not vary.
    """
    from experiments.studies.heldout import tracking_numbers

    e_model = np.array([p["e_model"] for p in points], float)
    e_ref = np.array([p["e_ref"] for p in points], float)
    t = tracking_numbers(e_model, e_ref)
    return {
        "n": len(points),
        "log_slope": t["log_slope"] if len(points) > 1 else None,
        "log_r": t["log_r"] if len(points) > 1 else None,
        "ratio": {"median": t["median"], "min": t["min"], "max": t["max"]},
        "pixel_r_median": _median([p.get("pixel_r") for p in points]),
        "pixel_r_ceiling_median": _median([p.get("pixel_r_ceiling") for p in points]),
        "relmse_median": _median([p.get("relmse") for p in points]),
    }


def _scaled_relmse(terms: Sequence[float] | None, s: float) -> float | None:
    """relMSE of an image scaled by ``s``: ``s² A − 2 s B + C``
    (:func:`experiments.studies.sweep.worker.pixel_statistics`)."""
    if terms is None:
        return None
    a, b, c = terms
    return max(float(s * s * a - 2 * s * b + c), 0.0)


def heldout_scores(points: list[dict[str, Any]]) -> dict[str, Any]:
    """Leave-one-family-out scores of a global scale per model.

    For each family ``F`` the scale ``s_F = exp(mean ln(E_model / E_ref))`` over the points of
    the other families (the least-squares fit of ``ln s`` to their log ratios) divides the
    model's energies and images on ``F``.

    Parameters
    ----------
    points : list of dict
        A model's points (``family``, ``terms`` and :func:`group_scores`' keys).

    Returns
    -------
    dict
        ``{"scale_all", "families": {F: {"scale", **group_scores}}, "overall": group_scores}``
        (the held-out scores pooled over every family); ``families`` leaves out a family with no
        other family to fit on (``overall`` is then ``None``).
    """
    log_ratio = np.log([p["e_model"] / p["e_ref"] for p in points])
    fams = list(dict.fromkeys(p["family"] for p in points))
    per_family: dict[str, Any] = {}
    pooled: list[dict[str, Any]] = []
    for f in fams:
        train = [i for i, p in enumerate(points) if p["family"] != f]
        if not train:
            continue
        scale = float(np.exp(np.mean(log_ratio[train])))
        held = [
            {
                **p,
                "e_model": p["e_model"] / scale,
                "relmse": _scaled_relmse(p["terms"], 1.0 / scale),
            }
            for p in points
            if p["family"] == f
        ]
        pooled += held
        per_family[f] = {"scale": scale, **group_scores(held)}
    return {
        "scale_all": float(np.exp(np.mean(log_ratio))) if len(points) else None,
        "families": per_family,
        "overall": group_scores(pooled) if pooled else None,
    }


def _target(scores: dict[str, Any] | None) -> dict[str, Any] | None:
    """Which of :data:`TARGET`'s criteria ``scores`` (:func:`group_scores`) meets."""
    if scores is None:
        return None
    lo, hi = TARGET["median_ratio"]
    ratio = scores["ratio"]
    checks = {
        "log_slope": scores["log_slope"] is not None and scores["log_slope"] >= TARGET["log_slope"],
        "median_ratio": lo <= ratio["median"] <= hi,
        "ratio_spread": ratio["max"] <= TARGET["ratio_spread"] * ratio["min"],
        "pixel_r": scores["pixel_r_median"] is not None
        and scores["pixel_r_median"] >= TARGET["pixel_r"],
    }
    return {**checks, "met": all(checks.values())}


def _model_scores(points: list[dict[str, Any]], estimator: str) -> dict[str, Any]:
    """One model's entry of ``study.json`` (:func:`score_study`)."""
    fams = list(dict.fromkeys(p["family"] for p in points))
    families = {f: group_scores([p for p in points if p["family"] == f]) for f in fams}
    overall = group_scores(points)
    heldout = heldout_scores(points)
    return {
        "estimator": estimator,
        "seconds_median": _median([p["seconds"] for p in points]),
        "families": families,
        "overall": overall,
        "heldout": heldout,
        "target": {"as_is": _target(overall), "heldout": _target(heldout["overall"])},
    }


def score_study(records: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Every scored model's numbers over the families' records.

    Parameters
    ----------
    records : dict
        Family → its ``ok`` sweep records (:func:`experiments.studies.sweep.worker.run_point`).

    Returns
    -------
    dict
        ``{"families": {F: points}, "models": {model: {"estimator", "seconds_median",
        "families", "overall", "heldout", "target", "cost_vs_indirect"}}}``; a model with no
        scorable point is left out.
    """
    models = {}
    for model, estimator in scored_models().items():
        points = _model_points(records, model)
        if points:
            models[model] = _model_scores(points, estimator)
    base = models.get("indirect", {}).get("seconds_median")
    for m in models.values():
        cost = m["seconds_median"]
        m["cost_vs_indirect"] = cost / base if cost is not None and base else None
    return {"families": {f: len(r) for f, r in records.items()}, "models": models}


# -- outputs ------------------------------------------------------------------------------------
def validate_study_json(data: dict[str, Any]) -> None:
    """Check ``study.json`` against ``experiments/schemas/study.schema.json``.

    Raises
    ------
    jsonschema.ValidationError
        It does not conform (a bug: the study writes nothing then).
    """
    import jsonschema

    schema = json.loads(SCHEMA_FILE.read_text())
    jsonschema.validate(data, schema, cls=jsonschema.Draft202012Validator)


def _fmt(x: float | None, spec: str = ".3g") -> str:
    return "–" if x is None else format(x, spec)


def summary_lines(result: dict[str, Any]) -> list[str]:
    """The study as text: per model its overall and held-out scores, then one line per family."""
    lines = [
        f"study over {sum(result['families'].values())} points in {len(result['families'])} "
        "families"
    ]
    for name, m in result["models"].items():
        for label, s in (("overall", m["overall"]), ("held out", m["heldout"]["overall"])):
            if s is None:
                continue
            ratio = s["ratio"]
            lines.append(
                f"{name:9s} {label:8s} slope {_fmt(s['log_slope'], '.2f')}, r "
                f"{_fmt(s['log_r'], '.2f')}, ratio {_fmt(ratio['median'])} "
                f"[{_fmt(ratio['min'])}, {_fmt(ratio['max'])}], pixel r "
                f"{_fmt(s['pixel_r_median'], '.2f')} (ceiling "
                f"{_fmt(s['pixel_r_ceiling_median'], '.2f')}), relMSE {_fmt(s['relmse_median'])}"
            )
        for f, s in m["families"].items():
            ratio = s["ratio"]
            lines.append(
                f"    {f:10s} slope {_fmt(s['log_slope'], '.2f')}, ratio {_fmt(ratio['median'])} "
                f"[{_fmt(ratio['min'])}, {_fmt(ratio['max'])}], pixel r "
                f"{_fmt(s['pixel_r_median'], '.2f')} (ceiling "
                f"{_fmt(s['pixel_r_ceiling_median'], '.2f')})"
            )
    return lines


def _two_and_five(value: float, _pos: int) -> str:
    """A log axis' minor tick label: the ticks at 2 and 5 times a power of ten, others blank."""
    mantissa = value / 10 ** math.floor(math.log10(value)) if value > 0 else 0.0
    return f"{value:g}" if any(math.isclose(mantissa, m) for m in (2.0, 5.0)) else ""


def study_figure(model: str, result: dict[str, Any], records: dict[str, list[dict[str, Any]]]):
    """One model's figure, a Figure at print size (call inside
    :func:`experiments.figures.figure_style`): its energies against Mitsuba's (log–log, one
    colour per family) and its energy ratio per family, as it is (filled) and held out (open).
    """
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter

    from experiments.figures import PAGE_WIDTH_IN

    m = result["models"][model]
    points = _model_points(records, model)
    fams = list(m["families"])
    fig = Figure(figsize=(PAGE_WIDTH_IN, 3.4), layout="constrained")
    left, right = fig.subplots(1, 2, width_ratios=(1, 1.4))
    e_model = np.array([p["e_model"] for p in points])
    e_ref = np.array([p["e_ref"] for p in points])
    for i, f in enumerate(fams):
        keep = np.array([p["family"] == f for p in points])
        left.scatter(e_ref[keep], e_model[keep], s=14, color=f"C{i % 10}", label=f)
        ratio = e_model[keep] / e_ref[keep]
        x = np.full(ratio.size, float(i)) + np.linspace(-0.15, 0.15, ratio.size)
        right.scatter(x, ratio, s=14, color=f"C{i % 10}")
        scale = m["heldout"]["families"].get(f, {}).get("scale")
        if scale is not None:
            right.scatter(x + 0.3, ratio / scale, s=14, facecolors="none", color=f"C{i % 10}")
    lo = min(e_ref.min(), e_model.min()) / 1.5
    hi = max(e_ref.max(), e_model.max()) * 1.5
    left.plot([lo, hi], [lo, hi], "k--", lw=0.8)
    left.set(xscale="log", yscale="log", xlim=(lo, hi), ylim=(lo, hi))
    estimator = "multiple − single" if m["estimator"] == "multiple_only" else "multiple"
    left.set_xlabel(f"Mitsuba {estimator}")
    left.set_ylabel(f"{model} energy")
    o = m["overall"]
    left.set_title(f"energy: slope {_fmt(o['log_slope'], '.2f')}, r {_fmt(o['log_r'], '.2f')}")
    fig.legend(loc="outside lower center", ncols=min(len(fams), 8))
    for y, style in (
        (1.0, "--"),
        (TARGET["median_ratio"][0], ":"),
        (TARGET["median_ratio"][1], ":"),
    ):
        right.axhline(y, color="0.5", lw=0.8, ls=style)
    right.set_yscale("log")
    right.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    right.yaxis.set_minor_formatter(FuncFormatter(_two_and_five))
    right.set_xticks(range(len(fams)), fams, rotation=45, ha="right")
    right.set_ylabel(f"{model} / Mitsuba")
    h = m["heldout"]["overall"]
    right.set_title(
        f"ratio per family (open: held out), median {_fmt(o['ratio']['median'])}"
        + ("" if h is None else f" / {_fmt(h['ratio']['median'])}")
    )
    fig.suptitle(f"ivrom study: {model} against Mitsuba's {estimator} on {len(fams)} families")
    return fig


def write_study(out: Path, result: dict[str, Any], records: dict[str, list[dict[str, Any]]]):
    """Validate and write ``study.json`` and one figure per model (each file atomically).

    Returns
    -------
    list of Path
        The files written: ``study.json``, then each model's PNG and SVG.
    """
    from experiments.figures import figure_style, save_figure
    from ivrom.atomic import write_text_atomic

    validate_study_json(result)
    written = []
    for model in result["models"]:
        with figure_style():
            fig = study_figure(model, result, records)
        written += save_figure(fig, out / f"study-{model}.png")
    write_text_atomic(out / STUDY_FILE, json.dumps(result, indent=1) + "\n")
    return [out / STUDY_FILE, *written]


def run_study(
    out: str | Path,
    *,
    families: str | Sequence[str] | None = None,
    quick: bool = False,
    fresh: bool = False,
    workers: int | None = None,
    context: ReferenceContext | None = None,
) -> dict[str, Any]:
    """Run the chosen families (resuming), score every model and write the outputs.

    Parameters
    ----------
    out : str or Path
        The study's folder.
    families, quick, fresh, workers, context
        :func:`select_families` and :func:`run_families`.

    Returns
    -------
    dict
        ``study.json``'s content.

    Raises
    ------
    InputError
        An unknown family, an unwritable folder, or no point finished.
    """
    from ivrom.atomic import make_output_folder

    chosen = select_families(families)
    out = Path(out)
    make_output_folder(out)
    records, facts = run_families(
        chosen, out, quick=quick, fresh=fresh, workers=workers, context=context
    )
    scored = score_study(records)
    if not scored["models"]:
        raise InputError(f"{out}: no point finished, nothing to score")
    from ivrom.render import INDIRECT_MODELS

    result = {
        "study": "issue 25",
        "quick": bool(quick),
        "indirect_models": list(INDIRECT_MODELS),
        "run": facts,
        **scored,
    }
    write_study(out, result, records)
    return result
