"""``ivrom bench``: its code paths run on a tiny case and write a valid bench.json (no timing
assertions: timings are the bench's business, not the tests')."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments.performance.bench import (
    PAPER_MODELS,
    PEER_MODELS,
    PRESETS,
    SECTIONS,
    TARGETS,
    _pareto,
    bench_schema,
    equal_error_time,
    run_bench,
    summary_lines,
    targets,
    validate_bench_json,
)
from ivrom.cli import main
from ivrom.models import REGISTRY
from reference.context import ReferenceContext

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def tiny_bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    # The engine candidates' section is tested in tests/test_engine_candidates.py, in process:
    # its child compiles DrJit kernels for minutes on a loaded 2-core machine.
    sections = tuple(s for s in SECTIONS if s != "candidates")
    data = run_bench(
        PRESETS["tiny"],
        out,
        context=ReferenceContext(cache_dir=out / "cache"),
        sections=sections,
        log=lambda msg: None,
    )
    return out, data


def test_tiny_bench_writes_valid_json_and_plots(tiny_bench):
    out, data = tiny_bench
    on_disk = json.loads((out / "bench.json").read_text())
    validate_bench_json(on_disk)
    assert on_disk["machine"]["cores"] >= 1
    assert "commit" in on_disk["versions"]
    plots = [f"{n}.{e}" for n in ("time_vs_error", "scaling", "skipping") for e in ("png", "svg")]
    assert on_disk["plots"] == plots
    for name in plots:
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
    fr = on_disk["frames"]
    assert set(fr["frame_s"]) == set(PAPER_MODELS)
    assert set(fr["levels"]) >= {"1-fused", "1-numpy", "2-numpy", "4-numpy"}
    assert set(fr["numpy_only_frame_s"]) == {n for n, m in REGISTRY.items() if not m.fused}
    # The tiny preset measures every target its sections give but judges none.
    entries = {t["key"]: t for t in on_disk["targets"]}
    assert list(entries) == [t[0] for t in TARGETS]
    for key in ("preprocess_s", "peak_rss_mb", "frame_small_ms", "refine2_over_refine1"):
        assert entries[key]["value"] > 0 and entries[key]["met"] is None
        assert "tiny" in entries[key]["why_not_judged"]
    assert any(line.startswith("targets") for line in summary_lines(data))


def test_validate_rejects_a_missing_key(tiny_bench):
    _, data = tiny_bench
    broken = {k: v for k, v in data.items() if k != "scaling"}
    with pytest.raises(ValueError, match="scaling"):
        validate_bench_json(broken)
    # A run of some sections needs only theirs, and still holds what it wrote to the schema.
    validate_bench_json(broken, tuple(s for s in SECTIONS if s != "scaling"))
    bad = {**broken, "frames": {**broken["frames"], "levels": {}}}
    with pytest.raises(ValueError, match=re.escape("frames.levels")):
        validate_bench_json(bad, tuple(s for s in SECTIONS if s != "scaling"))


def test_tiny_bench_times_its_peers_or_says_why_not(tiny_bench):
    out, data = tiny_bench
    peers = json.loads((out / "bench.json").read_text())["peers"]
    assert set(peers) == {"vtk"}
    vtk = peers["vtk"]
    if "skipped" in vtk:
        reason = vtk["skipped"]
        assert isinstance(reason, str) and reason.strip() and "\n" not in reason
        from experiments.performance.peers import vtk_missing

        # make test installs the peers extra (pip, everywhere) and Mesa's EGL (apt): a peer
        # that cannot run is an allowed skip only where apt-get is absent (tests/conftest.py).
        assert vtk_missing() is None, f"{vtk_missing()}: make test installs the peers extra"
        pytest.skip(f"no-apt: the VTK peer could not run: {reason}")
    cfg = PRESETS["tiny"]
    assert len(vtk["frame_s_all"]) == cfg.paper_views * cfg.repeats
    assert 0 < vtk["frame_s"]["min"] <= vtk["frame_s"]["median"] <= vtk["frame_s"]["max"]
    assert vtk["preprocess_s"] > 0 and vtk["threads"] >= 1 and vtk["ivrom_threads"] >= 1
    assert vtk["workload"]["shape_zyx"] == list(cfg.paper_shape)
    assert vtk["workload"]["view_directions"] == data["paper_workload"]["view_directions"]
    for model in PEER_MODELS:
        s = vtk["ivrom_frame_s"][model]
        assert len(vtk["ivrom_frame_s_all"][model]) == cfg.paper_views * cfg.repeats
        assert 0 < s["min"] <= s["median"]
        assert vtk["ratio_ivrom_over_peer"][model] == pytest.approx(
            s["median"] / vtk["frame_s"]["median"]
        )
        assert vtk["ratio_ivrom_over_peer_min"][model] == pytest.approx(
            s["min"] / vtk["frame_s"]["min"]
        )
    # The same camera sees the same phantom (a loose bound: 16² pixels, edges differ).
    assert vtk["footprint_iou_view0"] > 0.5
    assert any(line.startswith("peer vtk") for line in summary_lines(data))


def test_a_peer_that_cannot_run_is_skipped_with_its_reason(monkeypatch):
    import experiments.performance.peers as peers_mod
    from experiments.performance.bench import peers

    monkeypatch.setattr(peers_mod, "vtk_missing", lambda: "vtk is not installed")
    assert peers(PRESETS["tiny"]) == {"vtk": {"skipped": "vtk is not installed"}}


def test_a_peer_worker_that_dies_or_errs_fails_cleanly(monkeypatch):
    from experiments.performance.peers import PeerFailed, VtkPeer

    peer = VtkPeer()
    with pytest.raises(PeerFailed, match="frame before setup"):
        peer.request({"cmd": "frame", "view": 0})
    peer.proc.kill()  # as a crash would
    peer.proc.wait()
    with pytest.raises(PeerFailed, match=r"could not send|ended"):
        peer.request({"cmd": "frame", "view": 0})
    peer.kill()
    # A worker that exits at once (as one whose OpenGL crashes would) is a skip, not an error.
    monkeypatch.setattr(VtkPeer, "command", (sys.executable, "-c", "import sys; sys.exit(3)"))
    from experiments.performance.bench import _peers_child as peers_child

    params = {"shape": [12, 16, 16], "px": 16, "views": 1, "storage": "float16", "repeats": 1}
    skipped = peers_child(params)["vtk"]["skipped"]
    assert "exit status 3" in skipped and "\n" not in skipped


def test_validate_checks_the_peers(tiny_bench):
    _, data = tiny_bench
    validate_bench_json({**data, "peers": {"vtk": {"skipped": "no OpenGL"}}})
    with pytest.raises(ValueError, match=re.escape("peers.vtk.skipped")):
        validate_bench_json({**data, "peers": {"vtk": {"skipped": ""}}})
    with pytest.raises(ValueError, match=re.escape("peers.vtk.skipped")):
        validate_bench_json({**data, "peers": {"vtk": {"skipped": "two\nlines"}}})
    with pytest.raises(ValueError, match=re.escape("peers.vtk: 'frame_s' is a required property")):
        validate_bench_json({**data, "peers": {"vtk": {"threads": 2}}})


def test_the_schema_names_the_benchmarked_models_and_holds_the_committed_bench():
    # The schema is written by hand: it must require exactly the models the bench times, and the
    # measured bench.json the docs quote must satisfy it.
    defs = bench_schema()["$defs"]
    assert set(defs["paper_workload"]["properties"]["frame_s"]["required"]) == set(PAPER_MODELS)
    assert set(defs["peer"]["else"]["properties"]["ivrom_frame_s"]["required"]) == set(PEER_MODELS)
    validate_bench_json(json.loads((ROOT / "docs" / "bench" / "bench.json").read_text()))
    targets_run = json.loads((ROOT / "docs" / "bench" / "targets.json").read_text())
    validate_bench_json(targets_run, ("paper", "frames", "tve", "peers"))
    assert [t["key"] for t in targets_run["targets"]] == [t[0] for t in TARGETS]
    broken = json.loads((ROOT / "docs" / "bench" / "bench.json").read_text())
    broken["paper_workload"]["frame_s"]["ivrom"]["median"] = "fast"
    with pytest.raises(ValueError, match=re.escape("paper_workload.frame_s.ivrom.median")):
        validate_bench_json(broken)


def test_targets_are_met_missed_or_not_measured():
    stats = {"min": 0.001, "median": 0.004, "max": 0.009}
    data = {
        "paper_workload": {"preprocess_s": 3.5, "peak_rss_mb": 1900.0},
        "frames": {
            "frame_s": {m: stats for m in PAPER_MODELS},
            "levels": {"1-fused": {"frame_s": 0.01}, "2-numpy": {"frame_s": 0.2}},
        },
        "peers": {"vtk": {"skipped": "no display"}},
    }
    got = {t["key"]: t for t in targets(data, "full")}
    assert got["preprocess_s"]["met"] is False and got["peak_rss_mb"]["met"] is True
    assert got["frame_small_ms"]["value"] == pytest.approx(4.0) and got["frame_small_ms"]["met"]
    assert got["refine2_over_refine1"]["value"] == pytest.approx(20.0)
    assert got["refine2_over_refine1"]["met"] is False
    for key in ("blinn_phong_over_vtk", "ivrom_over_vtk"):
        assert got[key]["value"] is None and got[key]["met"] is None
        assert "peers" in got[key]["why_not_measured"]


def test_equal_error_time_interpolates_and_extrapolates():
    curve = [(1.0, 1.0), (2.0, 0.5), (4.0, 0.25)]
    t, how = equal_error_time(curve, 0.5**1.5)
    assert t == pytest.approx(2.0**1.5) and how == "interpolated"
    t, how = equal_error_time(curve, 0.125)
    assert t == pytest.approx(8.0) and how.startswith("extrapolated beyond")
    t, how = equal_error_time(curve, 2.0)
    assert t == pytest.approx(0.5) and how.startswith("extrapolated below")


def test_mitsuba_time_uses_the_monotone_envelope_of_its_timings():
    from experiments.performance.bench import mitsuba_time_at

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
