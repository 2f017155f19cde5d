"""The comparison's report: its verdict, the metric table, PNG panels, EXRs, HTML and Markdown.

The page leads with its answer (:mod:`experiments.comparison.verdict`): per reference estimator, the
row that tracks it best, its margin over the runner-up and over the noise floor, and each row's
energy. The table groups the rows by estimator and marks the best value of each column.

Every image is shown at one fixed exposure, the scene's white radiance ``max(E) p(θ)``
(:func:`ivrom.preview.white_radiance`), so IVROM and the reference can be compared by eye.
Error maps, each also written as an EXR (``error_<row>.exr``, for tev): the signed relative
error ``(x − r) / (r + 0.01 mean(r))``, the z-score ``(x − r) / stderr(r)`` (the error in units
of the reference's own standard error), and HDR-FLIP's per-pixel error on [0, 1].
"""

from __future__ import annotations

import base64
import html
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from experiments.comparison.metric_registry import SCORES, metric
from experiments.comparison.metrics import MASK_CHANNEL, flip_hdr_map
from experiments.comparison.verdict import (
    ESTIMATOR_ORDER,
    ESTIMATOR_TITLES,
    EstimatorVerdict,
    best_of,
    headline,
    verdicts,
)
from experiments.figures import plain_text, save_figure
from ivrom.atomic import make_output_folder, write_text_atomic
from ivrom.exr import write_exr
from ivrom.preview import to_srgb8, white_radiance

__all__ = [
    "RELATIVE_ERROR_RANGE",
    "TABLE_COLUMNS",
    "Z_RANGE",
    "find_convergence",
    "relative_error_map",
    "write_images",
    "write_report",
    "z_score_map",
]

#: (metric key, column title, format): one column per metric that scores the image
#: (:data:`experiments.comparison.metric_registry.SCORES`); each shows its noise floor beside it.
TABLE_COLUMNS = tuple((m.key, m.column, m.fmt) for m in SCORES)
#: The relative-error map's colour range: ±100 % (beyond it the colour bar's arrows).
RELATIVE_ERROR_RANGE = 1.0
#: The z-score map's colour range, in reference standard errors: inside ±2 the error is noise
#: (:data:`experiments.comparison.verdict.RESOLVED_FACTOR`), at ±5 it is surely not.
Z_RANGE = 5.0
_BAD_COLOUR = "0.6"


def relative_error_map(reference: np.ndarray, test: np.ndarray) -> np.ndarray:
    """Signed relative error of the channel means, ``(x − r) / (|r| + 0.01 mean(r))``, (H, W)."""
    r = np.asarray(reference, dtype=np.float64).mean(axis=-1)
    x = np.asarray(test, dtype=np.float64).mean(axis=-1)
    eps = 0.01 * max(float(r.mean()), 1e-30)
    return (x - r) / (np.abs(r) + eps)


def z_score_map(reference: np.ndarray, test: np.ndarray, stderr: np.ndarray) -> np.ndarray:
    """The error in units of the reference's standard error, ``(x̄ − r̄) / s̄``, (H, W).

    Channel means of the test ``x̄``, the reference ``r̄`` and of its standard errors ``s̄``: the
    three channels come from the same paths, so the mean's standard error is taken as the mean
    of theirs (fully correlated; an upper bound, so ``|z|`` is if anything too small). NaN
    where the reference has no standard error (no sample reached the pixel: black background).
    """
    # float64: the difference of two float32 images cancels their leading digits.
    diff = np.asarray(test, np.float64).mean(axis=-1) - np.asarray(reference, np.float64).mean(
        axis=-1
    )
    s = np.asarray(stderr, dtype=np.float64).mean(axis=-1)
    out = np.full(diff.shape, np.nan)
    np.divide(diff, s, out=out, where=s > 0)
    return out


