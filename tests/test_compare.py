"""The comparator: the decomposition, metrics.json and its schema, the report, bad input."""

from __future__ import annotations

import contextlib
import html
import io
import json
import re

import jsonschema
import numpy as np
import pytest

from experiments.comparison.compare import ALL_ROW_NAMES, EXTRA_ROWS, ROWS, compare
from experiments.comparison.metrics import MASK_CHANNEL
from experiments.comparison.metrics_schema import metrics_schema
from ivrom import load_scene
from ivrom.cli import main
from ivrom.exr import write_exr
from reference import ReferenceContext, ReferenceSettings


# relMSE over n values of a perfect image is a mean of n squared Gaussian errors: its relative
# standard deviation is sqrt(2 / n); the floor is estimated the same way from the reference's
# estimated stderr, so their difference has about sqrt(2) times that. Four standard deviations.
def _floor_tolerance(n_values: int) -> float:
    return 4.0 * np.sqrt(2.0) * np.sqrt(2.0 / n_values)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


def _slab(width: int = 32) -> tuple:
    scene = load_scene("slab", [f"camera.width={width}", f"camera.height={width}"])
    interior = np.zeros((width, width), dtype=bool)
    q = width // 3
    interior[q : width - q, q : width - q] = True
    return scene, interior


def test_shadow_row_of_the_slab_is_within_its_noise_floor(cache_dir):
    scene, interior = _slab()
    settings = ReferenceSettings(spp=1024, passes=4)
    c = compare(
        scene,
        rows=["shadow"],
        settings=settings,
        context=ReferenceContext(cache_dir),
        mask=interior,
    )
    m = c.row("shadow").metrics
    n = 3 * int(interior.sum())
    assert abs(m["relmse"] / m["relmse_floor"] - 1) < _floor_tolerance(n)
    assert abs(m["energy_ratio"] - 1) < 0.01


def test_a_known_bias_is_seen_above_the_floor(cache_dir):
    """The paper's eq. (16) over-counts the slab by 2 / (1 + e^{−0.1}) ≈ 5 %: bias² ≈ 0.0025 in
    relMSE, far above the floor at 1024 spp, and the noise-corrected value recovers it."""
    scene, interior = _slab()
    paper = scene.with_overrides(["ivrom.shadow='paper'"])
    settings = ReferenceSettings(spp=1024, passes=4)
    c = compare(
        paper,
        rows=["shadow"],
        settings=settings,
        context=ReferenceContext(cache_dir),
        mask=interior,
    )
    m = c.row("shadow").metrics
    bias = 2 / (1 + np.exp(-0.1)) - 1
    assert m["relmse"] > m["relmse_floor"] * (1 + _floor_tolerance(3 * int(interior.sum())))
    # relMSE's ε = 0.01 of the normalized reference² is negligible against r² ≈ 1 here.
    np.testing.assert_allclose(m["relmse_corrected"], bias**2, rtol=0.25)


TINY = ["volume.shape=[16,16,16]", "camera.width=24", "camera.height=24"]


@pytest.fixture(scope="module")
def compared(tmp_path_factory, cache_dir):
    """``ivrom compare`` of a tiny hollow shell, once for the module: (folder, printed JSON)."""
    out = tmp_path_factory.mktemp("cmp") / "out"
    argv = ["compare", "hollow", *[a for item in TINY for a in ("--set", item)]]
    argv += ["--spp", "64", "--passes", "4", "--out", str(out), "--cache-dir", str(cache_dir)]
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        assert main([*argv, "--json"]) == 0
    _STDERR[out] = stderr.getvalue()
    return out, json.loads(stdout.getvalue())


#: What each ``compared`` run printed on stderr, by its folder.
_STDERR: dict = {}


def test_compare_writes_every_file_and_valid_json(compared):
    out, printed = compared
    # The last line names the report by its absolute file:// address.
    uri = (out / "report.html").resolve().as_uri()
    assert _STDERR[out].splitlines()[-1] == f"report: {uri}  (open it in a browser)"
    data = json.loads((out / "metrics.json").read_text())
    assert printed == data
    jsonschema.validate(data, metrics_schema())
    assert [r["name"] for r in data["rows"]] == [r.name for r in ROWS]
    for r in data["rows"]:
        assert r["metrics"]["relmse_floor"] is not None
        assert r["metrics"]["energy_ratio_stderr"] > 0
        assert r["floors"]["flip_hdr_floor"] is not None
    expected = {"metrics.json", "report.html", "report.md", "panels.png", "panels.svg"}
    expected |= {"reference.exr"} | {f"ivrom_{r.name}.exr" for r in ROWS}
    expected |= {f"panel_{r.name}.{ext}" for r in ROWS for ext in ("png", "svg")}
    expected |= {f"error_{r.name}.exr" for r in ROWS}
    assert {p.name for p in out.iterdir()} == expected
    page = (out / "report.html").read_text()
    assert "data:image/png;base64," in page and "shadow" in page and "<table>" in page


