"""``ivrom converge``: Richardson extrapolation, the study's JSON, its command line, the physics."""

from __future__ import annotations

import json
import math

import jsonschema
import matplotlib.image
import numpy as np
import pytest

from experiments.comparison.compare import ROWS
from experiments.convergence.continuum import MIN_ORDER as MIN_IMAGE_ORDER
from experiments.convergence.converge import (
    QUANTITIES,
    check_levels,
    converge,
    converge_schema,
    parse_levels,
    richardson,
    row_figure,
)
from experiments.figures import figure_problems
from ivrom import load_scene
from ivrom.cli import main
from ivrom.errors import InputError
from reference import ReferenceSettings

# A small hollow shell (24 × 28 × 32 voxels, 24² pixels): levels 1 and 2 render in well under
# a second, the reference in about two.
HOLLOW = ["camera.width=24", "camera.height=24", "volume.shape=[24,28,32]"]
# At 1024 spp the shadow row's noise-corrected relMSE reads 0.020–0.023 at level 1 and
# −0.0004–0.0015 at level 2 over reference seeds 0–3; at 256 spp on a coarser shell the seeds'
# spread (±0.01) swallowed the drop.
SPP, PASSES = 1024, 4


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def hollow_study(cache_dir):
    scene = load_scene("hollow", HOLLOW)
    return converge(
        scene,
        levels=(1, 2),
        rows=["shadow", "direct"],
        settings=ReferenceSettings(spp=SPP, passes=PASSES, seed=0),
        cache_dir=cache_dir,
        progress=False,
    )


# --------------------------------------------------------------------------------------------
# Richardson
@pytest.mark.parametrize("p", [1.0, 2.0])
@pytest.mark.parametrize("levels", [(1, 2, 4), (1, 3, 9), (1, 2, 4, 8)])
def test_richardson_recovers_order_and_limit(p, levels):
    e_inf, c = 0.0123, 0.7
    values = [e_inf + c * m**-p for m in levels]
    ex = richardson(values, levels[1] / levels[0])
    assert ex.order == pytest.approx(p, abs=1e-9)
    assert ex.continuum == pytest.approx(e_inf, abs=1e-9)
    assert ex.converged is True and ex.order_assumed is False


def test_richardson_passes_a_perturbation_on_with_its_predicted_gain():
    """One level moved off ``e_m = e∞ + C·m^(−p)``: the limit must move as the algebra says, so
    a wrong formula (or one that hid the perturbation) cannot pass.

    With the differences ``d₁ = e_a − e_b``, ``d₂ = e_b − e_c`` and ``D = d₁ − d₂`` the limit is
    ``e∞ = e_c − d₂²/D``; moving ``e_c`` by δ changes it by ``∂e∞/∂e_c · δ`` with
    ``∂e∞/∂e_c = (1 + d₂/D)² = (q/(q − 1))²``, ``q = d₁/d₂`` (16/9 for p = 2 at ratio 2).
    """
    e_inf, c, p = 0.05, 0.4, 2.0
    exact = [e_inf + c * m**-p for m in (1, 2, 4)]
    q = 2.0**p
    gain = (q / (q - 1)) ** 2
    # δ small enough that the second-order term (δ/d₂ ≈ 1e-5 relative) stays below the bound,
    # large enough that rounding (1e-16 / δ ≈ 3e-10 relative) does too.
    delta = 1e-6 * c
    moved = richardson([*exact[:2], exact[2] + delta], 2.0)
    assert (moved.continuum - e_inf) / delta == pytest.approx(gain, rel=1e-4)
    assert moved.order == pytest.approx(p + (delta / (c * 0.1875)) / math.log(2), rel=1e-4)
    # A perturbation larger than the last difference reverses it: no order, the finest value
    # (still shrinking: |d₂| < |d₁|, so converged).
    flipped = exact[2] + 2 * c * 0.1875
    reversed_ = richardson([*exact[:2], flipped], 2.0)
    assert reversed_.order is None and reversed_.continuum == flipped and reversed_.converged
    # One that makes the differences shrink slower than MIN_ORDER: not asymptotic, not converged.
    slow = richardson([*exact[:2], exact[1] - 0.99 * (exact[0] - exact[1])], 2.0)
    assert (
        slow.order is None
        and slow.converged is False
        and slow.continuum == pytest.approx(exact[1] - 0.99 * (exact[0] - exact[1]))
    )


