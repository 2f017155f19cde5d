"""The alternatives to IVROM's indirect term, ``kniss`` (Kniss et al. 2003) and ``oz``
(Wrenninge et al. 2013): the NumPy engine held to :mod:`ivrom.equations`, the equations to the
transport they approximate, and each model's limits.

The generic checks (finite, non-negative, within :func:`experiments.checks.stress.energy_bound`,
linear in the irradiance, black without extinction or light) run on every model of
:data:`ivrom.render.MODELS` in tests/test_properties.py and tests/test_stress.py, these two
included; here are the checks particular to them.

Tolerances: ``F32`` as in tests/test_equations.py (8 ulp of float32) for one float32 operation
chain against its float64 reference; ``CLOSED_FORM_RTOL`` (1 %, tests/test_render.py's bound)
where compositing is exact for a homogeneous box and only the warp's bilinear interpolation is in
play; ``MIDPOINT_RTOL`` (1 %) for ``kniss``, whose forward-scattered light is taken at each slab's
centre (a midpoint rule: at σΔ = 0.1 per slab its relative error is ~(σΔ)²/24 per slab, well
under it).
"""

from __future__ import annotations

import numpy as np
import pytest

from experiments.checks.stress import energy_bound
from ivrom import equations as eq
from ivrom import load_scene, render
from ivrom.engine import engine_for
from ivrom.forward_scattering import cone_blur

F32 = 2.0**-20
CLOSED_FORM_RTOL = 0.01
MIDPOINT_RTOL = 0.01
ISOTROPIC = 1.0 / (4.0 * np.pi)
SLAB_ALBEDO = np.array([0.8, 0.6, 0.4])
SLAB_SIGMA = 0.1
SLAB_DEPTH = 32.0

RNG = np.random.default_rng(19)


# -- the equations ---------------------------------------------------------------------------
@pytest.mark.parametrize("f", [0.0, 0.3, 1.0])
def test_kniss_indirect_light_solves_its_transport_equation(f):
    """``dJ/ds = −σ_t(1 − fω) J + fωσ_t I`` with ``I = I0 e^{−σ_t s}``: many thin steps of the
    slab formula agree with one thick step (it is exact, so it composes), and with the
    closed form ``J = I0 (e^{−σ_i s} − e^{−σ_t s})`` from ``J(0) = 0``."""
    sigma, omega, length = 0.7, 0.85, 3.0
    one = eq.kniss_indirect_light(0.0, 1.0, sigma * length, omega * sigma * length, f)
    j, i_pre, n = 0.0, 1.0, 1000
    d = length / n
    for _ in range(n):
        j = eq.kniss_indirect_light(j, i_pre, sigma * d, omega * sigma * d, f)
        i_pre *= np.exp(-sigma * d)
    sigma_i = sigma * (1 - f * omega)
    closed = np.exp(-sigma_i * length) - np.exp(-sigma * length)
    assert one == pytest.approx(closed, rel=1e-12, abs=1e-15)
    assert j == pytest.approx(closed, rel=1e-10, abs=1e-15)


def test_kniss_light_is_bounded_by_what_the_direct_beam_lost():
    tau = RNG.uniform(0, 5, 500)
    omega = RNG.uniform(0, 1, 500)
    j = eq.kniss_indirect_light(0.0, 1.0, tau, omega * tau, 1.0)
    assert np.all(j >= 0)
    assert np.all(j + np.exp(-tau) <= 1 + 1e-12)
    # No scattering, no forward-scattered light.
    assert not np.any(eq.kniss_indirect_light(0.0, 1.0, tau, 0.0 * tau, 1.0))


@pytest.mark.parametrize("r", [(0.0, 0.0), (0.3, 0.3), (0.577, 1.2), (2.5, 2.5), (4.0, 0.5)])
def test_cone_blur_matches_its_reference_and_the_disc_s_variance(r):
    j = RNG.uniform(0, 1, (3, 40, 41)).astype(np.float32)
    got = cone_blur(j.copy(), r)
    ref = eq.cone_blur(j, r)
    assert np.max(np.abs(got - ref)) <= 8 * F32 * eq.cone_blur_passes(r) * np.abs(ref).max()
    # A point far from the edges spreads with a disc's variance r²/4 per axis, keeping its light.
    point = np.zeros((1, 61, 61))
    point[0, 30, 30] = 1.0
    spread = eq.cone_blur(point, r)[0]
    y, x = np.mgrid[-30:31, -30:31]
    assert spread.sum() == pytest.approx(1.0, rel=1e-12)
    assert np.sum(spread * y**2) == pytest.approx(r[0] ** 2 / 4, rel=1e-12, abs=1e-15)
    assert np.sum(spread * x**2) == pytest.approx(r[1] ** 2 / 4, rel=1e-12, abs=1e-15)
    assert spread.min() >= 0


