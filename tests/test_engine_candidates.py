"""The DrJit engine candidate (:mod:`experiments.performance.engine_candidates`) renders the fused
engine's image, so that the bench's timing of the two compares like with like."""

from __future__ import annotations

import numpy as np
import pytest

from experiments.performance.bench import summary_lines
from experiments.performance.engine_candidates import DrJitEngine, compare_engines, drjit_available
from ivrom import load_scene, prepare, render

# DrJit's LLVM backend needs Debian's libLLVM 19, which make test installs: an allowed skip only
# where apt-get is absent (tests/conftest.py); elsewhere it fails the run.
pytestmark = pytest.mark.skipif(
    drjit_available() is not None, reason=f"no-apt: {drjit_available()}"
)

#: Largest difference between the two engines' images, relative to the peak. Both are float32;
#: the candidate takes α = 1 − e^{−τ} where the fused engine uses an expm1 (≈ 1 ulp of 1, i.e.
#: 6e-8, per slab) and DrJit's exp where the fused engine has its own (≈ 1.5 ulp): over the
#: ≤ 60 slabs of these scenes that stays below 1e-5 of the peak.
TOL_REL_PEAK = 1e-5


# Views along y (the volume itself), along x (the transposed copy) and oblique, both storages.
@pytest.mark.parametrize(
    ("storage", "alpha", "beta", "model"),
    [
        ("float16", -90.0, 0.0, "blinn-phong"),
        ("float32", -90.0, 90.0, "absorption"),
        ("float16", -35.0, 50.0, "blinn-phong"),
    ],
)
def test_the_drjit_candidate_renders_the_fused_engines_image(storage, alpha, beta, model):
    scene = load_scene(
        "phantom",
        [
            "volume.shape=[24, 28, 32]",
            "camera.width=40",
            "camera.height=36",
            f"camera.alpha_deg={alpha}",
            f"camera.beta_deg={beta}",
            f"ivrom.storage='{storage}'",
            "ivrom.engine='fused'",
            # The candidate shades exactly, as the fused engine's exact path does.
            "ivrom.normals='exact'",
        ],
    )
    prepared = prepare(scene)
    fused = render(scene, model, prepared=prepared).image
    drjit = render(scene, model, prepared=prepared, engine=DrJitEngine()).image
    peak = float(np.abs(fused).max())
    assert peak > 0
    assert float(np.abs(drjit - fused).max()) <= TOL_REL_PEAK * peak


def test_the_drjit_candidate_refuses_what_it_does_not_composite():
    scene = load_scene(
        "phantom", ["volume.shape=[12, 12, 12]", "camera.width=16", "camera.height=16"]
    )
    with pytest.raises(NotImplementedError, match="unlit"):
        render(scene, "ivrom", engine=DrJitEngine())


def test_compare_engines_times_both_alternated_and_checks_their_images():
    base = load_scene(
        "phantom",
        [
            "volume.shape=[16, 16, 16]",
            "camera.width=20",
            "camera.height=20",
            "camera.alpha_deg=-90",
        ],
    )
    prepared = prepare(base)
    scenes = [base.with_overrides([f"camera.beta_deg={b}"]) for b in (0.0, 90.0)]
    result = compare_engines(scenes, prepared, "blinn-phong", repeats=2)
    assert result["views"] == 2 and result["repeats"] == 2
    for engine in ("fused", "drjit"):
        assert 0 < result["frame_s"][engine]["min"] <= result["frame_s"][engine]["median"]
    assert result["ratio_median"] == pytest.approx(
        result["frame_s"]["drjit"]["median"] / result["frame_s"]["fused"]["median"]
    )
    assert result["max_abs_diff_rel"] <= TOL_REL_PEAK
    assert len(result["drjit_kernel_time"]) == 2
    for view in result["drjit_kernel_time"]:
        assert view["launches"] > 0 and 0 <= view["kernels_s"]
    lines = summary_lines({"engine_candidates": {"drjit": result}})
    assert lines and lines[0].startswith("engine candidate drjit (blinn-phong, 2 views")