def test_richardson_from_above_and_below_one():
    """Energy ratios approach 1 from either side; a negative C is the same algebra."""
    for c in (0.3, -0.3):
        ex = richardson([1 + c, 1 + c / 4, 1 + c / 16], 2.0)
        assert ex.order == pytest.approx(2.0, abs=1e-9)
        assert ex.continuum == pytest.approx(1.0, abs=1e-9)


def test_richardson_two_levels_assumes_first_order():
    ex = richardson([1.0, 0.6], 2.0)
    assert ex.order == 1.0 and ex.order_assumed is True and ex.converged is None
    assert ex.continuum == pytest.approx(0.2, abs=1e-12)
    # Exact for a first-order sequence, at any ratio.
    ex = richardson([0.5 + 0.9, 0.5 + 0.9 / 3], 3.0)
    assert ex.continuum == pytest.approx(0.5, abs=1e-12)


def test_richardson_without_an_order():
    # Non-monotone, shrinking: no order, the finest value, converged.
    ex = richardson([1.0, 0.5, 0.7], 2.0)
    assert ex.order is None and ex.continuum == 0.7 and ex.converged is True
    # Non-monotone, growing.
    ex = richardson([1.0, 0.9, 1.5], 2.0)
    assert ex.order is None and ex.continuum == 1.5 and ex.converged is False
    # Same sign but growing: extrapolating would move away from the limit.
    ex = richardson([1.0, 0.9, 0.6], 2.0)
    assert ex.order is None and ex.continuum == 0.6 and ex.converged is False
    # Flat to rounding, with three levels and with two.
    for values in ([0.3, 0.3, 0.3], [0.31, 0.3, 0.3 + 1e-9], [0.3, 0.3]):
        ex = richardson(values, 2.0)
        assert ex.order is None and ex.continuum == values[-1] and ex.converged is True
        assert ex.order_assumed is False
    # A first difference of zero and a last one that is not: no order, not converging.
    ex = richardson([0.3, 0.3, 0.2], 2.0)
    assert ex.order is None and ex.converged is False
    # A missing value gives nothing.
    ex = richardson([0.3, None, 0.2], 2.0)
    assert ex.order is None and ex.continuum is None


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("1,0", "1..9"),
        ("2,1", "strictly increasing"),
        ("1,1", "strictly increasing"),
        ("a", "'a'"),
        ("1,,2", "''"),
        ("1", "at least two"),
        ("1,2,5", "constant ratio"),
        ("1,16", "1..9"),
        ("1,3,9,27", "1..9"),
    ],
)
def test_bad_levels_name_the_problem(text, message):
    with pytest.raises(InputError, match=message) as info:
        parse_levels(text)
    assert "\n" not in str(info.value) and str(info.value).startswith("--levels")


def test_good_levels():
    assert parse_levels("1,2,4") == (1, 2, 4)
    assert parse_levels(" 1, 3 ") == (1, 3)
    assert parse_levels("2,4,8") == (2, 4, 8)
    assert parse_levels("1,3,9") == (1, 3, 9)  # an odd ratio: level 1 on the odd branch
    assert check_levels([2, 3]) == (2, 3)
    assert check_levels((4, 6)) == (4, 6)
    with pytest.raises(InputError, match="integers"):
        check_levels([1.0, 2.0])


# --------------------------------------------------------------------------------------------
# The study
def test_refining_reduces_the_shadow_rows_error(hollow_study):
    """The shadow row is the exact part of IVROM's model (single scattering without the
    specular term): what is left of its error is discretization, which refining removes."""
    shadow = hollow_study.row("shadow").levels
    assert shadow[1].relmse_corrected < 0.5 * shadow[0].relmse_corrected
    # Both levels scored the same pixels of the same reference.
    first, second = hollow_study.comparisons
    assert (first.mask == second.mask).all()
    assert first.reference_key == second.reference_key == hollow_study.reference["key"]