def _maps(comparison, r) -> dict[str, np.ndarray]:
    estimator = r.row.reference_estimator
    ref = comparison.reference.mean[estimator]
    return {
        "relative_error": relative_error_map(ref, r.image),
        "z": z_score_map(ref, r.image, comparison.reference.stderr[estimator]),
        "flip_hdr": flip_hdr_map(ref, r.image, mask=comparison.mask),
    }


def _colorbar(fig, im, ax, label: str, extend: str) -> None:
    bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, extend=extend)
    bar.set_label(label, fontsize=8)
    bar.ax.tick_params(labelsize=7)


def _panel(fig, ax_row, comparison, r, maps, white: float) -> None:
    estimator = r.row.reference_estimator.replace("_", "-")
    ref = comparison.reference.mean[r.row.reference_estimator]
    ax_row[0].imshow(to_srgb8(r.image, white))
    ax_row[0].set_title(f"{r.name}: IVROM {r.row.ivrom_model}", fontsize=9)
    ax_row[1].imshow(to_srgb8(ref, white))
    ax_row[1].set_title(f"Mitsuba {estimator}", fontsize=9)
    im = ax_row[2].imshow(
        maps["relative_error"],
        cmap="RdBu_r",
        vmin=-RELATIVE_ERROR_RANGE,
        vmax=RELATIVE_ERROR_RANGE,
    )
    ax_row[2].set_title("relative error", fontsize=9)
    _colorbar(
        fig, im, ax_row[2], "(IVROM − Mitsuba) / Mitsuba\nblue: too dark, red: too bright", "both"
    )
    cmap = _with_bad("RdBu_r")
    im = ax_row[3].imshow(maps["z"], cmap=cmap, vmin=-Z_RANGE, vmax=Z_RANGE)
    ax_row[3].set_title("z-score (error ÷ stderr)", fontsize=9)
    _colorbar(
        fig,
        im,
        ax_row[3],
        "(IVROM − Mitsuba) / σ_Mitsuba, blue: too dark\n|z| < 2: noise; grey: no σ",
        "both",
    )
    im = ax_row[4].imshow(maps["flip_hdr"], cmap="magma", vmin=0.0, vmax=1.0)
    ax_row[4].set_title(f"HDR-FLIP (mean {r.metrics['flip_hdr']:.3f})", fontsize=9)
    _colorbar(fig, im, ax_row[4], "HDR-FLIP error\n0: identical, 1: maximal", "neither")
    for ax in ax_row:
        ax.set_axis_off()


def _with_bad(name: str):
    from matplotlib import colormaps

    return colormaps[name].with_extremes(bad=_BAD_COLOUR)


def _save(fig, path: Path) -> None:
    save_figure(fig, path)


def _channels(image: np.ndarray, prefix: str = "") -> dict[str, np.ndarray]:
    return {f"{prefix}{c}": image[..., i] for i, c in enumerate("RGB")}


