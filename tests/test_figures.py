"""Figures fit for a paper: PNG at >= 150 dpi beside SVG, text >= 8 pt at print size, no text
clipped, on every figure the project writes from stored or synthetic results."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest
from matplotlib.figure import Figure
from PIL import Image

from experiments.figures import (
    DPI,
    MIN_FONT_PT,
    PAGE_WIDTH_IN,
    figure_problems,
    figure_style,
    save_figure,
)
from experiments.performance.bench import scaling_figure, skipping_figure, time_vs_error_figure
from experiments.studies.tracking import analyse, tracking_figure

BENCH_JSON = Path(__file__).parent.parent / "docs" / "bench" / "bench.json"


def test_dpi_and_font_meet_the_paper_bar():
    assert DPI >= 150 and MIN_FONT_PT >= 8


def test_problems_are_found():
    with figure_style():
        fig = Figure(figsize=(PAGE_WIDTH_IN + 1, 2))  # no layout engine to make room
        ax = fig.subplots()
        ax.set_title("tiny", fontsize=6)
        ax.annotate("far off", (1.0, 0.5), xytext=(200, 0), textcoords="offset points")
    problems = figure_problems(fig)
    assert any("in wide" in p for p in problems)
    assert "text 'tiny' at 6.0 pt" in problems
    assert any("outside the figure" in p and "far off" in p for p in problems)


def test_save_figure_writes_png_at_dpi_and_svg_with_text(tmp_path):
    with figure_style():
        fig = Figure(figsize=(3, 2), layout="constrained")
        fig.subplots().set_title("a title")
    written = save_figure(fig, tmp_path / "f.png")
    assert [p.name for p in written] == ["f.png", "f.svg"]
    with Image.open(written[0]) as im:
        assert im.size == (3 * DPI, 2 * DPI)
        assert im.info["dpi"] == pytest.approx((DPI, DPI), abs=0.5)
    svg = written[1].read_text()
    assert "<svg" in svg and "a title" in svg  # text stays text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.png", "f.svg"]  # no temporaries


def test_bench_figures_from_the_stored_bench_json():
    data = json.loads(BENCH_JSON.read_text())
    for draw in (scaling_figure, skipping_figure):
        assert figure_problems(draw(data)) == []
    fig = time_vs_error_figure(data)
    assert figure_problems(fig) == []
    # Every Mitsuba point is labelled with its spp, inside its panel.
    renderer = fig.canvas.get_renderer()
    for ax in fig.axes:
        if not ax.get_visible() or not ax.texts:
            continue
        row = ax.get_title().split(":")[0]
        spp = {str(p["spp"]) for p in data["time_vs_error"] if p["row"] == row and "spp" in p}
        assert {t.get_text() for t in ax.texts} == spp
        box = ax.get_window_extent(renderer)
        for t in ax.texts:
            ext = t.get_window_extent(renderer)
            assert box.x0 <= ext.x0 and ext.x1 <= box.x1 and box.y0 <= ext.y0 and ext.y1 <= box.y1


def _sweep() -> tuple[dict, list]:
    """A three-axis sweep like experiments/sweeps/tracking.toml, with known energies."""
    albedo, density, angle = [0.1, 0.5, 0.9, 0.99], [0.25, 1.0, 4.0], [0.0, 90.0, 150.0]
    records = []
    for i, (a, d, g) in enumerate(itertools.product(albedo, density, angle)):
        e = 0.02 * a * d / (1 - 0.8 * a) * (1 + g / 300)
        factors = {"shadow": 0.9, "direct": 0.8, "indirect": a, "ivrom": 0.6}
        rows = {
            part: {
                "metrics": {"relmse": 0.1},
                "energy": {"ivrom": e * f, "reference": e, "reference_stderr": 1e-4},
            }
            for part, f in factors.items()
        }
        numbers = {"a": a, "d": d, "g": g}
        records.append({"id": str(i), "status": "ok", "numbers": numbers, "rows": rows})
    spec = {
        "name": "tracking",
        "axes": [
            {"key": "a", "name": "albedo", "numbers": albedo},
            {"key": "d", "name": "density scale", "numbers": density},
            {"key": "g", "name": "light angle (degrees)", "numbers": angle},
        ],
        "points": [{"id": r["id"]} for r in records],
    }
    return spec, records


def test_tracking_figure_is_fit_to_print():
    spec, records = _sweep()
    with figure_style():
        fig = tracking_figure(spec, records, analyse(spec, records))
    assert figure_problems(fig) == []
