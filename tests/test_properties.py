"""Property tests: invariants of every model on small random volumes, views, lights and transfer
functions (hypothesis, derandomized so that every run checks the same examples)."""

from __future__ import annotations

import atexit
import math
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from experiments.checks.stress import energy_bound
from ivrom.phase import cos_scattering_angle, phase_value
from ivrom.render import MODELS, render
from ivrom.scene import Scene, scene_from_dict
from ivrom.volume import volume_spacing

PROPERTY = settings(derandomize=True, max_examples=100, deadline=None)

# Strategies write volumes while drawing, before any fixture could hand them a folder.
_FOLDER = Path(tempfile.mkdtemp(prefix="ivrom-properties-"))
atexit.register(shutil.rmtree, _FOLDER, True)

unit = st.floats(0.0, 1.0, allow_nan=False)
direction = st.tuples(*(st.floats(-1.0, 1.0, allow_nan=False),) * 3).filter(
    lambda d: math.sqrt(sum(x * x for x in d)) > 0.1
)
volumes = st.tuples(
    st.tuples(*(st.integers(1, 12),) * 3),  # shape [z, y, x]
    st.integers(0, 2**31 - 1),  # seed
    st.floats(0.0, 0.9),  # fraction of voxels set to exactly zero
)
phases = st.one_of(st.just(("isotropic", 0.0)), st.tuples(st.just("hg"), st.floats(-0.9, 0.9)))


@st.composite
def scenes(draw, *, uniform_albedo: bool = False) -> Scene:
    """A random small scene: volume, view, light, transfer function, phase and IVROM weights."""
    shape, seed, sparsity = draw(volumes)
    rng = np.random.default_rng(seed)
    v = rng.uniform(0.0, 1.0, shape) * (rng.uniform(size=shape) >= sparsity)
    path = _FOLDER / f"v{seed}-{'x'.join(map(str, shape))}-{sparsity:.3f}.npy"
    np.save(path, v.astype(np.float32))
    n = draw(st.integers(2, 3))
    sigma = [0.0] + [draw(st.floats(0.0, 20.0)) for _ in range(n - 1)]
    if uniform_albedo:
        albedo = [list(draw(st.tuples(unit, unit, unit)))] * n
    else:
        albedo = [list(draw(st.tuples(unit, unit, unit))) for _ in range(n)]
    phase_type, g = draw(phases)
    raw = {
        "volume": {
            "source": str(path),
            "spacing": [draw(st.sampled_from([0.5, 1.0, 2.0])) for _ in range(3)],
        },
        "transfer": {
            "values": list(np.linspace(0.0, 1.0, n)),
            "sigma_t": sigma,
            "albedo": albedo,
            "sigma_i_ratio": draw(st.floats(0.0, 1.0)),
        },
        "light": {
            "direction": list(draw(direction)),
            "irradiance": [draw(st.floats(0.0, 10.0)) for _ in range(3)],
        },
        "camera": {"direction": list(draw(direction)), "width": 10, "height": 9},
        "phase": {"type": phase_type, "g": g},
        "ivrom": {
            "w_direct": draw(unit),
            "w_indirect": draw(unit),
            "specular_exponent": draw(st.sampled_from([0.0, 1.0, 20.0, 1e4])),
            "threads": 1,
        },
    }
    return scene_from_dict(raw)


@PROPERTY
@given(scenes())
def test_every_model_is_finite_non_negative_and_within_the_light_s_energy(scene):
    for model in MODELS:
        img = render(scene, model).image
        assert np.all(np.isfinite(img)), model
        assert img.min() >= 0.0, (model, img.min())
        bound = energy_bound(scene, model)
        assert img.max() <= bound * (1 + 1e-4) + 1e-30, (model, img.max(), bound)