def write_images(comparison, out_dir: str | Path) -> dict[str, Path]:
    """Write the comparison's EXRs into ``out_dir``: ``reference.exr``, ``ivrom_<row>.exr`` and
    ``error_<row>.exr``, each with the scored pixels as its ``mask.Y`` channel
    (:data:`experiments.comparison.metrics.MASK_CHANNEL`); returns the paths by file name.

    ``error_<row>.exr`` holds ``relative_error.Y``, ``z.Y`` and ``flip_hdr.Y`` (the report's
    maps; ``z`` NaN where the reference has no standard error) and ``difference.R/G/B``
    (IVROM − Mitsuba, radiance).
    """
    from reference import write_reference_exr

    out = make_output_folder(out_dir)
    mask = {MASK_CHANNEL: comparison.mask.astype(np.float32)}
    scene = comparison.scene
    written: dict[str, Path] = {}
    for r in comparison.rows:
        path = out / f"ivrom_{r.name}.exr"
        write_exr(
            path,
            {**_channels(r.image), **mask},
            {
                "ivrom": {
                    "row": r.name,
                    "model": r.row.ivrom_model,
                    "overrides": r.row.overrides,
                    "scene_toml": scene.to_toml(),
                    "scene_hash": scene.content_hash(),
                    "commit": comparison.versions.get("commit"),
                }
            },
        )
        written[path.name] = path
    path = out / "reference.exr"
    write_reference_exr(path, comparison.reference, extra_channels=mask)
    written[path.name] = path
    for r in comparison.rows:
        maps = _maps(comparison, r)
        ref = comparison.reference.mean[r.row.reference_estimator]
        channels = {f"{k}.Y": v for k, v in maps.items()}
        channels.update(_channels(r.image - ref, "difference."))
        path = out / f"error_{r.name}.exr"
        write_exr(
            path,
            {**channels, **mask},
            {
                "error": {
                    "row": r.name,
                    "reference_estimator": r.row.reference_estimator,
                    "relative_error": "(x - r) / (|r| + 0.01 mean(r)), channel means",
                    "z": "(x - r) / stderr(r), channel means; NaN where stderr is 0",
                    "flip_hdr": "HDR-FLIP per pixel, both images over the reference's mean",
                    "difference": "IVROM - Mitsuba, radiance",
                }
            },
        )
        written[path.name] = path
    return written


def find_convergence(comparison, folders: list[Path]) -> dict[str, Any] | None:
    """``converge.json`` of the same scene and reference, where ``ivrom converge`` wrote it.

    Looks for ``<folder>/<scene>-converge-<hash>/converge.json`` (``ivrom converge``'s default
    output) in each folder; a file counts only if its ``scene_hash`` is the comparison's scene's
    and its reference key the comparison's (the same scene, ``[ivrom]`` included, and the same
    reference, so its level-1 values are this table's).
    """
    scene = comparison.scene
    name = f"{scene.name}-converge-{scene.content_hash()}"
    for folder in folders:
        path = Path(folder) / name / "converge.json"
        if not path.is_file():
            continue
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if not isinstance(data, dict):
            continue
        same_scene = data.get("scene_hash") == scene.content_hash()
        same_reference = (data.get("reference") or {}).get("key") == comparison.reference_key
        if same_scene and same_reference:
            return data
    return None


# --------------------------------------------------------------------------------------------
# The table


def _cell(metrics: dict, floors: dict, key: str, fmt: str) -> str:
    """A metric's value, ``± KEY_stderr`` where the row has one, and its floor in parentheses
    (``≤`` where it is a ceiling), the row's own ``KEY_floor`` metric before the shared one."""
    value = metrics.get(key)
    text = "–" if value is None else fmt.format(value)
    floor = metrics.get(f"{key}_floor")
    if floor is None:
        floor = floors.get(f"{key}_floor")
    if metrics.get(f"{key}_stderr") is not None:
        text += f" ± {metrics[f'{key}_stderr']:.2g}"
    if floor is not None:
        ceiling = metric(key).floor_word == "ceiling"
        text += f" (≤ {fmt.format(floor)})" if ceiling else f" ({fmt.format(floor)})"
    return text


def _times_floor(row: dict) -> str:
    floor = row["metrics"].get("relmse_floor") or (row.get("floors") or {}).get("relmse_floor")
    if not floor:
        return "–"
    return f"{row['metrics']['relmse'] / floor:.0f}×"


def _split(convergence: dict | None, name: str) -> str:
    split = ((convergence or {}).get("rows") or {}).get(name)
    if split is None:
        return "–"
    model = split.get("continuum", {}).get("relmse_corrected")
    grid = split.get("discretization", {}).get("relmse_corrected")
    if model is None or grid is None:
        return "–"
    return f"{model:.3g} / {grid:.3g}"