def test_cone_blur_never_adds_light_at_the_edges():
    j = np.ones((1, 5, 6))
    out = eq.cone_blur(j, (1.5, 1.5))
    assert out.sum() < j.sum()
    assert out.max() <= 1.0 + 1e-15


@pytest.mark.parametrize("g", [0.0, 0.6, -0.4])
def test_oz_octave_weights(g):
    cos_theta = 0.3
    w = eq.oz_octave_weights(4, 0.5, 0.5, "hg", g, cos_theta)
    from ivrom.phase import phase_value

    p0 = phase_value("hg", g, cos_theta)
    expected = [0.5**i * phase_value("hg", 0.5**i * g, cos_theta) / p0 for i in range(1, 5)]
    np.testing.assert_allclose(w, expected, rtol=1e-14)
    # c = 1 keeps the phase function: the weights are b^i; isotropic media ignore c.
    np.testing.assert_allclose(
        eq.oz_octave_weights(3, 0.4, 1.0, "hg", g, cos_theta), [0.4, 0.16, 0.064]
    )
    np.testing.assert_allclose(
        eq.oz_octave_weights(2, 0.5, 0.1, "isotropic", 0, cos_theta), [0.5, 0.25]
    )


def test_oz_emission_is_a_sum_of_rescaled_single_scattering():
    tau_v = RNG.uniform(0, 3, 200)
    tf = RNG.uniform(0, 4, 200)
    tb = tf + RNG.uniform(-1, 1, 200)
    w = np.array([0.5, 0.25, 0.125])
    got = eq.oz_emission(tau_v, tf, tb, 0.5, w)
    expected = sum(
        w[i - 1] * eq.in_slab_emission(tau_v, 0.5**i * tf, 0.5**i * tb) for i in (1, 2, 3)
    )
    np.testing.assert_allclose(got, expected, rtol=1e-14)
    # a = 1: every octave is single scattering itself, so the sum is Σ w times it.
    np.testing.assert_allclose(
        eq.oz_emission(tau_v, tf, tb, 1.0, w),
        w.sum() * eq.in_slab_emission(tau_v, tf, tb),
        rtol=1e-13,
    )


# -- the engine against closed forms of a homogeneous box ------------------------------------
def _slab(*extra):
    return load_scene("slab", ["camera.width=48", "camera.height=48", *extra])


@pytest.mark.parametrize("mode", ["interleaved", "volume"])
def test_oz_matches_the_headon_closed_form(mode):
    """Head-on light: octave i emits ω E p w_i (1 − e^{−(1 + a^i) σ D}) / (1 + a^i)."""
    scene = _slab(f"ivrom.light_mode='{mode}'", "ivrom.oz_octaves=5", "ivrom.oz_a=0.6")
    r = render(scene, "oz")
    assert r.light_mode == mode
    got = r.image[12:36, 12:36]
    tau = SLAB_SIGMA * SLAB_DEPTH
    octaves = sum(0.5**i * -np.expm1(-(1 + 0.6**i) * tau) / (1 + 0.6**i) for i in range(1, 6))
    expected = SLAB_ALBEDO * ISOTROPIC * octaves
    assert np.abs(got / expected - 1).max() < CLOSED_FORM_RTOL
    assert not r.direct.any()


