"""``ivrom regress``: stored metric baselines, tolerances from measured noise, and their checks."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from xml.etree import ElementTree

import pytest

from experiments.checks.regress import (
    TOLERANCES,
    baseline_for_comparison,
    check_metric,
    default_baselines_dir,
    load_case,
    read_baseline,
    scene_differences,
)
from ivrom.cli import main

# A tiny case: 20² pixels, 16·20·24 voxels, 3 seeds of a 256-spp reference, two rows. σ of the
# ivrom row's relMSE over seeds is ~2 % of its value here, so a 20 % edit is ~10σ away.
CASE_TOML = """
description = "tiny hollow for the tests"

[scene]
source = "hollow"
set = ["volume.shape=[16, 20, 24]", "camera.width=20", "camera.height=20"]

[compare]
spp = 256
passes = 4
seeds = [0, 1, 2]
rows = ["indirect", "ivrom"]
"""


def _regress(root: Path, cache: Path, *extra: str) -> list[str]:
    return ["regress", "--baselines", str(root), "--suite", "s", "--cache-dir", str(cache), *extra]


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def generated(tmp_path_factory, cache) -> Path:
    """A suite folder ``<root>/s`` with one case and its baseline, made by ``--update``."""
    root = tmp_path_factory.mktemp("baselines")
    (root / "s").mkdir()
    (root / "s" / "tiny.toml").write_text(CASE_TOML)
    assert main(_regress(root, cache, "--update")) == 0
    return root


@pytest.fixture
def suite(generated, tmp_path) -> Path:
    """A private copy of the generated suite's root, for tests that edit it."""
    root = tmp_path / "baselines"
    shutil.copytree(generated, root)
    return root


def _json_run(argv: list[str], capsys) -> tuple[int, dict]:
    rc = main([*argv, "--json"])
    return rc, json.loads(capsys.readouterr().out)


def test_unchanged_code_passes_and_reproduces_every_value(generated, cache, capsys):
    rc, report = _json_run(_regress(generated, cache), capsys)
    assert rc == 0 and report["passed"]
    (case,) = report["cases"]
    assert case["status"] == "pass" and not case["problems"] and not case["notes"]
    assert len(case["checks"]) == 2 * len(TOLERANCES)
    # Same seeds, same variant, deterministic IVROM: identical values, not merely close ones.
    assert all(c["new"] == c["baseline"] for c in case["checks"])
    assert not any(img["changed"] for img in case["images"])


def test_a_pass_prints_one_line_and_verbose_prints_every_metric(generated, cache, capsys):
    assert main(_regress(generated, cache)) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 1 and lines[0].endswith("passed (--verbose: all)"), lines
    assert main(_regress(generated, cache, "--verbose")) == 0
    lines = capsys.readouterr().out.splitlines()
    metric_lines = [line for line in lines if line.startswith("tiny ") and line.endswith(" ok")]
    assert len(metric_lines) == 2 * len(TOLERANCES)
    assert lines[-2:] == ["tiny: pass", lines[-1]] and lines[-1].endswith("passed")


def test_injected_change_fails_with_the_metric_named(generated, cache, capsys, tmp_path):
    junit = tmp_path / "regress.xml"
    argv = _regress(generated, cache, "--set", "ivrom.w_indirect=1.5", "--junit", str(junit))
    rc = main(argv)
    out = capsys.readouterr().out
    assert rc == 1
    failing = [line for line in out.splitlines() if "FAIL" in line and "relmse " in line]
    assert any(line.split()[1] == "indirect" for line in failing), out
    assert not any(line.endswith(" ok") for line in out.splitlines())  # failures only
    assert "ivrom.w_indirect" in out  # the scene's difference from the baseline is reported
    assert "IVROM images changed" in out
    suite = ElementTree.parse(junit).getroot()
    cases = suite.findall("testcase")
    failed = {c.get("name") for c in cases if c.find("failure") is not None}
    assert int(suite.get("tests")) == len(cases) == 2 * len(TOLERANCES)
    table_failures = [
        line for line in out.splitlines() if line.startswith("tiny ") and "FAIL" in line
    ]
    assert int(suite.get("failures")) == len(failed) == len(table_failures)
    assert "indirect.relmse" in failed and "ivrom.w_indirect" in suite.findtext("system-out")
    assert main([*argv, "--verbose"]) == 1
    assert "changed (reported, not a failure)" in capsys.readouterr().out


