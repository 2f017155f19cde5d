"""The study suite (issue 25, ``experiments/studies/study.py``): its scoring on synthetic records
with known answers, the leave-one-family-out fit on a constructed case, the families as scenes, the
generators they add, and a small quick run end to end."""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hardened import one_line_error

from experiments.comparison.metrics import compute_metrics
from experiments.studies import study
from experiments.studies.sweep.driver import pending_points
from experiments.studies.sweep.results import RESULTS_FILE, SPEC_FILE
from experiments.studies.sweep.spec import load_sweep, point_scene
from experiments.studies.sweep.worker import pixel_statistics
from ivrom.cli import main
from ivrom.volume import GENERATORS, ct_head, layers, shepp_logan_3d


# -- synthetic records ---------------------------------------------------------------------------
def _row(e_model: float, e_ref: float, r: float = 1.0, terms=None) -> dict:
    return {
        "energy": {"ivrom": e_model, "reference": e_ref, "reference_stderr": 1e-4},
        "metrics": {"relmse": None if terms is None else terms[0] - 2 * terms[1] + terms[2]},
        "pixels": {"r": r, "relmse_terms": terms},
        "ivrom_seconds": 0.1,
    }


def _records(ratios: dict[str, float], models=("indirect", "kniss", "oz", "ivrom")) -> dict:
    """Per family, four points whose Mitsuba energies span ×8 and every model's is ``ratio``
    times it; a model that is exactly ``k`` times the reference image has relMSE terms
    ``[k² C, k C, C]``."""
    out = {}
    for family, k in ratios.items():
        recs = []
        for e_ref in (0.01, 0.02, 0.04, 0.08):
            c = 0.9
            rows = {m: _row(k * e_ref, e_ref, terms=[k * k * c, k * c, c]) for m in models}
            recs.append({"status": "ok", "rows": rows})
        out[family] = recs
    return out


def test_a_model_twice_the_reference_scores_ratio_2_slope_1_r_1():
    result = study.score_study(_records({"a": 2.0, "b": 2.0}))
    assert set(result["models"]) == {"indirect", "kniss", "oz", "ivrom"}
    assert result["models"]["ivrom"]["estimator"] == "multiple"
    for m in result["models"].values():
        for scores in (m["overall"], *m["families"].values()):
            assert scores["ratio"] == pytest.approx({"median": 2.0, "min": 2.0, "max": 2.0})
            assert scores["log_slope"] == pytest.approx(1.0)
            assert scores["log_r"] == pytest.approx(1.0)
            assert scores["pixel_r_median"] == 1.0
            assert scores["pixel_r_ceiling_median"] is None
            assert scores["relmse_median"] == pytest.approx(0.9)
        # Held out, the other family's scale (2) takes the bias away: ratio 1, relMSE 0.
        held = m["heldout"]
        assert held["scale_all"] == pytest.approx(2.0)
        assert held["overall"]["ratio"]["median"] == pytest.approx(1.0)
        assert held["overall"]["relmse_median"] == pytest.approx(0.0, abs=1e-12)
        assert m["target"]["as_is"] == {
            "log_slope": True,
            "median_ratio": False,
            "ratio_spread": True,
            "pixel_r": True,
            "met": False,
        }
        assert m["target"]["heldout"]["met"] is True
    study.validate_study_json(
        {
            "study": "t",
            "quick": False,
            "indirect_models": ["indirect"],
            "run": {"seconds": 0.0, "points": 8, "ran": 8, "failed": 0},
            **result,
        }
    )


def test_leave_one_family_out_fits_on_the_other_families():
    """Family a is ×2 and b ×8 off; each held-out family gets the other's scale: a 2/8, b 8/2.
    The third family c (×1) moves both: the scales are geometric means of the others."""
    held = study.score_study(_records({"a": 2.0, "b": 8.0}))["models"]["kniss"]["heldout"]
    assert held["families"]["a"]["scale"] == pytest.approx(8.0)
    assert held["families"]["b"]["scale"] == pytest.approx(2.0)
    assert held["families"]["a"]["ratio"]["median"] == pytest.approx(0.25)
    assert held["families"]["b"]["ratio"]["median"] == pytest.approx(4.0)
    # The median of eight ratios, four 0.25 and four 4: the mean of the middle two.
    assert held["overall"]["ratio"] == pytest.approx({"median": 2.125, "min": 0.25, "max": 4.0})
    assert held["scale_all"] == pytest.approx(4.0)
    three = study.score_study(_records({"a": 2.0, "b": 8.0, "c": 1.0}))["models"]["oz"]["heldout"]
    assert three["families"]["c"]["scale"] == pytest.approx(4.0)
    assert three["families"]["a"]["scale"] == pytest.approx(math.sqrt(8.0))
    # relMSE of the scaled image, s² A − 2 s B + C with s = 1/scale: (2/8 − 1)² C for a.
    assert held["families"]["a"]["relmse_median"] == pytest.approx((0.25 - 1) ** 2 * 0.9)