ROW_KEYS = {
    "levels",
    "order",
    "orders",
    "order_assumed",
    "alignment",
    "order_spread",
    "converged",
    "differences",
    "clipped",
    "model",
    "model_resolved",
    "continuum",
    "discretization",
    "relmse_floor",
}
LEVEL_KEYS = {
    "refine",
    "relmse",
    "relmse_corrected",
    "energy_ratio",
    "seconds",
    "discretization",
    "cross",
    "share",
}

#: The split's identity is algebra on float64 sums of float32 images: its terms agree to
#: rounding of sums of about 10³ terms of order 1.
SPLIT_ATOL = 1e-9


def test_json_has_exactly_the_documented_shape(hollow_study):
    data = hollow_study.to_json()
    jsonschema.validate(data, converge_schema())
    assert set(data) == {"rows", "reference", "scene", "scene_hash", "levels"}
    assert data["scene"] == "hollow" and data["levels"] == [1, 2]
    assert data["scene_hash"] == hollow_study.scene.content_hash()
    assert set(data["reference"]) == {"spp", "passes", "variant", "key", "cached"}
    assert data["reference"]["spp"] == SPP and data["reference"]["passes"] == PASSES
    assert list(data["rows"]) == ["shadow", "direct"]
    for row in data["rows"].values():
        assert set(row) == ROW_KEYS
        assert [lv["refine"] for lv in row["levels"]] == [1, 2]
        for lv in row["levels"]:
            assert set(lv) == LEVEL_KEYS
            assert lv["seconds"] > 0
        for key in ("continuum", "discretization"):
            assert set(row[key]) == set(QUANTITIES)
            assert row[key]["relmse_corrected"] >= 0
        # Two levels: first order assumed.
        assert row["order"] == 1.0 and row["order_assumed"] is True
        assert row["converged"] is None and row["order_spread"] is None
        assert row["relmse_floor"] > 0
        # The split adds up: level = model + discretization + cross, energies multiply.
        first = row["levels"][0]
        model = row["model"]["relmse"]
        assert first["relmse"] == pytest.approx(
            model + first["discretization"]["relmse"] + first["cross"], abs=SPLIT_ATOL
        )
        assert first["energy_ratio"] == pytest.approx(
            row["model"]["energy_ratio"] * row["discretization"]["energy_ratio"], rel=1e-9
        )
    json.dumps(data, allow_nan=False)


def test_continuum_is_the_two_level_extrapolation_of_the_images(hollow_study):
    # Order 1 assumed from two levels: I∞ = 2 I₂ − I₁ (clipped at zero), per pixel.
    row = hollow_study.row("shadow")
    i1, i2 = (c.row("shadow").image.astype(np.float64) for c in hollow_study.comparisons)
    expected = np.maximum(2 * i2 - i1, 0.0)
    assert np.allclose(row.extrapolation.continuum, expected, rtol=1e-6, atol=1e-9)


def test_plot_is_fit_to_print(hollow_study):
    assert figure_problems(row_figure(hollow_study, "shadow")) == []


def test_three_levels_on_a_tiny_slab(cache_dir):
    scene = load_scene("slab", ["camera.width=16", "camera.height=16", "volume.shape=[16,16,16]"])
    study = converge(
        scene,
        levels=(1, 2, 4),
        rows=["shadow"],
        settings=ReferenceSettings(spp=64, passes=4, seed=0),
        cache_dir=cache_dir,
        progress=False,
    )
    row = study.row("shadow")
    ex = row.extrapolation
    assert [lv.refine for lv in row.levels] == [1, 2, 4]
    assert ex.order_assumed is False and len(ex.differences) == 2
    if ex.order is not None:
        # Fitted orders lie in the asymptotic range's bounds (tests/test_image_extrapolation.py
        # checks the fit on sequences whose limit is known).
        assert ex.order >= MIN_IMAGE_ORDER and ex.converged is True
    for lv in row.levels:
        s = lv.split
        assert s.discretization >= 0 and s.model >= 0
        assert s.total == pytest.approx(s.model + s.discretization + s.cross, abs=SPLIT_ATOL)
    jsonschema.validate(study.to_json(), converge_schema())