@pytest.mark.parametrize(("factor", "status"), [(0.8, "worse"), (1.25, "better")])
def test_edited_baseline_fails_in_either_direction(suite, cache, capsys, factor, status):
    """A baseline edited to a 20 % better relMSE makes the run a regression; edited to a worse
    one, the run is an improvement, which must be acknowledged with --update: both fail."""
    path = suite / "s" / "tiny.json"
    data = json.loads(path.read_text())
    data["rows"]["ivrom"]["metrics"]["relmse"]["value"] *= factor
    path.write_text(json.dumps(data))
    rc, report = _json_run(_regress(suite, cache), capsys)
    assert rc == 1 and not report["passed"]
    (case,) = report["cases"]
    bad = [(c["row"], c["metric"], c["status"]) for c in case["checks"] if c["status"] != "ok"]
    assert bad == [("ivrom", "relmse", status)]
    assert case["problems"][0].startswith(f"ivrom relmse: {status}")
    main(_regress(suite, cache))
    table = capsys.readouterr().out
    expected = "FAIL improved — run --update" if status == "better" else "FAIL worse"
    assert any("relmse " in line and expected in line for line in table.splitlines()), table


def test_update_then_regress_passes_and_update_prints_what_changed(suite, cache, capsys):
    path = suite / "s" / "tiny.json"
    data = json.loads(path.read_text())
    data["rows"]["ivrom"]["metrics"]["relmse"]["value"] *= 0.8
    path.write_text(json.dumps(data))
    assert main(_regress(suite, cache)) == 1
    capsys.readouterr()
    assert main(_regress(suite, cache, "--update")) == 0
    out = capsys.readouterr().out
    assert "tiny: updated" in out and "ivrom relmse:" in out
    assert main(_regress(suite, cache)) == 0


def test_a_missing_baseline_fails_with_the_case_named(suite, cache, capsys):
    (suite / "s" / "tiny.json").unlink()
    assert main(_regress(suite, cache)) == 1
    assert "no baseline tiny.json" in capsys.readouterr().out


def test_a_baseline_without_its_case_file_fails_with_the_case_named(suite, cache, capsys):
    (suite / "s" / "tiny.toml").unlink()
    rc, report = _json_run(_regress(suite, cache), capsys)
    assert rc == 1
    (case,) = report["cases"]
    assert case["case"] == "tiny" and case["status"] == "missing"
    assert "no case file tiny.toml" in case["problems"][0]


def test_an_unknown_case_asked_for_fails(generated, cache, capsys):
    assert main(_regress(generated, cache, "--case", "nope")) == 1
    assert "no case nope" in capsys.readouterr().out


def test_baselines_are_identical_when_regenerated(generated, tmp_path, capsys):
    """Regenerated from scratch (a cold cache: the references are rendered again) with the same
    seeds, a baseline equals the stored one except for its commit and date; --update on an
    unchanged suite rewrites nothing."""
    root = tmp_path / "b"
    (root / "s").mkdir(parents=True)
    shutil.copy(generated / "s" / "tiny.toml", root / "s")
    assert main(_regress(root, tmp_path / "cold", "--update")) == 0
    first = read_baseline(generated / "s" / "tiny.json")
    second = read_baseline(root / "s" / "tiny.json")
    assert baseline_for_comparison(first) == baseline_for_comparison(second)
    before = (root / "s" / "tiny.json").read_bytes()
    capsys.readouterr()
    assert main(_regress(root, tmp_path / "cold", "--update")) == 0
    assert "tiny: unchanged" in capsys.readouterr().out
    assert (root / "s" / "tiny.json").read_bytes() == before


def test_baseline_file_records_scene_settings_spread_and_provenance(generated):
    data = read_baseline(generated / "s" / "tiny.json")
    assert data["settings"] == {
        "spp": 256,
        "passes": 4,
        "seeds": [0, 1, 2],
        "rows": ["indirect", "ivrom"],
    }
    assert "[volume]" in data["scene"]["toml"]
    assert set(data["provenance"]) >= {"versions", "variant", "commit", "created"}
    m = data["rows"]["ivrom"]["metrics"]["relmse"]
    assert len(m["per_seed"]) == 3 and m["sigma"] > 0 and m["floor"] > 0
    assert len(data["rows"]["ivrom"]["image_sha256"]) == 64
    text = (generated / "s" / "tiny.json").read_text()
    assert text == json.dumps(data, indent=1, sort_keys=True, ensure_ascii=False) + "\n"