def indirect_bound(scene: Scene) -> np.ndarray:
    """The most radiance ``indirect`` may give in ``scene``, per channel (irradiance units/sr).

    Eq. (20) sums, over the slabs k of a view ray, ``T_k α_k^I a_k w_I,k L_g I_post I_a`` with
    ``T_k`` the view's transmittance to the slab, ``α_k^I = 1 − e^{−ρ τ_k}`` (ρ = σ_i/σ_t),
    ``w_I ≤ min(1, w_indirect)`` (eq. 12) and an indirect buffer that starts at 1 and only fades
    (eq. 19), so ``I_post I_a ≤ 1``. With ``T_k^ρ = e^{−ρ Σ_{j<k} τ_j}``:

    - ρ ≤ 1: ``T_k ≤ T_k^ρ``, so ``Σ T_k α_k^I ≤ Σ T_k^ρ α_k^I = 1 − e^{−ρ τ}``;
    - ρ ≥ 1: ``1 − e^{−ρ τ_k} ≤ ρ (1 − e^{−τ_k})`` (concavity), so the sum is ``≤ ρ (1 − e^{−τ})``;

    with τ the ray's whole optical depth, at most ``max σ_t`` times the distance between the
    first and last slice planes, ``L_p / |d_p|`` along the principal axis p. The warp and the
    pixel filter average, which keeps the bound.
    """
    shape_zyx = np.load(scene.volume.source, mmap_mode="r").shape
    spacing_xyz = np.asarray(volume_spacing(scene), dtype=np.float64)[::-1]
    lengths_xyz = np.asarray(shape_zyx[::-1]) * spacing_xyz
    d = np.abs(scene.view_direction)
    p = int(np.argmax(d / spacing_xyz))  # Lacroute's principal axis, in voxel units
    tau = max(scene.transfer.sigma_t) * lengths_xyz[p] / d[p]
    rho = scene.transfer.sigma_i_ratio
    opacity = max(1.0, rho) * -math.expm1(-min(1.0, rho) * tau)
    cos_theta = cos_scattering_angle(scene.light_direction, scene.view_direction)
    p_theta = phase_value(scene.phase.type, scene.phase.g, cos_theta)
    albedo = np.max(np.asarray(scene.transfer.albedo), axis=0)
    w_i = min(1.0, scene.ivrom.w_indirect)
    return np.asarray(scene.light.irradiance) * p_theta * albedo * w_i * opacity


@PROPERTY
@given(scenes())
def test_indirect_stays_within_its_derived_bound(scene):
    r = render(scene, "ivrom")
    bound = indirect_bound(scene)
    for img in (render(scene, "indirect").image, r.indirect):
        peak = img.reshape(-1, 3).max(axis=0).astype(np.float64)
        # float32 rounding over the slabs (1e-4 relative) as for every model's bound.
        assert np.all(peak <= bound * (1 + 1e-4) + 1e-30), (peak, bound)


def _thin_box(folder: Path, n: int, sigma: float, rho: float, engine: str) -> Scene:
    v = np.ones((n, n, n), dtype=np.float32)
    np.save(folder / "box.npy", v)
    return scene_from_dict(
        {
            "volume": {"source": str(folder / "box.npy"), "spacing": [1.0, 1.0, 1.0]},
            "transfer": {
                "values": [0.0, 1.0],
                "sigma_t": [0.0, sigma],
                "albedo": [[1.0, 1.0, 1.0]] * 2,
                "sigma_i_ratio": rho,
            },
            "light": {"direction": [0.0, 0.0, -1.0], "irradiance": [1.0, 1.0, 1.0]},
            "camera": {"direction": [0.0, 0.0, -1.0], "width": 9, "height": 9},
            "ivrom": {"w_direct": 0.0, "w_indirect": 1.0, "threads": 1, "engine": engine},
        }
    )