def test_without_the_cache_the_reference_is_rendered_once_and_not_stored(tmp_path, capsys):
    scene = load_scene("slab", ["camera.width=16", "camera.height=16", "volume.shape=[16,16,16]"])
    study = converge(
        scene,
        levels=(1, 2),
        rows=["absorption"],
        settings=ReferenceSettings(spp=16, passes=4, seed=3),
        cache_dir=tmp_path,
        use_cache=False,
        progress=True,
    )
    notes = [ln for ln in capsys.readouterr().err.splitlines() if "ivrom converge" in ln]
    assert [n.split()[2:4] for n in notes] == [["level", "1:"], ["level", "2:"]]
    assert study.reference["cached"] is False
    first, second = study.comparisons
    assert second.reference is not first.reference
    assert (second.reference.mean["multiple"] == first.reference.mean["multiple"]).all()
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------
# Command line
def _argv(out, *extra):
    sets = [a for kv in HOLLOW for a in ("--set", kv)]
    return [
        "converge",
        "hollow",
        *sets,
        "--spp",
        str(SPP),
        "--passes",
        str(PASSES),
        "--out",
        str(out),
        *extra,
    ]


def test_cli_json_and_files(tmp_path, cache_dir, capsys):
    out = tmp_path / "cv"
    assert main(_argv(out, "--levels", "1,2", "--cache-dir", str(cache_dir), "--json")) == 0
    printed = json.loads(capsys.readouterr().out)
    data = json.loads((out / "converge.json").read_text())
    assert printed == data
    jsonschema.validate(data, converge_schema())
    assert list(data["rows"]) == [r.name for r in ROWS]
    expected = {"converge.json"}
    expected |= {f"converge-{r.name}.{ext}" for r in ROWS for ext in ("png", "svg")}
    expected |= {f"continuum-{r.name}.exr" for r in ROWS}
    assert {p.name for p in out.iterdir()} == expected
    # 7.5 × 3.2 in at figures.DPI = 200.
    assert matplotlib.image.imread(out / "converge-shadow.png").shape[:2] == (640, 1500)
    assert "<svg" in (out / "converge-shadow.svg").read_text()


def test_cli_table(tmp_path, cache_dir, capsys):
    out = tmp_path / "cv"
    argv = _argv(out, "--levels", "1,2", "--rows", "shadow", "--cache-dir", str(cache_dir))
    assert main(argv) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split()[:7] == ["row", "m=1", "m=2", "order", "cos", "pixels", "model"]
    assert table[1].split()[0] == "shadow"
    assert any("order assumed" in line for line in table[2:])


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--levels", "1,0"], "--levels"),
        (["--levels", "2,1"], "strictly increasing"),
        (["--levels", "a"], "'a'"),
        (["--levels", "1,2,5"], "constant ratio"),
        (["--rows", "shadow,glow"], "unknown row 'glow'"),
        # 2100 pixels × level 8 exceeds the scene's 16384 pixels per axis.
        (["--levels", "1,8", "--set", "camera.width=2100"], "refine"),
    ],
)
def test_cli_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, extra, message):
    out = tmp_path / "cv"
    # A cache folder of its own: a check that failed to fail must not fill the user's cache.
    assert main(_argv(out, *extra, "--cache-dir", str(tmp_path / "cache"))) == 2
    captured = capsys.readouterr()
    assert message in captured.err and captured.err.count("\n") == 1
    assert captured.out == ""
    assert not out.exists()


def test_richardson_does_not_trust_orders_below_the_minimum():
    # The phantom's shadow energy ratio at levels 1, 2, 4: differences 0.0047, 0.0044 would give
    # p = 0.1 and an extrapolation to 1.04, far beyond the data.
    ex = richardson([0.9895, 0.9942, 0.9986], 2.0)
    assert ex.order is None and ex.continuum == 0.9986 and ex.converged is False