def test_kniss_matches_the_headon_closed_form():
    """Head-on light, f = 1: J(s) = e^{−σ(1−ω)s} − e^{−σs}, and the view collects
    ω E p ∫ σ e^{−σs} J(s) ds; the centre of the box is beyond the blur's reach of its sides."""
    r = render(_slab("ivrom.kniss_cone_deg=30"), "kniss")
    assert r.light_mode == "volume"
    got = r.image[18:30, 18:30]
    s_i = SLAB_SIGMA * (1 - SLAB_ALBEDO)
    d = SLAB_DEPTH
    integral = SLAB_SIGMA / (SLAB_SIGMA + s_i) * -np.expm1(
        -(SLAB_SIGMA + s_i) * d
    ) - 0.5 * -np.expm1(-2 * SLAB_SIGMA * d)
    expected = SLAB_ALBEDO * ISOTROPIC * integral
    assert np.abs(got / expected - 1).max() < MIDPOINT_RTOL
    assert not r.direct.any()


def test_kniss_blur_widens_a_beam_and_keeps_its_light():
    """A narrow beam (the slab under a light across it, seen along the light) spreads more
    with a wider cone; the light it carries stays within the bound of the direct beam's loss."""
    narrow = render(_slab("ivrom.kniss_cone_deg=0", "ivrom.light_mode='volume'"), "kniss").image
    wide = render(_slab("ivrom.kniss_cone_deg=60", "ivrom.light_mode='volume'"), "kniss").image
    # Inside, the medium is laterally uniform, so the cone changes nothing there but the far
    # tail of the wide cone's blur from the sides (σ ≈ 4.9 px after 32 slabs of r = 1.7 px,
    # 16 px away: ~3e-4); at the sides light blurs out of the medium, so the image darkens.
    c = slice(20, 28)
    np.testing.assert_allclose(wide[c, c], narrow[c, c], rtol=2e-3)
    assert wide.sum() < narrow.sum()


# -- limits ------------------------------------------------------------------------------------
@pytest.mark.parametrize("model", ["kniss", "oz"])
def test_no_albedo_no_indirect_light(model):
    black = _slab("transfer.albedo=[[0, 0, 0], [0, 0, 0]]")
    assert not render(black, model).image.any()
    # ω → 0: the light falls with the albedo (kniss as ω², source and emission; oz as ω).
    small = [
        render(_slab(f"transfer.albedo=[[{w}, {w}, {w}], [{w}, {w}, {w}]]"), model).image[24, 24, 0]
        for w in (1e-3, 1e-2)
    ]
    power = 2 if model == "kniss" else 1
    assert small[1] / small[0] == pytest.approx(10.0**power, rel=0.02)


def test_kniss_without_forward_scattering_is_black():
    assert not render(_slab("ivrom.kniss_forward=0"), "kniss").image.any()


@pytest.mark.parametrize("model", ["kniss", "oz"])
@pytest.mark.parametrize("light", ["[0, 0, -1]", "[0.6, 0, -0.8]", "[1, 0, 0]", "[0, 0.5, 0.866]"])
def test_alternatives_stay_within_the_incident_energy(model, light):
    """A thick, nearly conservative medium, every light angle: finite, non-negative and no
    brighter than the energy bound (for oz with HG phase too)."""
    scene = _slab(
        f"light.direction={light}",
        "transfer.sigma_t=[0, 2.0]",
        "transfer.albedo=[[0.999, 0.99, 0.9], [0.999, 0.99, 0.9]]",
        "phase.type='hg'",
        "phase.g=0.7",
    )
    img = render(scene, model).image.astype(np.float64)
    assert np.all(np.isfinite(img))
    assert img.min() >= 0
    assert img.max() <= energy_bound(scene, model) * (1 + 1e-5)


@pytest.mark.parametrize(("model", "engine"), [("kniss", "fused"), ("oz", "numpy")])
def test_alternatives_render_on_the_engine_that_carries_them(model, engine):
    # kniss is a light field, which the fused loops composite; oz's own emission is NumPy's.
    scene = _slab("ivrom.engine='fused'")
    assert engine_for(scene, model).name == engine
    assert engine_for(scene, "ivrom").name == "fused"


def test_bad_model_parameters_are_refused():
    from ivrom.errors import InputError

    for bad in (
        "ivrom.kniss_cone_deg=90",
        "ivrom.kniss_forward=1.5",
        "ivrom.oz_octaves=0",
        "ivrom.oz_a=0",
        "ivrom.oz_b=1",
    ):
        with pytest.raises(InputError):
            _slab(bad)