def test_a_model_that_does_not_follow_scores_slope_0_and_the_spread_fails():
    records = {"a": [], "b": []}
    for family, e_refs in (("a", (0.01, 0.02)), ("b", (0.04, 0.08))):
        for e in e_refs:
            records[family].append({"status": "ok", "rows": {"kniss": _row(0.03, e, r=0.5)}})
    m = study.score_study(records)["models"]["kniss"]
    assert m["overall"]["log_slope"] == pytest.approx(0.0)
    assert m["overall"]["ratio"]["max"] / m["overall"]["ratio"]["min"] == pytest.approx(8.0)
    assert m["overall"]["pixel_r_median"] == 0.5
    assert m["target"]["as_is"]["log_slope"] is False
    assert m["target"]["as_is"]["ratio_spread"] is False


def test_every_indirect_model_is_scored_even_one_added_later(monkeypatch):
    # The module (the package's ``ivrom.render`` attribute is the function of that name).
    monkeypatch.setattr(
        importlib.import_module("ivrom.render"),
        "INDIRECT_MODELS",
        ("indirect", "kniss", "oz", "newer"),
    )
    assert list(study.scored_models()) == ["indirect", "kniss", "oz", "newer", "ivrom"]
    result = study.score_study(_records({"a": 1.0, "b": 3.0}, ("indirect", "newer")))
    assert set(result["models"]) == {"indirect", "newer"}
    assert result["models"]["newer"]["cost_vs_indirect"] == pytest.approx(1.0)


def test_each_model_figure_is_fit_to_print():
    from experiments.figures import figure_problems, figure_style

    bias = (1, 2, 3, 0.5, 1, 1, 2, 4, 1, 1, 1, 1)
    records = _records({f: bias[i] for i, f in enumerate(study.family_files())})
    result = study.score_study(records)
    with figure_style():
        fig = study.study_figure("kniss", result, records)
    assert figure_problems(fig) == []
    labels = [t.get_text() for t in fig.axes[1].get_xticklabels()]
    assert labels == list(study.family_files())


def test_non_positive_energies_are_left_out():
    records = {"a": [{"status": "ok", "rows": {"oz": _row(0.0, 0.01)}}]}
    records["a"] += [{"status": "ok", "rows": {"oz": _row(0.02, 0.01)}}]
    assert study.score_study(records)["models"]["oz"]["overall"]["n"] == 1


def test_pixel_statistics_match_the_metrics_relmse():
    rng = np.random.default_rng(3)
    target = rng.uniform(0.0, 1.0, (12, 10, 3))
    image = 0.5 * target + rng.uniform(0.0, 0.2, target.shape)
    mask = np.zeros((12, 10), bool)
    mask[2:10, 1:9] = True
    stats = pixel_statistics(image, target, mask)
    assert stats["r_ceiling"] is None
    a, b, c = stats["relmse_terms"]
    relmse = compute_metrics(target, image, mask=mask)["relmse"]
    assert a - 2 * b + c == pytest.approx(relmse, rel=1e-12)
    assert pixel_statistics(2 * target, target, mask)["r"] == pytest.approx(1.0)
    assert pixel_statistics(np.ones_like(target), target, mask)["r"] is None
    # The ceiling: the noise holds a quarter of the target's variance, so r ≤ √(3/4).
    lum = target[mask] @ np.array([0.2126, 0.7152, 0.0722])
    stderr = np.full(target.shape, np.sqrt(np.var(lum) / 4))
    ceiling = pixel_statistics(image, target, mask, stderr)["r_ceiling"]
    assert ceiling == pytest.approx(np.sqrt(0.75))
    assert pixel_statistics(image, target, mask, 10 * stderr)["r_ceiling"] == 0.0


# -- the families --------------------------------------------------------------------------------
def test_the_families_cover_the_issue_and_every_point_is_a_valid_scene():
    files = study.family_files()
    assert len(files) >= 8
    sources, presets, gs, depths, lights = set(), set(), set(), [], []
    chromatic = False
    for path in files.values():
        spec = load_sweep(path)
        assert 2 <= len(spec.points()) <= 10
        assert len(spec.quick_version().points()) <= 8
        for point in spec.points():
            scene = point_scene(spec.base_scene, point.params)
            assert max(scene.volume.shape) <= 40
            assert scene.camera.width * scene.camera.height <= 48 * 48
            assert scene.reference.spp in (256, 1024) and scene.reference.passes == 8
            sources.add(scene.volume.source)
            presets.add(scene.transfer.preset)
            gs.add(scene.phase.asymmetry)
            lights.append(float(scene.light_direction @ scene.view_direction))
            # An albedo whose colour changes from one control point to another.
            albedo = np.array(scene.transfer.albedo)
            chromatic |= bool(np.ptp(albedo, axis=1).max() > 0.5 and np.ptp(albedo, axis=0).max())
        for axis in spec.axes:
            if axis.name.startswith("optical depth"):
                depths += [x for x in axis.numbers if x is not None]
    assert {"hollow", "layers", "spheres", "ct_head", "slab"} <= sources
    assert presets - {None}
    assert min(gs) == 0.0 and max(gs) >= 0.9
    assert chromatic
    assert min(depths) <= 0.5 and max(depths) >= 50
    # Head-on, from the side and from behind (cosine of the light's to the view's direction).
    assert max(lights) > 0.9 and min(lights) < -0.7 and any(abs(c) < 0.1 for c in lights)


