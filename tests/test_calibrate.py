"""``ivrom calibrate``: the fit lowers held-out error, is deterministic, and its TOML reproduces it.

One small scene throughout: ``hollow`` at 24² pixels, references of 64 spp in 4 passes in a
temporary cache, two training and two test views, 40 evaluations per Powell run.
"""

from __future__ import annotations

import json

import pytest

from experiments.studies.calibrate import (
    PARAMETERS,
    POST_KEY,
    CalibrationSettings,
    View,
    calibrate,
    parse_views,
    score_views,
)
from ivrom import load_scene
from ivrom.cli import main
from ivrom.errors import InputError
from reference import ReferenceContext, ReferenceSettings

SET = ["camera.width=24", "camera.height=24"]
REF = ReferenceSettings(spp=64, passes=4, seed=0)
TRAIN, TEST = "beta:0,120", "60,240"
MAX_EVALS = 40


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def scene():
    return load_scene("hollow", SET)


@pytest.fixture(scope="module")
def settings(scene):
    a = scene.camera.alpha_deg
    return CalibrationSettings(
        train_views=parse_views(TRAIN, a),
        test_views=parse_views(TEST, a),
        max_evals=MAX_EVALS,
        reference=REF,
    )


@pytest.fixture(scope="module")
def result(scene, settings, cache_dir):
    context = ReferenceContext(cache_dir=cache_dir, progress=False)
    return calibrate(scene, settings, context=context, log=lambda _: None)


def test_views_parse_every_spelling():
    assert parse_views("beta:0,90", -90) == (View(-90, 0), View(-90, 90))
    assert parse_views(" 45 , 135 ", 10) == (View(10, 45), View(10, 135))
    assert parse_views("-90/0,-60/30,15", -90) == (View(-90, 0), View(-60, 30), View(-90, 15))
    for bad in ("", "beta:", "0,,90", "a", "1/2/3", "0,0", "nan", "-90/0,-90/0"):
        with pytest.raises(InputError):
            parse_views(bad, 0.0, where="--train-views")


def test_settings_refuse_shared_views_and_unknown_objectives():
    with pytest.raises(InputError, match="held out"):
        CalibrationSettings((View(0, 0), View(0, 90)), (View(0, 90),))
    with pytest.raises(InputError, match="objective"):
        CalibrationSettings((View(0, 0),), (View(0, 90),), objective="ssim")


def test_calibration_lowers_the_held_out_error(result):
    for split in (result.train, result.test):
        assert split.after.mean("relmse") < split.before.mean("relmse")
        # The reference's noise is far below the model's error at both ends.
        assert 0 < split.floor.mean("relmse") < split.after.mean("relmse")
    assert result.test.after.mean("relmse") < 0.8 * result.test.before.mean("relmse")
    for p in PARAMETERS:
        assert p.lower <= result.parameters[p.key] <= p.upper
    assert isinstance(result.parameters[POST_KEY], bool)
    # The Blinn–Phong baseline's own fit can only improve it on the views it was fitted to.
    assert result.train.blinn_after.mean("relmse") <= result.train.blinn_before.mean("relmse")
    # Two IVROM branches (indirect_post true and false) and Blinn–Phong, each capped.
    assert [b.model for b in result.branches] == ["ivrom", "ivrom", "blinn-phong"]
    assert all(b.evaluations <= 2 * MAX_EVALS for b in result.branches)


def test_cli_is_deterministic_and_its_toml_reproduces_the_error(
    result, scene, settings, cache_dir, tmp_path, capsys
):
    out = tmp_path / "calibrated.toml"
    argv = ["calibrate", "hollow", *(f"--set={s}" for s in SET), "--train-views", TRAIN]
    argv += ["--test-views", TEST, "--spp", "64", "--passes", "4", "--max-evals", str(MAX_EVALS)]
    argv += ["--cache-dir", str(cache_dir), "--out", str(out), "--json"]
    assert main(argv) == 0
    data = json.loads(capsys.readouterr().out)
    assert {"parameters", "train", "test", "seconds"} <= set(data)
    assert set(data["test"]) >= {"before", "after", "floor", "blinn_phong"}
    # Deterministic: a second run (the CLI's) gives the very same fit and scores.
    assert data["parameters"] == result.parameters
    assert data["test"]["after"] == result.test.after.to_json()
    assert data["train"]["before"] == result.train.before.to_json()

    text = out.read_text()
    assert text.startswith("# ivrom calibrate: hollow")
    assert "test views (alpha/beta, deg): 0/60, 0/240" in text
    loaded = load_scene(out)
    for key, value in result.parameters.items():
        table, name = key.split(".")
        assert getattr(getattr(loaded, table), name) == value
    assert (loaded.reference.spp, loaded.reference.passes) == (64, 4)
    context = ReferenceContext(cache_dir=cache_dir)
    again = score_views(loaded, settings.test_views, context=context, settings=REF)
    assert again.values == result.test.after.values
    before = score_views(scene, settings.test_views, context=context, settings=REF)
    assert before.values == result.test.before.values


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--train-views", "0,x"], "--train-views: 'x' is not an angle"),
        (["--train-views", "0,90", "--test-views", "90"], "both a training and a test view"),
        (["--passes", "2"], "passes"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(extra, message, tmp_path, cache_dir, capsys):
    out = tmp_path / "never.toml"
    argv = ["calibrate", "hollow", *(f"--set={s}" for s in SET), "--spp", "64"]
    argv += ["--cache-dir", str(cache_dir), "--out", str(out), *extra]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not out.exists()