def _header(convergence: dict | None) -> list[str]:
    cols = ["row", "IVROM", *[t for _, t, _ in TABLE_COLUMNS[:1]], "relMSE ÷ floor"]
    cols += [t for _, t, _ in TABLE_COLUMNS[1:]]
    if convergence is not None:
        cols.append("model / discretization (relMSE)")
    return [*cols, "IVROM s"]


def _groups(data: dict, convergence: dict | None):
    """Per estimator: its title, best row, and rows as (name, cells, best-column flags)."""
    order = {e: i for i, e in enumerate(ESTIMATOR_ORDER)}
    estimators = sorted(
        {r["reference_estimator"] for r in data["rows"]}, key=lambda e: order.get(e, 99)
    )
    for estimator in estimators:
        group = [r for r in data["rows"] if r["reference_estimator"] == estimator]
        best_by = {key: best_of(group, key) for key, _, _ in TABLE_COLUMNS}
        rows = []
        for r in group:
            cells = [r["name"], r["ivrom_model"]]
            flags = [False, False]
            for i, (key, _, fmt) in enumerate(TABLE_COLUMNS):
                cells.append(_cell(r["metrics"], r.get("floors") or {}, key, fmt))
                flags.append(len(group) > 1 and best_by.get(key) == r["name"])
                if i == 0:
                    cells.append(_times_floor(r))
                    flags.append(False)
            if convergence is not None:
                cells.append(_split(convergence, r["name"]))
                flags.append(False)
            cells.append(f"{r['ivrom_seconds']:.3f}")
            flags.append(False)
            rows.append((r["name"], cells, flags))
        yield estimator, best_by.get("relmse"), rows


def _markdown_table(data: dict, convergence: dict | None) -> list[str]:
    header = _header(convergence)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for estimator, best, rows in _groups(data, convergence):
        title = ESTIMATOR_TITLES.get(estimator, estimator)
        lines.append(f"| **{title}** |" + " |" * (len(header) - 1))
        for name, cells, flags in rows:
            shown = [f"**{c}**" if f else c for c, f in zip(cells, flags, strict=True)]
            if name == best and len(rows) > 1:
                shown[0] = f"**{name}** ★"
            lines.append("| " + " | ".join(shown) + " |")
    return lines