def test_unknown_families_are_refused():
    assert list(study.select_families("depth, phase")) == ["depth", "phase"]
    with pytest.raises(study.InputError, match="unknown family 'nope'"):
        study.select_families("depth,nope")
    with pytest.raises(study.InputError, match="comma-separated"):
        study.select_families(",")


def test_study_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["study", "--families", "nope", "--out", str(out)]) == 2
    one_line_error(capsys, "unknown family 'nope'")
    assert not out.exists()
    for flag in ("--workers", "--threads"):
        assert main(["study", flag, "0", "--out", str(out)]) == 2
        one_line_error(capsys, f"{flag}: expected a positive integer")
    out.write_text("a file")
    assert main(["study", "--families", "depth", "--out", str(out)]) == 2
    one_line_error(capsys, "is not a folder")
    out.unlink()
    out.mkdir()
    (out / "study.json").mkdir()
    assert main(["study", "--families", "depth", "--out", str(out)]) == 2
    one_line_error(capsys, "study.json")
    assert sorted(p.name for p in out.iterdir()) == ["study.json"]


# -- the generators ------------------------------------------------------------------------------
def test_layers_alternate_dense_and_soft_along_y():
    v = layers((3, 8, 5))
    assert v.dtype == np.float32 and v.shape == (3, 8, 5)
    assert v[0, :, 0].tolist() == [1.0, 1.0, 0.5, 0.5, 1.0, 1.0, 0.5, 0.5]
    assert np.all(v == v[:1, :, :1])
    # A quarter of 6 voxels is 1.5: the boundary voxels mix the two layers.
    assert layers((1, 6, 1))[0, :, 0].tolist() == [1.0, 0.75, 0.5, 1.0, 0.75, 0.5]
    assert GENERATORS["layers"] is layers


def test_ct_head_maps_the_phantom_to_hounsfield_units():
    shape = (16, 16, 16)
    hu = ct_head(shape)
    intensity = shepp_logan_3d(shape) / 4095.0
    assert hu.dtype == np.float32 and hu.min() == -1000.0 and hu.max() <= 1000.0
    assert np.allclose(hu[intensity == 0], -1000.0)
    soft = np.isclose(intensity, 0.2, atol=1e-6)
    assert soft.any() and np.allclose(hu[soft], 40.0, atol=1e-2)
    assert np.all(np.diff(hu.ravel()[np.argsort(intensity.ravel(), kind="stable")]) >= -1e-3)
    assert GENERATORS["ct_head"] is ct_head


# -- end to end ----------------------------------------------------------------------------------
def test_quick_study_end_to_end_and_resumed(tmp_path, capsys):
    """Two families' quick versions (6 points, 32 spp × 4) into a fresh cache: every scored model
    in study.json with its per-family, overall and held-out scores, one figure each; a rerun
    runs nothing and writes the same numbers; a record without a model's row runs again."""
    out, cache = tmp_path / "study", tmp_path / "cache"
    args = ["study", "--quick", "--families", "light,depth", "--out", str(out)]
    args += ["--cache-dir", str(cache), "--no-progress", "--json"]
    assert main(args) == 0
    result = json.loads(capsys.readouterr().out)
    assert result == json.loads((out / "study.json").read_text())
    study.validate_study_json(result)
    assert result["run"] == {**result["run"], "points": 6, "ran": 6, "failed": 0}
    assert result["families"] == {"light": 2, "depth": 4}
    assert set(result["models"]) == set(study.scored_models())
    for name, m in result["models"].items():
        assert set(m["families"]) == {"light", "depth"}
        assert m["overall"]["n"] == 6 and m["heldout"]["overall"]["n"] == 6
        assert m["overall"]["pixel_r_median"] is not None
        assert 0 <= m["overall"]["pixel_r_ceiling_median"] <= 1
        assert (out / f"study-{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (out / f"study-{name}.svg").exists()
    for family in ("light", "depth"):
        assert (out / "families" / family / SPEC_FILE).exists()
    again = main([*args[:-1]])
    assert again == 0
    assert "0 to run" in capsys.readouterr().err
    rerun = json.loads((out / "study.json").read_text())
    assert rerun["run"]["ran"] == 0 and rerun["models"] == result["models"]
    # Drop the kniss row of one record: that point (and no other) is pending again.
    results = out / "families" / "light" / RESULTS_FILE
    lines = [json.loads(x) for x in results.read_text().splitlines()]
    del lines[0]["rows"]["kniss"]
    results.write_text("".join(json.dumps(x) + "\n" for x in lines))
    spec = load_sweep(Path(study.family_files()["light"])).quick_version()
    spec = dataclasses.replace(spec, rows=("kniss", "oz"))
    assert [p.id for p in pending_points(spec, results.parent)] == [lines[0]["id"]]