def test_tolerance_is_the_larger_of_k_sigma_and_rtol_and_direction_aware():
    entry = {"value": 0.1, "sigma": 0.002}
    assert check_metric("r", "relmse", entry, 0.1079).status == "ok"  # k = 4: limit 0.008
    assert check_metric("r", "relmse", entry, 0.1081).status == "worse"
    assert check_metric("r", "relmse", entry, 0.0919).status == "better"
    assert check_metric("r", "ssim", {"value": 0.9, "sigma": 0.001}, 0.89).status == "worse"
    assert check_metric("r", "ssim", {"value": 0.9, "sigma": 0.001}, 0.91).status == "better"
    ratio = {"value": 0.95, "sigma": 0.001}
    assert check_metric("r", "energy_ratio", ratio, 0.98).status == "better"
    assert check_metric("r", "energy_ratio", ratio, 1.06).status == "worse"
    c = check_metric("r", "delta_e2000_p95", {"value": 5.0, "sigma": 0.1}, 5.5)
    assert c.limit == pytest.approx(0.4) and c.status == "worse"
    exact = check_metric("r", "mae", {"value": 2.0, "sigma": 0.0}, 2.0 + 1e-7)
    assert exact.limit == pytest.approx(2e-6) and exact.status == "ok"  # rtol when σ = 0
    assert check_metric("r", "mae", {"value": 2.0, "sigma": 0.0}, 2.00001).failed
    assert check_metric("r", "relmse_corrected", {"value": None}, None).status == "ok"
    assert check_metric("r", "relmse_corrected", {"value": None}, 0.1).status == "missing"
    assert check_metric("r", "relmse", None, 0.1).status == "missing"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[scene\n", "malformed TOML"),
        (CASE_TOML + "bogus = 1\n", "unknown key 'bogus'"),
        (CASE_TOML.replace("seeds = [0, 1, 2]", "seeds = [0]"), "at least 2 seeds"),
        (CASE_TOML.replace('"indirect", ', '"nope", '), "unknown row 'nope'"),
        (CASE_TOML.replace('source = "hollow"', 'source = "nosuch"'), "unknown scene"),
    ],
)
def test_a_bad_case_file_is_one_line_and_status_2(tmp_path, cache, capsys, text, message):
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "bad.toml").write_text(text)
    assert main(_regress(tmp_path, cache)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err and "bad.toml" in err


def test_set_is_refused_with_update_and_a_missing_suite_is_an_error(generated, cache, capsys):
    assert main(_regress(generated, cache, "--update", "--set", "ivrom.w_indirect=2")) == 2
    assert "--set cannot be used with --update" in capsys.readouterr().err
    assert main(["regress", "--baselines", str(generated), "--suite", "nope"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_an_inline_scene_case_loads(tmp_path):
    path = tmp_path / "inline.toml"
    path.write_text(
        """
[scene]
set = ["camera.width=8"]
[scene.inline.volume]
source = "slab"
shape = [8, 8, 8]
[scene.inline.camera]
width = 16
height = 8
[compare]
spp = 64
passes = 4
seeds = [3, 1]
"""
    )
    case = load_case(path)
    assert case.name == "inline" and case.scene.volume.shape == (8, 8, 8)
    assert (case.scene.camera.width, case.scene.camera.height) == (8, 8)
    assert case.settings.seeds == (3, 1) and len(case.settings.rows) == 6


def test_the_default_suite_is_small_and_its_baselines_match_its_case_files():
    """Every default case has a baseline measured from exactly its scene and settings (so
    `ivrom regress` on main compares like with like), and stays small enough for `make test`."""
    folder = default_baselines_dir() / "default"
    cases = sorted(folder.glob("*.toml"))
    assert len(cases) >= 2
    assert sorted(p.stem for p in folder.glob("*.json")) == [p.stem for p in cases]
    for path in cases:
        case = load_case(path)
        baseline = read_baseline(path.with_suffix(".json"))
        assert baseline["settings"] == case.settings.to_json(), path.name
        assert 3 <= len(case.settings.seeds) <= 4
        assert scene_differences(case, baseline) == [], path.name
        assert sorted(baseline["rows"]) == sorted(case.settings.rows)
        cam = case.scene.camera
        assert cam.width * cam.height <= 48 * 48
        z, y, x = case.scene.volume.shape
        assert z * y * x <= 32**3