def _html_table(data: dict, convergence: dict | None) -> str:
    header = _header(convergence)
    out = ["<table>", "<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>"]
    for estimator, best, rows in _groups(data, convergence):
        title = html.escape(ESTIMATOR_TITLES.get(estimator, estimator))
        out.append(f'<tr class="group"><th colspan="{len(header)}">against {title}</th></tr>')
        for name, cells, flags in rows:
            marked = name == best and len(rows) > 1
            tds = []
            for i, (c, f) in enumerate(zip(cells, flags, strict=True)):
                text = html.escape(c) + (" ★" if i == 0 and marked else "")
                tds.append(f'<td class="top">{text}</td>' if f else f"<td>{text}</td>")
            cls = ' class="best"' if marked else ""
            out.append(f"<tr{cls}>" + "".join(tds) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


# --------------------------------------------------------------------------------------------
# The page


def _verdict_lines(found: tuple[EstimatorVerdict, ...]) -> list[tuple[str, list[str]]]:
    return [(ESTIMATOR_TITLES.get(v.estimator, v.estimator), v.sentences()) for v in found]


def _truncation_text(ref: dict) -> str:
    """What the multiple estimator's depth cap may have cost (reference.estimators.roulette)."""
    bound = ref.get("truncation_bound")
    if bound is None:
        return ""
    if bound["radiance"] is None:
        return f", depth cap {ref.get('max_depth')} at albedo 1: no bound on its bias"
    if bound["radiance"] == 0:
        return ", every scattering order (no truncation bias)"
    rel = "" if bound["relative"] is None else f", {bound['relative']:.2g} of the mean"
    return f", depth cap {ref.get('max_depth')}: truncation bias ≤ {bound['radiance']:.2g}{rel}"


def _footer(data: dict) -> str:
    ref = data["reference"]
    versions = ", ".join(f"{k} {v}" for k, v in data["versions"].items())
    return (
        f"Made by ivrom at {data['versions'].get('commit', '?')}. Reference: Mitsuba "
        f"{ref.get('mitsuba', '?')} ({ref['variant']}, {ref.get('integrator', '?')}), "
        f"{ref['spp']} spp in {ref['passes']} passes{_truncation_text(ref)}, "
        f"seed {ref.get('seed', '?')}, rendered at "
        f"{ref.get('commit', '?')}, {ref['seconds']:.1f} s{' (cached)' if ref['cached'] else ''}, "
        f"cache key {ref.get('key', '?')}. Versions: {versions}."
    )


_LEGEND = (
    "Values in parentheses are noise floors: what the metric reads for a perfect image, given "
    "the reference's noise (for SSIM a ceiling, marked ≤: the best a perfect image reaches). "
    "↓: lower is better, ↑: higher is better, → 1: closest to 1 is best; energy ± its standard "
    "error from the reference's noise. Bold: the best value of its estimator's rows; ★: the "
    "row of lowest relMSE. relMSE ÷ floor: how far beyond the reference's noise the error is "
    "(≤ 2: indistinguishable at this spp)."
)


def write_report(
    comparison,
    out_dir: str | Path,
    *,
    convergence: dict[str, Any] | None = None,
) -> dict[str, Path]:
    """Write the comparison's files into ``out_dir`` (created if missing); returns the paths by
    name.

    The EXRs of :func:`write_images`, ``panels.png``, ``panel_<row>.png``, ``report.html`` and
    ``report.md``. The page leads with the verdict
    (:func:`experiments.comparison.verdict.verdicts`).

    Parameters
    ----------
    comparison : experiments.comparison.compare.Comparison
    out_dir : str or Path
        The output folder.
    convergence : dict, optional
        ``converge.json`` of the same scene and reference (:func:`find_convergence`): adds the
        model / discretization column and the split to the verdict.
    """
    out = make_output_folder(out_dir)
    written: dict[str, Path] = dict(write_images(comparison, out))
    written.update(_write_panels(comparison, out))
    data = comparison.to_json()
    page = _Page(
        comparison=comparison,
        data=data,
        found=verdicts(data["rows"], (convergence or {}).get("rows")),
        convergence=convergence,
        files=[
            "metrics.json",
            "report.md",
            "panels.png",
            *sorted(n for n in written if n.endswith(".exr")),
        ],
    )
    written["report.md"] = out / "report.md"
    write_text_atomic(written["report.md"], page.markdown())
    written["report.html"] = out / "report.html"
    write_text_atomic(written["report.html"], page.html(written["panels"]))
    return written


def _write_panels(comparison, out: Path) -> dict[str, Path]:
    """``panels.png`` (every row) and ``panel_<row>.png``, each with its SVG."""
    white = white_radiance(comparison.scene)
    written: dict[str, Path] = {}
    maps = {r.name: _maps(comparison, r) for r in comparison.rows}
    n = len(comparison.rows)
    fig = Figure(figsize=(16, 3.0 * n), layout="constrained")
    axes = fig.subplots(n, 5, squeeze=False)
    for ax_row, r in zip(axes, comparison.rows, strict=True):
        _panel(fig, ax_row, comparison, r, maps[r.name], white)
    fig.suptitle(f"{plain_text(comparison.scene.name)}: IVROM against Mitsuba", fontsize=11)
    written["panels"] = out / "panels.png"
    _save(fig, written["panels"])
    for r in comparison.rows:
        fig = Figure(figsize=(16, 3.2), layout="constrained")
        axes = fig.subplots(1, 5, squeeze=False)
        _panel(fig, axes[0], comparison, r, maps[r.name], white)
        written[f"panel_{r.name}"] = out / f"panel_{r.name}.png"
        _save(fig, written[f"panel_{r.name}"])
    return written


_STYLE = """body { font-family: sans-serif; margin: 2em; max-width: 1400px; }
table { border-collapse: collapse; font-size: 0.85em; }
td, th { border: 1px solid #bbb; padding: 3px 6px; text-align: right; }
td:first-child, th:first-child { text-align: left; }
tr.group th { text-align: left; background: #eef; }
tr.best td { background: #fff6d6; }
td.top { font-weight: bold; }
.answer { border-left: 4px solid #36c; padding: 0.2em 1em; background: #f6f8ff; }
img { max-width: 100%; }
pre { font-size: 0.75em; background: #f4f4f4; padding: 1em; overflow-x: auto; }
footer { font-size: 0.8em; color: #444; margin-top: 2em; }"""


@dataclass(frozen=True)
class _Page:
    """The report's text, in Markdown and in HTML: the verdict, the table, the files."""

    comparison: Any
    data: dict[str, Any]
    found: tuple[EstimatorVerdict, ...]
    convergence: dict[str, Any] | None
    files: list[str]

    @property
    def title(self) -> str:
        return f"{self.comparison.scene.name}: IVROM against Mitsuba"

    @property
    def scored(self) -> str:
        return (
            f"Scene hash {self.data['scene_hash']}; {self.data['mask_pixels']} pixels see the "
            "medium and are scored (the EXRs' mask channel)."
        )

    def markdown(self) -> str:
        md = [f"# {self.title}", "", "## The answer", ""]
        md += [f"- {line}" for line in headline(self.found)]
        for heading, sentences in _verdict_lines(self.found):
            md += ["", f"**Against {heading}.** " + " ".join(sentences)]
        md += ["", "## The metrics", "", self.scored, "", _LEGEND, ""]
        md += _markdown_table(self.data, self.convergence)
        md += ["", "![panels](panels.png)", "", "## Files", ""]
        md += [f"- [{f}]({f})" for f in self.files]
        md += ["", _footer(self.data), ""]
        return "\n".join(md)

    def html(self, panels: Path) -> str:
        b64 = base64.b64encode(panels.read_bytes()).decode()
        image = f'<img alt="{html.escape(panels.stem)}" src="data:image/png;base64,{b64}">'
        answer = "".join(f"<li>{html.escape(line)}</li>" for line in headline(self.found))
        detail = "".join(
            f"<p><b>Against {html.escape(h)}.</b> {html.escape(' '.join(s))}</p>"
            for h, s in _verdict_lines(self.found)
        )
        links = "".join(
            f'<li><a href="{html.escape(f)}">{html.escape(f)}</a></li>' for f in self.files
        )
        c = self.comparison
        prov = html.escape(json.dumps(c.reference.provenance, indent=1, default=str))
        return f"""<!doctype html>
<html><head><meta charset="utf-8">
<title>{html.escape(c.scene.name)}: IVROM vs Mitsuba</title>
<style>
{_STYLE}
</style></head><body>
<h1>{html.escape(self.title)}</h1>
<div class="answer"><h2>The answer</h2><ul>{answer}</ul>{detail}</div>
<h2>The metrics</h2>
<p>{html.escape(self.scored)}</p>
<p>{html.escape(_LEGEND)}</p>
{_html_table(self.data, self.convergence)}
<p>IVROM preprocessing {c.preprocess_s:.3f} s. Images at one fixed exposure (white
radiance = max(E)·p(θ)); relative error (x − r)/(r + 0.01·mean r), blue where IVROM is too dark;
z-score: the error in units of the reference's standard error; HDR-FLIP per pixel. Every map
is also in error_ROW.exr.</p>
{image}
<h2>Files</h2><ul>{links}</ul>
<h2>Provenance</h2><pre>{prov}</pre>
<footer>{html.escape(_footer(self.data))}</footer>
</body></html>
"""