@pytest.mark.parametrize("row", [r.name for r in EXTRA_ROWS])
def test_every_opt_in_row_survives_compare_and_writes_its_report(row, compared, cache_dir):
    """``--rows ROW`` for each row outside the default set: rendered, scored, validated by the
    schema and written (the same tiny scene and reference as ``compared``, from the cache)."""
    out = compared[0].parent / f"out-{row}"
    argv = ["compare", "hollow", *[a for item in TINY for a in ("--set", item)], "--rows", row]
    argv += ["--spp", "64", "--passes", "4", "--out", str(out), "--cache-dir", str(cache_dir)]
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        assert main([*argv, "--json"]) == 0
    data = json.loads((out / "metrics.json").read_text())
    assert json.loads(stdout.getvalue()) == data
    jsonschema.validate(data, metrics_schema())
    spec = next(r for r in EXTRA_ROWS if r.name == row)
    [got] = data["rows"]
    assert (got["name"], got["ivrom_model"]) == (row, spec.ivrom_model)
    assert got["reference_estimator"] == spec.reference_estimator
    assert got["ivrom_seconds"] >= 0 and got["metrics"]["relmse_floor"] is not None
    expected = {"metrics.json", "report.html", "report.md", "panels.png", "panels.svg"}
    expected |= {"reference.exr", f"ivrom_{row}.exr", f"error_{row}.exr"}
    expected |= {f"panel_{row}.{ext}" for ext in ("png", "svg")}
    assert {p.name for p in out.iterdir()} == expected
    assert row in (out / "report.html").read_text()


def test_the_schema_names_every_row_and_model():
    """metrics.json's schema accepts every row ``compare`` offers and every model."""
    from ivrom.render import MODELS

    row = metrics_schema()["properties"]["rows"]["items"]["properties"]
    assert set(row["name"]["enum"]) == set(ALL_ROW_NAMES)
    assert set(row["ivrom_model"]["enum"]) == set(MODELS)