@pytest.mark.parametrize("engine", ["fused", "numpy"])
@pytest.mark.parametrize(("sigma", "rho"), [(0.01, 0.05), (0.05, 0.05), (0.02, 0.1)])
def test_the_indirect_bound_is_nearly_reached_where_its_steps_are_equalities(
    tmp_path, engine, sigma, rho
):
    """The bound's tightness, on the scene where each of its steps is nearly an equality: a thin
    homogeneous box of n slabs (optical depth σ each) seen head-on and lit by a headlight, w_I =
    1, a small ρ = σ_i/σ_t. Eqs. (19)–(20) then sum ``α^I I_post I_a T`` with ``α^I = 1 −
    e^{−ρσ}`` every slab, the view's ``T_k = e^{−kσ}`` and both buffers faded by ``e^{−ρσ}`` a slab
    (``I_post`` one slab further than ``I_a``): the centre pixel over the bound is

        R = (1 − e^{−ρσ})(1 − e^{−(1+2ρ)nσ}) / ((1 − e^{−(1+2ρ)σ})(1 − e^{−ρnσ})),

    0.84–0.96 here; the tolerance ``2ρσ`` is one slab's fade either way (which slice's buffer
    the six-value mean reads). An indirect term scaled by more than that (0.1–1 %) either way
    fails, where the random scenes' bound lets any scale below 1/R through."""
    n = 8
    scene = _thin_box(tmp_path, n, sigma, rho, engine)
    bound = indirect_bound(scene)
    tau = n * sigma
    want = (
        -math.expm1(-rho * sigma)
        * -math.expm1(-(1 + 2 * rho) * tau)
        / (-math.expm1(-(1 + 2 * rho) * sigma) * -math.expm1(-rho * tau))
    )
    for img in (render(scene, "indirect").image, render(scene, "ivrom").indirect):
        ratio = img.reshape(-1, 3).max(axis=0).astype(np.float64) / bound
        assert np.all(ratio <= 1 + 1e-4), ratio
        np.testing.assert_allclose(ratio, want, rtol=2 * rho * sigma)


@PROPERTY
@given(scenes(), st.sampled_from([1e-6, 1e-2, 3.0, 1e6]))
def test_every_model_is_linear_in_irradiance(scene, k):
    e = [k * x for x in scene.light.irradiance]
    scaled = scene.with_overrides([f"light.irradiance={e}"])
    for model in MODELS:
        a = render(scene, model).image.astype(np.float64)
        b = render(scaled, model).image.astype(np.float64)
        peak = max(float(a.max()), 1e-30)
        assert np.max(np.abs(b / k - a)) <= 1e-5 * peak, model


@PROPERTY
@given(scenes(uniform_albedo=True), st.floats(1e-3, 1e2), st.floats(1.01, 100.0))
def test_absorption_of_a_uniform_albedo_medium_grows_with_sigma_t_towards_a_e_p(scene, s, ratio):
    # With one albedo everywhere, absorption + emission is a·E·p·(1 − T_v) per pixel: it grows
    # as σ_t is scaled up, and never passes a·E·p. Early termination may stop a ray while
    # T_v < early_termination, which bounds how far a pixel can fall short.
    def at(scale: float) -> np.ndarray:
        sigma = [x * scale for x in scene.transfer.sigma_t]
        return render(scene.with_overrides([f"transfer.sigma_t={sigma}"]), "absorption").image

    lo, hi = at(s).astype(np.float64), at(s * ratio).astype(np.float64)
    p = phase_value(
        scene.phase.type,
        scene.phase.g,
        cos_scattering_angle(scene.light_direction, scene.view_direction),
    )
    aep = np.asarray(scene.transfer.albedo[0]) * np.asarray(scene.light.irradiance) * p
    slack = (scene.ivrom.early_termination + 1e-5) * aep + 1e-30
    assert np.all(hi >= lo - slack)
    assert np.all(hi <= aep * (1 + 1e-5) + 1e-30)


@PROPERTY
@given(scenes())
def test_zero_extinction_everywhere_is_exactly_black(scene):
    n = len(scene.transfer.values)
    black = scene.with_overrides([f"transfer.sigma_t={[0.0] * n}"])
    for model in MODELS:
        r = render(black, model)
        for part in (r.image, r.direct, r.indirect):
            assert not np.any(part), model


@pytest.mark.parametrize("model", MODELS)
def test_a_zero_irradiance_is_black(model):
    # The k → 0 end of linearity, exactly.
    np.save(_FOLDER / "ones.npy", np.ones((4, 4, 4), dtype=np.float32))
    scene = scene_from_dict(
        {"volume": {"source": str(_FOLDER / "ones.npy")}, "light": {"irradiance": [0, 0, 0]}}
    )
    assert not np.any(render(scene, model).image)
