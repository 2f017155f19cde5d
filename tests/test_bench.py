"""``ivrom bench``: its code paths run on a tiny case and write a valid bench.json (no timing
assertions: timings are the bench's business, not the tests')."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments.bench import (
    PRESETS,
    _pareto,
    equal_error_time,
    run_bench,
    summary_lines,
    validate_bench_json,
)
from ivrom.cli import main


@pytest.fixture(scope="module")
def tiny_bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    data = run_bench(PRESETS["tiny"], out, cache_dir=out / "cache", log=lambda msg: None)
    return out, data


def test_tiny_bench_writes_valid_json_and_plots(tiny_bench):
    out, data = tiny_bench
    on_disk = json.loads((out / "bench.json").read_text())
    validate_bench_json(on_disk)
    assert on_disk["machine"]["cores"] >= 1
    assert "commit" in on_disk["versions"]
    for name in ("time_vs_error.png", "scaling.png", "skipping.png"):
        assert (out / name).stat().st_size > 0
    pw = on_disk["paper_workload"]
    assert set(pw["frame_s"]) == {"blinn-phong", "direct", "ivrom"}
    assert pw["peak_rss_mb"] > 0
    rows = {p["row"] for p in on_disk["time_vs_error"]}
    assert rows == set(on_disk["equal_error_ratio"])
    assert {p["renderer"] for p in on_disk["time_vs_error"]} == {"ivrom", "mitsuba"}
    assert any(p.get("pareto") for p in on_disk["time_vs_error"])
    for name in (
        "transparent_voxels",
        "early_ray_termination",
        "light_volume_reuse",
        "zero_w_indirect",
        "zero_w_direct",
        "reference_crop",
        "reference_bricks",
        "reference_cache",
    ):
        s = on_disk["skipping"][name]
        assert s["on_s"] > 0 and s["off_s"] > 0 and s["speedup"] > 0
    # The exact shortcuts give the same image on and off.
    for name in ("transparent_voxels", "light_volume_reuse", "zero_w_indirect", "zero_w_direct"):
        assert on_disk["skipping"][name]["max_abs_diff_over_max"] == 0.0
    assert on_disk["reference_speed"]["cuda_ad_rgb"]["skipped"]
    assert summary_lines(data)


def test_validate_rejects_a_missing_key(tiny_bench):
    _, data = tiny_bench
    broken = {k: v for k, v in data.items() if k != "scaling"}
    with pytest.raises(ValueError, match="scaling"):
        validate_bench_json(broken)


def test_equal_error_time_interpolates_and_extrapolates():
    curve = [(1.0, 1.0), (2.0, 0.5), (4.0, 0.25)]
    t, how = equal_error_time(curve, 0.5**1.5)
    assert t == pytest.approx(2.0**1.5) and how == "interpolated"
    t, how = equal_error_time(curve, 0.125)
    assert t == pytest.approx(8.0) and how.startswith("extrapolated beyond")
    t, how = equal_error_time(curve, 2.0)
    assert t == pytest.approx(0.5) and how.startswith("extrapolated below")


def test_mitsuba_time_uses_the_monotone_envelope_of_its_timings():
    from experiments.bench import mitsuba_time_at

    pts = [
        {"spp": 1, "seconds": 0.3, "relmse_excess": 1.0},
        {"spp": 4, "seconds": 0.2, "relmse_excess": 0.25},  # faster than 1 spp: noise
        {"spp": 16, "seconds": 1.6, "relmse_excess": 0.0625},
    ]
    t, spp, envelope, how = mitsuba_time_at(pts, 0.5)
    assert spp == pytest.approx(2.0) and how == "interpolated"
    assert envelope[0] == [1.0, 0.2]  # 1 spp takes at most what 4 spp took
    assert t == pytest.approx(0.2)
    t, spp, _, how = mitsuba_time_at(pts, 0.125)
    assert spp == pytest.approx(8.0) and t == pytest.approx(np.sqrt(0.2 * 1.6))
    t, spp, _, how = mitsuba_time_at(pts, 4.0)
    assert spp < 1 and t == pytest.approx(0.2) and how.startswith("upper bound")


def test_pareto_front():
    pts = [(1.0, 5.0), (2.0, 3.0), (3.0, 4.0), (4.0, 1.0), (0.5, 9.0)]
    assert sorted(_pareto(pts)) == [0, 1, 3, 4]


def test_bench_command_is_registered(capsys):
    with pytest.raises(SystemExit) as e:
        main(["bench", "--help"])
    assert e.value.code == 0
    assert "--quick" in capsys.readouterr().out
