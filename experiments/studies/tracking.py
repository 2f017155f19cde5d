"""The tracking study: how well IVROM's parts follow Mitsuba's estimators across a sweep.

For each IVROM part (docs/design.md §5: the shadow term and the direct model against single
scattering, the indirect buffer against multiple-only scattering, the whole model against
multiple scattering) and each finished point of a sweep, ``results.jsonl`` holds two energies:
the mean luminance over the medium's pixels of the IVROM image and of the matching Mitsuba
estimator (radiance units). A part *tracks* when its energy moves with the estimator's as the
medium changes, whatever its constant bias:

- ``log_slope``: the least-squares slope of ``ln E_ivrom`` on ``ln E_mitsuba`` (1: a change of
  x % in Mitsuba's energy comes with x % in IVROM's; 0: IVROM does not follow at all);
- ``log_r``: the Pearson correlation of the two logs;
- ``ratio``: ``E_ivrom / E_mitsuba`` (median, min, max): the bias;
- per axis, ``r`` and ``slope``: the correlation of ``ln ratio`` with the axis' number and the
  slope of the least-squares line (``ln ratio`` per unit of the axis), and the median ratio at
  each of the axis' values: which parameter the error follows.

:func:`analyse` computes them into ``tracking.json``; :func:`plot_tracking` draws
``tracking.png``: per part, its energy against Mitsuba's (log–log, with the fit) and its ratio
against each axis.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from experiments.figures import plain_text, save_figure
from experiments.studies.sweep.results import RESULTS_FILE, SPEC_FILE, read_results
from ivrom.atomic import write_text_atomic
from ivrom.errors import InputError
from ivrom.models import INDIRECT_MODELS

__all__ = [
    "PARTS",
    "analyse",
    "load_sweep_results",
    "plot_tracking",
    "summary_lines",
    "tracking_figure",
]

#: IVROM part (a comparison row) → the Mitsuba estimator it approximates; the other indirect
#: models (``kniss``, ``oz``: :data:`ivrom.models.INDIRECT_MODELS`) are opt-in rows (a sweep
#: file's ``rows``), alternatives to ``indirect`` (docs/tracking.md).
PARTS: dict[str, str] = {
    "shadow": "single",
    "direct": "single",
    "indirect": "multiple_only",
    "ivrom": "multiple",
    **{m: "multiple_only" for m in INDIRECT_MODELS},
}
_ESTIMATOR_NAMES = {
    "single": "single scattering",
    "multiple_only": "multiple − single",
    "multiple": "multiple scattering",
}


def load_sweep_results(out: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """``sweep.json`` and the last record of each of its points (in grid order).

    Raises
    ------
    InputError
        The folder holds no sweep (no ``sweep.json``) or it is unreadable.
    """
    out = Path(out)
    try:
        spec = json.loads((out / SPEC_FILE).read_text())
    except FileNotFoundError:
        raise InputError(f"{out}: no {SPEC_FILE} (not a sweep output folder)") from None
    except (OSError, ValueError) as e:
        raise InputError(f"{out / SPEC_FILE}: unreadable ({e})") from None
    done = read_results(out / RESULTS_FILE)
    records = [done[p["id"]] for p in spec.get("points", []) if p["id"] in done]
    return spec, records


# A log ratio that varies by less than this across the points is constant: the parameter scales
# IVROM and Mitsuba alike (albedo does, for single scattering), and a correlation is undefined.
_CONSTANT_LOG = 1e-6


def _fit(x: np.ndarray, y: np.ndarray) -> tuple[float | None, float | None]:
    """Least-squares slope of y on x and Pearson r; r is ``None`` where y is constant, both are
    where x is."""
    if len(x) < 2 or np.ptp(x) == 0:
        return None, None
    if np.ptp(y) <= _CONSTANT_LOG:
        return 0.0, None
    slope = float(np.polyfit(x, y, 1)[0])
    return slope, float(np.corrcoef(x, y)[0, 1])


def _finite_or_none(x: float | None) -> float | None:
    return x if x is not None and math.isfinite(x) else None


def analyse(spec: dict[str, Any], records: list[dict[str, Any]]) -> dict[str, Any]:
    """The tracking numbers of every part over the finished points.

    Parameters
    ----------
    spec : dict
        ``sweep.json``.
    records : list of dict
        ``results.jsonl`` records of the spec's points.

    Returns
    -------
    dict
        ``{"sweep", "points", "ok", "failed", "axes", "parts": {part: {"estimator", "n",
        "log_slope", "log_r", "ratio": {"median", "min", "max"}, "relmse_median",
        "axes": {key: {"r", "slope", "median_ratio": {value: ratio}}}}}}``; energies are mean
        luminances over the medium's pixels. Points where either energy is not positive are
        left out of a part (``n`` counts the rest).
    """
    ok = [r for r in records if r.get("status") == "ok"]
    axes = [a for a in spec.get("axes", []) if len({x for x in a["numbers"] if x is not None}) > 1]
    parts: dict[str, Any] = {}
    for part, estimator in PARTS.items():
        rows = [(r, r["rows"][part]) for r in ok if part in r.get("rows", {})]
        rows = [
            (r, row)
            for r, row in rows
            if (row["energy"]["ivrom"] or 0) > 0 and (row["energy"]["reference"] or 0) > 0
        ]
        if not rows:
            continue
        e_iv = np.array([row["energy"]["ivrom"] for _, row in rows])
        e_ref = np.array([row["energy"]["reference"] for _, row in rows])
        log_ratio = np.log(e_iv / e_ref)
        slope, r = _fit(np.log(e_ref), np.log(e_iv))
        relmse = [row["metrics"].get("relmse") for _, row in rows]
        relmse = [x for x in relmse if x is not None]
        by_axis = {}
        for a in axes:
            nums = np.array(
                [
                    np.nan if p["numbers"].get(a["key"]) is None else p["numbers"][a["key"]]
                    for p, _ in rows
                ],
                dtype=float,
            )
            keep = np.isfinite(nums)
            a_slope, a_r = _fit(nums[keep], log_ratio[keep])
            medians = {}
            for value in sorted(set(nums[keep].tolist())):
                medians[f"{value:g}"] = float(
                    np.exp(np.median(log_ratio[keep][nums[keep] == value]))
                )
            by_axis[a["key"]] = {
                "name": a["name"],
                "r": _finite_or_none(a_r),
                "slope": _finite_or_none(a_slope),
                "median_ratio": medians,
            }
        parts[part] = {
            "estimator": estimator,
            "n": len(rows),
            "log_slope": _finite_or_none(slope),
            "log_r": _finite_or_none(r),
            "ratio": {
                "median": float(np.exp(np.median(log_ratio))),
                "min": float(np.exp(log_ratio.min())),
                "max": float(np.exp(log_ratio.max())),
            },
            "relmse_median": float(np.median(relmse)) if relmse else None,
            "axes": by_axis,
        }
    return {
        "sweep": spec.get("name"),
        "quick": bool(spec.get("quick")),
        "points": len(spec.get("points", [])),
        "ok": len(ok),
        "failed": sum(1 for r in records if r.get("status") == "failed"),
        "axes": [{"key": a["key"], "name": a["name"]} for a in axes],
        "parts": parts,
    }


def summary_lines(result: dict[str, Any]) -> list[str]:
    """The analysis as a few lines of text (one per part, then its axes)."""
    lines = [
        f"tracking over {result['ok']} of {result['points']} points"
        + (f" ({result['failed']} failed)" if result["failed"] else "")
    ]

    def fmt(x: float | None) -> str:
        return "–" if x is None else f"{x:.3g}"

    def corr(x: float | None) -> str:
        return "–" if x is None else f"{x:+.2f}"

    for part, p in result["parts"].items():
        ratio = p["ratio"]
        lines.append(
            f"{part:9s} vs {p['estimator']:13s} slope {fmt(p['log_slope'])}, r {corr(p['log_r'])}, "
            f"ratio {fmt(ratio['median'])} [{fmt(ratio['min'])}, {fmt(ratio['max'])}], "
            f"relMSE {fmt(p['relmse_median'])}"
        )
        for a in p["axes"].values():
            med = ", ".join(f"{k}: {v:.3g}" for k, v in a["median_ratio"].items())
            lines.append(f"    {a['name']:22s} r {corr(a['r'])}  median ratio {med}")
    return lines


def _geometric(nums: np.ndarray) -> bool:
    """Whether an axis' values read best on a log scale: positive, spanning at least 8×, and
    (with three or more) spaced by similar factors, like a density scale 0.25, 1, 4."""
    values = np.unique(nums[np.isfinite(nums)])
    if values.size < 2 or values[0] <= 0 or values[-1] < 8 * values[0]:
        return False
    steps = values[1:] / values[:-1]
    return bool(steps.max() <= 2 * steps.min())


def plot_tracking(out: str | Path) -> tuple[Path, Path, dict[str, Any]]:
    """Analyse a sweep folder and write ``tracking.json``, ``tracking.png`` and ``tracking.svg``
    (atomically).

    Returns
    -------
    (Path, Path, dict)
        The PNG, the JSON and the analysis (:func:`analyse`).

    Raises
    ------
    InputError
        Not a sweep folder, or no finished point to plot.
    """
    from experiments.figures import figure_style

    out = Path(out)
    spec, records = load_sweep_results(out)
    result = analyse(spec, records)
    if not result["parts"]:
        raise InputError(f"{out}: no finished point to plot")
    with figure_style():
        fig = tracking_figure(spec, records, result)
    png, _ = save_figure(fig, out / "tracking.png")
    js = out / "tracking.json"
    write_text_atomic(js, json.dumps(result, indent=1) + "\n")
    return png, js, result


def tracking_figure(spec: dict[str, Any], records: list[dict[str, Any]], result: dict[str, Any]):
    """The tracking plot of :func:`analyse`'s ``result``, a Figure at print size: per part, its
    energy against Mitsuba's and its ratio against each axis (call inside
    :func:`experiments.figures.figure_style`)."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    from experiments.figures import PAGE_WIDTH_IN

    ok = [r for r in records if r.get("status") == "ok"]
    parts = list(result["parts"])
    axes = result["axes"]
    colour_key = axes[0]["key"] if axes else None
    ncols = 1 + len(axes)
    fig = Figure(figsize=(PAGE_WIDTH_IN, 2.1 * len(parts) + 0.9), layout="constrained")
    grid = fig.subplots(len(parts), ncols, squeeze=False)
    plain = FuncFormatter(lambda v, _: f"{v:g}")

    def log_axis(axis, values: np.ndarray) -> None:
        # Ticks at 1, 2, 5 per decade, or at every digit where the data span less than ×3.
        narrow = values.max() < 3 * values.min()
        axis.set_major_locator(LogLocator(subs=np.arange(1.0, 10.0) if narrow else (1.0, 2.0, 5.0)))
        axis.set_major_formatter(plain)
        axis.set_minor_formatter(NullFormatter())

    style = {"cmap": "viridis", "s": 14, "edgecolors": "none"}
    if colour_key is not None:
        numbers = [r["numbers"].get(colour_key) for r in ok]
        known = [x for x in numbers if x is not None]
        style.update(vmin=min(known), vmax=max(known))
    mappable = None
    for i, part in enumerate(parts):
        p = result["parts"][part]
        recs = [
            (r, r["rows"][part])
            for r in ok
            if part in r["rows"]
            and (r["rows"][part]["energy"]["ivrom"] or 0) > 0
            and (r["rows"][part]["energy"]["reference"] or 0) > 0
        ]
        c = None if colour_key is None else [r["numbers"].get(colour_key) for r, _ in recs]
        e_iv = np.array([row["energy"]["ivrom"] for _, row in recs])
        e_ref = np.array([row["energy"]["reference"] for _, row in recs])
        err = np.array([row["energy"]["reference_stderr"] or 0.0 for _, row in recs])
        ax = grid[i, 0]
        ax.errorbar(e_ref, e_iv, xerr=err, fmt="none", ecolor="0.6", lw=0.8, zorder=1)
        mappable = ax.scatter(e_ref, e_iv, c=c, zorder=2, **style)
        lo = min(e_ref.min(), e_iv.min()) / 1.5
        hi = max(e_ref.max(), e_iv.max()) * 1.5
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="equal")
        if p["log_slope"] is not None:
            fit = np.polyfit(np.log(e_ref), np.log(e_iv), 1)
            xs = np.geomspace(e_ref.min(), e_ref.max(), 20)
            ax.plot(xs, np.exp(np.polyval(fit, np.log(xs))), "C3-", lw=1, label="fit")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlim(lo, hi)
        ax.set_ylim(lo, hi)
        ax.set_xlabel(f"Mitsuba {_ESTIMATOR_NAMES[p['estimator']]}")
        ax.set_ylabel(f"IVROM {part}")
        slope = "–" if p["log_slope"] is None else f"{p['log_slope']:.2f}"
        r = "–" if p["log_r"] is None else f"{p['log_r']:.3f}"
        ax.set_title(f"{part} energy\nslope {slope}, r {r}")
        ax.legend(loc="upper left")
        ratio = e_iv / e_ref
        for j, a in enumerate(axes, start=1):
            ax = grid[i, j]
            nums = np.array([r["numbers"].get(a["key"]) for r, _ in recs], dtype=float)
            ax.scatter(nums, ratio, c=c, **style)
            med = p["axes"][a["key"]]["median_ratio"]
            ax.plot([float(k) for k in med], list(med.values()), "k-", lw=1)
            ax.axhline(1.0, color="0.5", lw=0.8, ls="--")
            ax.set_yscale("log")
            log_axis(ax.yaxis, np.append(ratio, 1.0))
            if _geometric(nums):
                ax.set_xscale("log")
                ax.xaxis.set_major_formatter(plain)
                ax.xaxis.set_minor_formatter(NullFormatter())
                ax.set_xticks(sorted(set(nums[np.isfinite(nums)].tolist())))
            ax.set_xlabel(plain_text(a["name"]))
            ax.set_ylabel(f"{part} / Mitsuba")
            ar = p["axes"][a["key"]]["r"]
            ax.set_title(
                f"ratio vs {plain_text(a['name'].split(' (')[0])}\n"
                f"r {'–' if ar is None else f'{ar:.2f}'}"
            )
    if colour_key is not None and mappable is not None:
        fig.colorbar(mappable, ax=grid, shrink=0.3, label=plain_text(axes[0]["name"]))
    fig.suptitle(
        f"sweep {plain_text(spec.get('name'))}: IVROM's parts against Mitsuba's estimators\n"
        "(energy = mean luminance over the medium; line: median per value)"
    )
    return fig