# -- the rows, the sweep file and the held-out check --------------------------------------------
def test_the_alternatives_are_opt_in_rows():
    from experiments.comparison.compare import ROWS, select_rows

    assert "kniss" not in {r.name for r in ROWS} and "oz" not in {r.name for r in ROWS}
    rows = select_rows(["oz", "indirect", "kniss"])
    assert [r.name for r in rows] == ["indirect", "kniss", "oz"]
    assert {r.reference_estimator for r in rows} == {"multiple_only"}


def test_a_sweep_file_names_its_opt_in_rows(tmp_path, capsys):
    from pathlib import Path

    from experiments.studies.sweep.spec import load_sweep
    from ivrom.cli import main
    from ivrom.errors import InputError

    tracking = load_sweep(Path(__file__).parent.parent / "experiments/sweeps/tracking.toml")
    assert tracking.rows == ("kniss", "oz")
    assert tracking.quick_version().rows == ("kniss", "oz")
    assert tracking.to_json()["rows"] == ["kniss", "oz"]
    bad = tmp_path / "bad.toml"
    bad.write_text('base = "slab"\nrows = ["ivrom"]\n[axes]\n"camera.beta_deg" = [0]\n')
    with pytest.raises(InputError, match="'ivrom' is not an opt-in row"):
        load_sweep(bad)
    assert main(["sweep", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_compare_scores_the_opt_in_rows_against_multiple_only(tmp_path):
    from experiments.comparison.compare import compare
    from reference import ReferenceContext, ReferenceSettings

    scene = load_scene("slab", ["volume.shape=[16,16,16]", "camera.width=16", "camera.height=16"])
    c = compare(
        scene,
        rows=["indirect", "kniss", "oz"],
        settings=ReferenceSettings(spp=16, passes=4),
        context=ReferenceContext(cache_dir=tmp_path),
    )
    assert [r.name for r in c.rows] == ["indirect", "kniss", "oz"]
    m = c.mask
    only, multiple = (c.reference.mean[e].astype(np.float64) for e in ("multiple_only", "multiple"))
    for name in ("kniss", "oz"):
        r = c.row(name)
        np.testing.assert_array_equal(r.image, render(scene, name).image)
        # Scored against multiple-only light: the ratio of sums over the mask. Against the whole
        # multiple estimate it would read less than half as much (in this slab single
        # scattering is the larger part of the light).
        x = r.image.astype(np.float64)
        assert r.metrics["energy_ratio"] == pytest.approx(x[m].sum() / only[m].sum(), rel=1e-6)
        assert x[m].sum() / multiple[m].sum() < 0.5 * r.metrics["energy_ratio"]


def test_tracking_numbers_of_a_known_power_law():
    from experiments.studies.heldout import tracking_numbers

    e_ref = np.geomspace(1e-3, 1.0, 9)
    t = tracking_numbers(2.0 * e_ref**0.5, e_ref)
    assert t["log_slope"] == pytest.approx(0.5, rel=1e-12)
    assert t["log_r"] == pytest.approx(1.0, rel=1e-12)
    assert t["min"] == pytest.approx(2.0, rel=1e-12)
    assert t["max"] == pytest.approx(2.0 / 1e-3**0.5, rel=1e-12)


def test_oz_in_slab_emission_never_overflows():
    """The octaves scale the light's depths by a^i < 1, so the exact in-slab emission's
    exponent reaches −(1 − a^i) τ_front lit from behind: the engine's form stays finite and
    equals the float64 reference to float32 rounding (a few ulp of its exp and expm1)."""
    from ivrom.models.oz import in_slab_emission_stable

    tv = np.concatenate([[32.0, 1e-6, 3.0], RNG.uniform(0, 5, 5000)]).astype(np.float32)
    tf = np.concatenate([[200.0, 0.0, 1e-6], RNG.uniform(0, 60, 5000)]).astype(np.float32)
    tb = np.maximum(tf + np.concatenate([[-200.0, 0.0, 0.0], RNG.uniform(-40, 10, 5000)]), 0)
    tb = tb.astype(np.float32)
    got = in_slab_emission_stable(tv, tf, tb)
    ref = eq.in_slab_emission(tv, tf, tb)
    assert np.all(np.isfinite(got))
    assert np.all(np.abs(got - ref) <= 8 * F32 * ref + 1e-37)
