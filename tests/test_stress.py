"""``ivrom stress``: the quick catalogue passes, writes stress.json, and reports broken cases."""

from __future__ import annotations

import json

import numpy as np
import pytest

import experiments.checks.stress as stress
from ivrom.cli import main


def test_quick_stress_passes_and_writes_json(tmp_path, capsys):
    out = tmp_path / "stress"
    assert main(["stress", "--quick", "--out", str(out)]) == 0
    table = capsys.readouterr().out
    data = json.loads((out / "stress.json").read_text())
    assert data["quick"] is True and data["passed"] is True and data["failed"] == []
    names = {c["name"] for c in data["cases"]}
    assert {"extinction-1e6", "float32-2000-slices", "view-tie-45-xz", "albedo-1"} <= names
    assert all(c["passed"] and not c["problems"] for c in data["cases"])
    # Passing: one summary line; every case with --verbose.
    assert table.splitlines() == [stress.format_table(data)[0]]
    assert table.startswith(f"stress: {len(names)}/{len(names)} cases passed")
    verbose = stress.format_table(data, verbose=True)
    assert len([line for line in verbose if line.endswith("  ok")]) == len(names)
    assert not [p for p in out.iterdir() if ".tmp-" in p.name]


class _FakeRendering:
    def __init__(self, image):
        self.image = image


def _nan_case(ctx: stress.StressContext) -> stress.Check:
    # A renderer that returns NaN, seen through the generic checks exactly as a real render.
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(
            stress, "render", lambda scene, model: _FakeRendering(np.full((8, 8, 3), np.nan))
        )
        ctx.render(ctx.scene(np.ones((2, 2, 2))), "absorption")
    return stress.Check(0.0, 0.0)


def _raises(ctx: stress.StressContext) -> stress.Check:
    raise RuntimeError("boom")


def _broken_invariant(ctx: stress.StressContext) -> stress.Check:
    return stress.Check(0.5, 0.1, "deviation above tolerance")


def test_injected_broken_cases_are_reported_failing(tmp_path, capsys, monkeypatch):
    good = next(c for c in stress.CATALOGUE if c.name == "extinction-0")
    broken = [
        stress.StressCase("nan", "finite", _nan_case),
        stress.StressCase("raises", "no exception", _raises),
        stress.StressCase("invariant", "within tolerance", _broken_invariant),
    ]
    monkeypatch.setattr(stress, "CATALOGUE", [good, *broken])
    out = tmp_path / "s"
    assert main(["stress", "--quick", "--out", str(out), "--json"]) == 1
    printed = json.loads(capsys.readouterr().out)
    data = json.loads((out / "stress.json").read_text())
    assert printed == data
    assert data["passed"] is False and data["failed"] == ["nan", "raises", "invariant"]
    by_name = {c["name"]: c for c in data["cases"]}
    assert by_name["extinction-0"]["passed"]
    assert "NaN" in by_name["nan"]["problems"][0]
    assert "RuntimeError: boom" in by_name["raises"]["problems"][0]
    assert by_name["raises"]["deviation"] == "inf"
    assert not by_name["invariant"]["passed"] and not by_name["invariant"]["problems"]
    table = stress.format_table(data)
    assert [line.split()[0] for line in table if line.endswith("FAIL")] == data["failed"]
    assert not any(line.startswith("extinction-0") for line in table)


def test_generic_checks_catch_negative_and_too_bright_images(tmp_path, monkeypatch):
    ctx = stress.StressContext(folder=tmp_path, quick=True)
    s = ctx.scene(np.ones((3, 3, 3)))
    bound = stress.energy_bound(s, "absorption")
    fake = iter([np.full((8, 8, 3), -1e-3), np.full((8, 8, 3), 2 * bound)])
    monkeypatch.setattr(stress, "render", lambda scene, model: _FakeRendering(next(fake)))
    ctx.render(s, "absorption")
    ctx.render(s, "absorption")
    assert "negative radiance" in ctx.problems[0]
    assert "above the energy bound" in ctx.problems[1]