def test_compare_help_describes_it_and_lists_the_rows(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["compare", "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert "noise floor" in out
    for r in ROWS:
        assert re.search(rf"^  {re.escape(r.name)} +IVROM {r.ivrom_model}\b", out, re.M), r.name


def test_schema_rejects_a_malformed_metrics_file():
    bad = {"scene": "x", "scene_hash": "nothex", "versions": {}, "reference": {}, "rows": []}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, metrics_schema())


def test_second_compare_takes_the_reference_from_the_cache(cache_dir):
    scene, _ = _slab(16)
    settings = ReferenceSettings(spp=16, passes=4)
    first = compare(
        scene, rows=["absorption"], settings=settings, context=ReferenceContext(cache_dir)
    )
    again = compare(
        scene.with_overrides(["ivrom.w_indirect=0.5", "transfer.sigma_i_ratio=0.8"]),
        rows=["absorption"],
        settings=settings,
        context=ReferenceContext(cache_dir),
    )
    assert again.reference.cached and again.reference_key == first.reference_key


def test_unknown_row_is_a_clear_error(capsys):
    assert main(["compare", "slab", "--rows", "shadow,glow"]) == 2
    err = capsys.readouterr().err
    assert "unknown row 'glow'" in err and err.count("\n") == 1


def _rgb(path, image, extra=None):
    channels = {c: image[..., i] for i, c in enumerate("RGB")}
    channels.update(extra or {})
    write_exr(path, channels)


def test_metrics_command_on_two_exr_files(tmp_path, capsys):
    rng = np.random.default_rng(3)
    ref = rng.uniform(0.1, 1.0, (12, 10, 3)).astype(np.float32)
    stderr = np.full_like(ref, 0.01)
    _rgb(
        tmp_path / "ref.exr",
        ref,
        {f"multiple_stderr.{c}": stderr[..., i] for i, c in enumerate("RGB")},
    )
    _rgb(tmp_path / "same.exr", ref)
    assert main(["metrics", str(tmp_path / "ref.exr"), str(tmp_path / "same.exr"), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["metrics"]["relmse"] == 0.0 and result["metrics"]["ssim"] == pytest.approx(1.0)
    assert result["floors"]["relmse_floor"] > 0


def test_metrics_command_bad_inputs(tmp_path, capsys):
    ref = np.ones((8, 8, 3), dtype=np.float32)
    _rgb(tmp_path / "ref.exr", ref)
    _rgb(tmp_path / "small.exr", ref[:4])
    nan = ref.copy()
    nan[2, 2, 1] = np.nan
    _rgb(tmp_path / "nan.exr", nan)
    write_exr(tmp_path / "gray.exr", {"Y": ref[..., 0]})
    (tmp_path / "junk.exr").write_bytes(b"not an exr")
    cases = [
        (["small.exr"], "differ in shape"),
        (["nan.exr"], "NaN"),
        (["gray.exr"], "missing channel R"),
        (["junk.exr"], "unreadable"),
        (["absent.exr"], "no such file"),
    ]
    for (test,), message in cases:
        rc = main(["metrics", str(tmp_path / "ref.exr"), str(tmp_path / test)])
        err = capsys.readouterr().err
        assert rc == 2, test
        assert message in err, (test, err)
        assert err.count("\n") == 1
    # No stderr channels: metrics still computed, floors reported as unknown.
    assert main(["metrics", str(tmp_path / "ref.exr"), str(tmp_path / "ref.exr")]) == 0
    captured = capsys.readouterr()
    assert "unknown" in captured.out and "relmse" in captured.out


def test_compare_refine_renders_ivrom_at_that_level(tmp_path, cache_dir, capsys):
    out = tmp_path / "out"
    args = ["compare", "slab", "--set", "camera.width=16", "--set", "camera.height=16"]
    args += ["--rows", "shadow", "--spp", "16", "--passes", "4", "--cache-dir", str(cache_dir)]
    assert main([*args, "--refine", "2", "--out", str(out), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["rows"][0]["name"] == "shadow"
    assert main([*args, "--refine", "10", "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert "ivrom.refine must be an integer in 1..9" in err and err.count("\n") == 1
    assert not (tmp_path / "bad").exists()


# -- one metrics path: `ivrom metrics` on compare's files gives compare's numbers ------------
# IVROM renders float32, the reference is float32, and the EXRs store float32 losslessly, so
# `ivrom metrics` reads bit-identical arrays and the same mask: the values agree to float64
# rounding of the same sums. 1e-9 relative allows for nothing more than summation order.
SAME_FILES_RTOL = 1e-9


def _metrics_cli(capsys, *argv) -> dict:
    assert main(["metrics", *map(str, argv), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def _assert_same(got: dict, want: dict) -> None:
    assert set(got) == set(want)
    for key, value in want.items():
        if value is None:
            assert got[key] is None, key
        else:
            assert got[key] == pytest.approx(value, rel=SAME_FILES_RTOL, abs=1e-15), key


def test_metrics_command_gives_compares_numbers_on_compares_files(compared, capsys):
    out, data = compared
    for row in data["rows"]:
        estimator = row["reference_estimator"]
        result = _metrics_cli(
            capsys,
            out / "reference.exr",
            out / f"ivrom_{row['name']}.exr",
            "--estimator",
            estimator,
        )
        assert result["mask_pixels"] == data["mask_pixels"], row["name"]
        _assert_same(result["metrics"], row["metrics"])
        _assert_same(result["floors"], row["floors"])


def _without_mask(src, dst):
    from ivrom.exr import read_exr

    channels, header = read_exr(src)
    channels.pop(MASK_CHANNEL)
    write_exr(dst, channels, {k: v for k, v in header.items() if k in ("ivrom", "reference")})


def test_metrics_auto_mask_without_a_mask_channel_is_compares_here(compared, capsys, tmp_path):
    """Without the mask channel, auto scores where the reference's R,G,B or the test is
    non-zero; on the shell (every IVROM model is non-zero where its absorption image is) that is
    compare's mask, and so are the values."""
    out, data = compared
    row = next(r for r in data["rows"] if r["name"] == "ivrom")
    _without_mask(out / "reference.exr", tmp_path / "ref.exr")
    _without_mask(out / "ivrom_ivrom.exr", tmp_path / "test.exr")
    result = _metrics_cli(capsys, tmp_path / "ref.exr", tmp_path / "test.exr")
    assert result["mask"].startswith("auto: where")
    assert result["mask_pixels"] == data["mask_pixels"]
    _assert_same(result["metrics"], row["metrics"])


def test_metrics_mask_none_and_file(compared, capsys, tmp_path):
    from experiments.comparison.metrics import compute_metrics
    from ivrom.exr import read_exr, read_rgb

    out, data = compared
    ref_ch, _ = read_exr(out / "reference.exr")
    test_ch, _ = read_exr(out / "ivrom_ivrom.exr")
    reference, test = read_rgb(ref_ch), read_rgb(test_ch)
    stderr = read_rgb(ref_ch, "multiple_stderr.")
    every = _metrics_cli(capsys, out / "reference.exr", out / "ivrom_ivrom.exr", "--mask", "none")
    assert every["mask_pixels"] == 24 * 24 > data["mask_pixels"]
    _assert_same(
        every["metrics"], compute_metrics(reference, test, reference_stderr=stderr, mask=None)
    )
    # The black background dilutes relMSE's mean: every pixel reads lower than compare's.
    ivrom_row = next(r for r in data["rows"] if r["name"] == "ivrom")
    assert every["metrics"]["relmse"] < ivrom_row["metrics"]["relmse"]
    # A mask file: its one channel, non-zero = scored.
    centre = np.zeros((24, 24), np.float32)
    centre[8:16, 8:16] = 1
    write_exr(tmp_path / "m.exr", {"Y": centre})
    boxed = _metrics_cli(
        capsys, out / "reference.exr", out / "ivrom_ivrom.exr", "--mask", tmp_path / "m.exr"
    )
    assert boxed["mask_pixels"] == 64
    want = compute_metrics(reference, test, reference_stderr=stderr, mask=centre > 0)
    _assert_same(boxed["metrics"], want)
    # A mask of the wrong size is one line on stderr, status 2.
    write_exr(tmp_path / "small.exr", {"Y": centre[:4]})
    assert (
        main(
            [
                "metrics",
                str(out / "reference.exr"),
                str(out / "ivrom_ivrom.exr"),
                "--mask",
                str(tmp_path / "small.exr"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "mask" in err and err.count("\n") == 1


# -- the report ------------------------------------------------------------------------------
def test_report_leads_with_the_verdict_of_its_numbers(compared):
    from experiments.comparison.verdict import headline, verdicts

    out, data = compared
    page = (out / "report.html").read_text()
    md = (out / "report.md").read_text()
    lines = headline(verdicts(data["rows"]))
    assert len(lines) == 3  # single, multiple − single, multiple
    for line in lines:
        assert html.escape(line) in page and line in md
    # The answer comes before the table, the table before the panels.
    assert page.index("The answer") < page.index("<table>") < page.index("data:image/png")
    # Grouped by estimator, the best row of each group marked.
    for title in ("single scattering", "multiple − single scattering", "multiple scattering"):
        assert f"against {title}" in page
    assert page.count('<tr class="best">') == 2  # single and multiple have several rows
    assert "relMSE ÷ floor" in page and "SSIM ↑ (ceiling)" in page and "(≤ " in page
    # Every EXR is linked.
    for path in out.glob("*.exr"):
        assert f'<a href="{path.name}">' in page, path.name


def test_report_error_exrs_hold_the_maps(compared):
    from ivrom.exr import read_exr, read_rgb

    out, data = compared
    ref_ch, _ = read_exr(out / "reference.exr")
    for row in data["rows"]:
        estimator = row["reference_estimator"]
        reference = read_rgb(ref_ch, f"{estimator}.").astype(np.float64)
        stderr = read_rgb(ref_ch, f"{estimator}_stderr.").astype(np.float64)
        test = read_rgb(read_exr(out / f"ivrom_{row['name']}.exr")[0]).astype(np.float64)
        err, header = read_exr(out / f"error_{row['name']}.exr")
        assert header["error"]["row"] == row["name"]
        np.testing.assert_array_equal(err[MASK_CHANNEL], ref_ch[MASK_CHANNEL])
        # The z-score: the channel-mean error over the channel-mean stderr, recomputed here.
        s = stderr.mean(axis=-1)
        has = s > 0
        z = (test.mean(axis=-1) - reference.mean(axis=-1))[has] / s[has]
        # float32 storage of the map: 2⁻²⁴ relative.
        np.testing.assert_allclose(err["z.Y"][has], z, rtol=1e-6)
        assert np.isnan(err["z.Y"][~has]).all()
        np.testing.assert_allclose(
            np.stack([err[f"difference.{c}"] for c in "RGB"], -1), test - reference, atol=1e-7
        )


def test_metrics_json_and_footer_carry_the_provenance(compared):
    out, data = compared
    versions = data["versions"]
    for name in ("commit", "numpy", "scipy", "flip-evaluator", "colour-science", "OpenEXR"):
        assert versions[name] and versions[name] != "not installed", name
    assert "/" not in versions["commit"] and "\\" not in versions["commit"]
    ref = data["reference"]
    assert (ref["spp"], ref["passes"], ref["seed"]) == (64, 4, 0)
    assert ref["mitsuba"] == versions["mitsuba"]
    page = (out / "report.html").read_text()
    footer = page[page.index("<footer>") :]
    for text in (versions["commit"], "flip-evaluator", "colour-science", "OpenEXR", "64 spp"):
        assert html.escape(text) in footer, text
    # Albedo ≤ 0.95: Mitsuba's roulette, every order, no truncation bias, and the report says so.
    assert ref["max_depth"] == -1 and ref["truncation_bound"]["radiance"] == 0.0
    assert "every scattering order (no truncation bias)" in footer


@pytest.mark.parametrize(
    ("reference", "text"),
    [
        (
            {"max_depth": 1375, "truncation_bound": {"radiance": 7.93e-6, "relative": 3.3e-5}},
            ", depth cap 1375: truncation bias ≤ 7.9e-06, 3.3e-05 of the mean",
        ),
        (
            {"max_depth": 2048, "truncation_bound": {"radiance": None, "relative": None}},
            ", depth cap 2048 at albedo 1: no bound on its bias",
        ),
        ({}, ""),  # a reference made before the bound was recorded
    ],
    ids=["capped", "albedo-1-capped", "unrecorded"],
)
def test_the_footer_states_the_truncation_bound_it_is_given(reference, text):
    from experiments.comparison.report import _truncation_text

    assert _truncation_text(reference) == text


def test_report_shows_the_model_discretization_split_of_a_matching_converge_json(
    cache_dir, tmp_path, capsys
):
    """`ivrom converge` then `ivrom compare` of the same scene, side by side in results/: the
    report finds converge.json and shows its split; a different reference's is not used."""
    from experiments.comparison.report import find_convergence

    common = [a for item in TINY for a in ("--set", item)] + ["--rows", "shadow,direct"]
    common += ["--spp", "64", "--passes", "4", "--cache-dir", str(cache_dir)]
    scene = load_scene("hollow", TINY)
    results = tmp_path / "results"
    converged = results / f"hollow-converge-{scene.content_hash()}"
    assert main(["converge", "hollow", *common, "--levels", "1,2", "--out", str(converged)]) == 0
    assert main(["compare", "hollow", *common, "--out", str(results / "cmp")]) == 0
    capsys.readouterr()
    split = json.loads((converged / "converge.json").read_text())["rows"]["shadow"]
    model = split["continuum"]["relmse_corrected"]
    grid = split["discretization"]["relmse_corrected"]
    md = (results / "cmp" / "report.md").read_text()
    assert "model / discretization (relMSE)" in md
    assert f"{model:.3g} / {grid:.3g}" in md
    assert "the optical model's" in md

    class Other:  # what find_convergence reads of a comparison: the same scene, another reference
        reference_key = "0" * 24

    Other.scene = scene
    assert find_convergence(Other, [results]) is None


def test_compares_exrs_read_as_rgb_in_mitsuba(compared):
    """The mask is a layer of its own: mi.Bitmap still reads R, G, B at every file's root."""
    import mitsuba as mi

    out, _ = compared
    if mi.variant() is None:
        mi.set_variant("scalar_rgb")
    for name in ("ivrom_ivrom.exr", "reference.exr", "error_ivrom.exr"):
        layers = {k: v for k, v in mi.Bitmap(str(out / name)).split()}
        assert layers["mask"].channel_count() == 1, name
        if name != "error_ivrom.exr":
            assert layers["<root>"].pixel_format() == mi.Bitmap.PixelFormat.RGB, name
