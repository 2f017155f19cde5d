"""The Mitsuba reference against radiative-transfer closed forms (``tests/transport.py``).

- Finite slabs, single scattering, oblique light and view, optical thickness 0.1 to 10, at the
  scene's scale and shrunk ×0.001 (where the ray epsilon behind a null interface is a sizeable
  optical depth: the air margin of ``reference/translate.py`` must keep it out of the medium).
- A semi-infinite slab, every order: Chandrasekhar's H-function law at albedo 0.5 to 0.99, light
  normal and at 60°.
- Error bars at albedo 0.99: independent seeds agree within 3 combined σ and estimate the same
  standard error (the roulette rule of ``reference.estimators.roulette``).
- Albedo 1, every order, light normal and at 60°: white slabs 20 and (slow) 200 mean free paths
  deep against the finite slab's adding–doubling solution, which is itself checked here against
  energy conservation, reciprocity, single scattering and, as the slab deepens, the H-function
  law. A white slab is never semi-infinite (its bottom lets through ~2/τ of the light), so the
  finite slab's law is the sharp test; the deep slab's H-law numbers are in docs/reference.md.

Tolerance: 3 standard errors of the pooled pixels (the reference's own per-pixel error bars, which
the third test checks), plus 1e-3 relative for what the closed forms leave out (the pixels'
footprint on a finite lateral extent; the H-function's quadrature is good to 1e-12).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from transport import (
    chandrasekhar_h,
    finite_slab,
    finite_slab_reflectance,
    semi_infinite_reflectance,
    single_scattering_reflected,
    single_scattering_transmitted,
)

from ivrom.scene import load_scene
from reference import ReferenceSettings, render_reference

SIGMAS = 3.0
MODEL_RTOL = 1e-3


def _slab_scene(*, thickness_vox, lateral_vox, spacing, sigma_t, omega, d_l, d_v, extent, px):
    sz, sl = spacing
    return load_scene(
        "slab",
        [
            f"volume.shape=[{thickness_vox},{lateral_vox},{lateral_vox}]",
            f"volume.spacing=[{sz},{sl},{sl}]",
            "transfer.values=[0.0,1.0]",
            f"transfer.sigma_t=[0.0,{sigma_t}]",
            f"transfer.albedo=[[{omega},{omega},{omega}],[{omega},{omega},{omega}]]",
            f"light.direction=[{d_l[0]},{d_l[1]},{d_l[2]}]",
            f"camera.direction=[{d_v[0]},{d_v[1]},{d_v[2]}]",
            f"camera.width={px}",
            f"camera.height={px}",
            f"camera.extent={extent}",
        ],
    )


def _pooled(result, estimator: str) -> tuple[float, float]:
    """Mean of the red channel over the image and its standard error (pixels independent)."""
    m = result.mean[estimator][..., 0].astype(np.float64)
    e = result.stderr[estimator][..., 0].astype(np.float64)
    return float(m.mean()), float(math.sqrt(np.mean(e**2) / m.size))


def _direction(theta_deg: float, sign: float) -> tuple[float, float, float]:
    t = math.radians(theta_deg)
    return (math.sin(t), 0.0, sign * math.cos(t))


# (light angle from the normal, view angle, light from behind): angles in the x-z plane.
SLAB_GEOMETRIES = {
    "light60": (60.0, 0.0, False),
    "view60-light45": (-45.0, 60.0, False),
    "behind-light30-view50": (30.0, -50.0, True),
}


#: Optical thicknesses. Lit from behind, the once-scattered light that gets through τ = 10 is
#: ~1e-5 of the beam and a camera path reaches it with probability e^(−τ/μ) ≈ 2e-7: no estimator
#: of finite samples sees it, so that case stops at τ = 3.
SLAB_CASES = [
    (g, tau)
    for g in SLAB_GEOMETRIES
    for tau in ((0.1, 1.0, 3.0) if SLAB_GEOMETRIES[g][2] else (0.1, 1.0, 10.0))
]


@pytest.mark.parametrize("scale", [1.0, 1e-3], ids=["unit", "x0.001"])
@pytest.mark.parametrize(("geometry", "tau"), SLAB_CASES)
def test_reference_single_scattering_of_finite_slabs(geometry, tau, scale):
    theta_l, theta_v, behind = SLAB_GEOMETRIES[geometry]
    thickness = 8.0
    d_l = _direction(theta_l, 1.0 if behind else -1.0)
    d_v = _direction(theta_v, -1.0)
    mu0, mu = abs(d_l[2]), abs(d_v[2])
    omega = 0.8
    # Wide enough that every light and view path through the imaged columns stays inside.
    scene = _slab_scene(
        thickness_vox=8,
        lateral_vox=16,
        spacing=(scale * thickness / 8, scale * 4.0),
        sigma_t=tau / (thickness * scale),
        omega=omega,
        d_l=d_l,
        d_v=d_v,
        extent=scale * 4.0,
        px=4,
    )
    r = render_reference(
        scene, ReferenceSettings(spp=4096, passes=8, seed=3, max_depth=2), progress=False
    )
    p = 1.0 / (4.0 * math.pi)
    form = single_scattering_transmitted if behind else single_scattering_reflected
    expected = form(tau, omega, p, mu0, mu)
    mean, se = _pooled(r, "single")
    assert abs(mean - expected) <= SIGMAS * se + MODEL_RTOL * expected, (mean, expected, se)


def _semi_infinite(omega: float, mu0: float):
    # 200 mean free paths deep and 400 wide: at albedo 0.99 the diffusion length is 5.8 mfp.
    return _slab_scene(
        thickness_vox=8,
        lateral_vox=8,
        spacing=(25.0, 50.0),
        sigma_t=1.0,
        omega=omega,
        d_l=_direction(60.0 if mu0 < 1 else 0.0, -1.0),
        d_v=(0.0, 0.0, -1.0),
        extent=40.0,
        px=4,
    )


def test_h_function_moment_identity():
    # ∫₀¹ H dμ = 2 (1 − √(1 − ω)) / ω (Chandrasekhar 1960, §39), and at ω = 1 also
    # ∫₀¹ μ H dμ = 2/√3: the integral form and its quadrature are converged, albedo 1 included.
    for omega in (0.5, 0.9, 0.99, 0.999, 1.0):
        H = chandrasekhar_h(omega)
        assert H.moment(0) == pytest.approx(2 * (1 - math.sqrt(1 - omega)) / omega, rel=1e-12)
    assert chandrasekhar_h(1.0).moment(1) == pytest.approx(2 / math.sqrt(3), rel=1e-12)


#: The H-equation's integral by adaptive quadrature of H, whose μ ln μ behaviour at 0 limits it.
H_EQUATION_RTOL = 1e-10


@pytest.mark.parametrize("omega", [0.5, 0.99, 1.0])
def test_h_function_solves_the_h_equation(omega):
    # H(μ) = 1 + (ω/2) μ H(μ) ∫₀¹ H(μ') / (μ + μ') dμ' (Chandrasekhar 1960, §39), which the
    # integral form of experiments/checks/slab_law.py does not use.
    from scipy.integrate import quad

    H = chandrasekhar_h(omega)
    for mu in (0.05, 0.5, 1.0):
        h = H(mu)
        integral, _ = quad(lambda m, mu=mu: H(m) / (mu + m), 0.0, 1.0, epsabs=1e-13)
        assert h == pytest.approx(1 + 0.5 * omega * mu * h * integral, rel=H_EQUATION_RTOL)
    if omega == 1.0:
        # Chandrasekhar's (1960) table of the conservative H-function: H(1) = 2.9078.
        assert H(1.0) == pytest.approx(2.9078, abs=5e-5)


#: Adding–doubling's own error: its quadrature and start layer move it by ≤ 3e-8 up to
#: τ = 5000 (experiments/checks/slab_law.py), and the fluxes sum the same rounding.
SLAB_RTOL = 1e-7


@pytest.mark.parametrize("mu0", [1.0, 0.5], ids=["normal", "light60"])
def test_finite_white_slab_conserves_energy(mu0):
    # At ω = 1 what enters leaves: reflected + transmitted + direct = E μ0, at every thickness.
    for tau in (0.1, 1.0, 20.0, 200.0, 1000.0):
        r = finite_slab(tau, 1.0, mu0, 1.0)
        total = r.reflected_flux + r.transmitted_flux + r.direct_flux
        assert total == pytest.approx(r.incident_flux, rel=SLAB_RTOL), tau


def test_finite_slab_is_reciprocal():
    # L(μ0 → μ) / μ0 = L(μ → μ0) / μ (Helmholtz reciprocity of the reflection function); the
    # beam and the diffuse light take different paths through the code, so this checks both.
    for tau, omega in ((1.0, 0.9), (200.0, 1.0)):
        a = finite_slab_reflectance(tau, omega, 0.5, 1.0) / 0.5
        b = finite_slab_reflectance(tau, omega, 1.0, 0.5) / 1.0
        assert a == pytest.approx(b, rel=SLAB_RTOL), tau


#: At ω = 1e-6 every order above one is a share of about ω of the light.
SINGLE_SCATTERING_RTOL = 1e-5


@pytest.mark.parametrize("mu0", [1.0, 0.5], ids=["normal", "light60"])
@pytest.mark.parametrize("tau", [0.1, 1.0, 10.0])
def test_finite_slab_of_tiny_albedo_is_single_scattering(tau, mu0):
    expected = single_scattering_reflected(tau, 1e-6, 1.0 / (4.0 * math.pi), mu0, 1.0)
    got = finite_slab_reflectance(tau, 1e-6, mu0, 1.0)
    assert got == pytest.approx(expected, rel=SINGLE_SCATTERING_RTOL)


@pytest.mark.parametrize("mu0", [1.0, 0.5], ids=["normal", "light60"])
def test_finite_slab_tends_to_the_h_function_law(mu0):
    # Absorbing: 200 mfp is semi-infinite at ω = 0.99 (diffusion length 5.8 mfp).
    law = semi_infinite_reflectance(0.99, mu0, 1.0)
    assert finite_slab_reflectance(200.0, 0.99, mu0, 1.0) == pytest.approx(law, rel=SLAB_RTOL)
    # White: the deficit falls as 1/τ (diffusion through the bottom), so ×5 in depth is ÷5.
    law = semi_infinite_reflectance(1.0, mu0, 1.0)
    deficit = {t: 1 - finite_slab_reflectance(t, 1.0, mu0, 1.0) / law for t in (1000.0, 5000.0)}
    assert deficit[1000.0] / deficit[5000.0] == pytest.approx(5.0, rel=0.01)
    assert 0 < deficit[5000.0] < 5e-4


@pytest.mark.parametrize("mu0", [1.0, 0.5], ids=["normal", "light60"])
@pytest.mark.parametrize("omega", [0.5, 0.9, 0.99])
def test_reference_multiple_follows_the_h_function_law(omega, mu0):
    scene = _semi_infinite(omega, mu0)
    r = render_reference(scene, ReferenceSettings(spp=4096, passes=16, seed=1), progress=False)
    expected = semi_infinite_reflectance(omega, math.cos(math.acos(mu0)), 1.0)
    mean, se = _pooled(r, "multiple")
    assert abs(mean - expected) <= SIGMAS * se + MODEL_RTOL * expected, (mean, expected, se)


#: Two standard-error estimates from 16 passes × 16 pixels (240 degrees of freedom) scatter by
#: about 1/√(2·240) = 4.6 % each; ±25 % is five of their combined deviations.
STDERR_RATIO_TOLERANCE = 0.25


def test_reference_error_bars_hold_at_albedo_099():
    scene = _semi_infinite(0.99, 1.0)
    runs = [
        _pooled(
            render_reference(scene, ReferenceSettings(spp=4096, passes=16, seed=s), progress=False),
            "multiple",
        )
        for s in (10, 11)
    ]
    (m0, e0), (m1, e1) = runs
    assert abs(m0 - m1) <= SIGMAS * math.hypot(e0, e1)
    assert abs(e1 / e0 - 1.0) <= STDERR_RATIO_TOLERANCE


def _white_slab(depth_mfp: float, width_mfp: float, mu0: float):
    return _slab_scene(
        thickness_vox=8,
        lateral_vox=8,
        spacing=(depth_mfp / 8, width_mfp / 8),
        sigma_t=1.0,
        omega=1.0,
        d_l=_direction(60.0 if mu0 < 1 else 0.0, -1.0),
        d_v=(0.0, 0.0, -1.0),
        extent=40.0,
        px=4,
    )


def _check_white_slab(result, depth_mfp: float, mu0: float) -> tuple[float, float]:
    """The pooled mean against the finite slab's law, and the provenance of an unbiased render:
    no depth cap, no roulette, a truncation bound of 0."""
    prov = result.provenance
    assert prov["max_depth"]["multiple"] == -1 and prov["rr_depth"] > 2**30, prov["roulette"]
    assert prov["truncation_bound"]["radiance"] == 0.0, prov["truncation_bound"]
    expected = finite_slab_reflectance(depth_mfp, 1.0, mu0, 1.0)
    mean, se = _pooled(result, "multiple")
    assert abs(mean - expected) <= SIGMAS * se + MODEL_RTOL * expected, (mean, expected, se)
    return mean, se


@pytest.mark.parametrize("mu0", [1.0, 0.5], ids=["normal", "light60"])
def test_reference_white_slab_follows_the_finite_slab_law(mu0):
    # 20 mfp deep and 400 wide: light reaching a side has gone ~10 depths sideways, where a
    # slab's diffusion decays as e^(−π x / τ) ≈ 1e-13. Paths stay short here (~50 bounces), so
    # this does not see a depth cap of 2048; the slow test below does.
    r = render_reference(
        _white_slab(20.0, 400.0, mu0),
        ReferenceSettings(spp=4096, passes=16, seed=1),
        progress=False,
    )
    _check_white_slab(r, 20.0, mu0)


@pytest.mark.slow
@pytest.mark.parametrize("mu0", [1.0, 0.5], ids=["normal", "light60"])
def test_reference_is_unbiased_on_a_deep_white_slab_and_seeds_agree(mu0):
    # 200 mfp deep: a twentieth of the light scatters more than 2048 times (the former cap lost
    # 3-4 % here), and the bottom lets 0.8 % of it through, which the finite slab's law holds.
    # 2000 wide: ten depths from the imaged centre to a side, as above.
    scene = _white_slab(200.0, 2000.0, mu0)
    (m0, e0), (m1, e1) = (
        _check_white_slab(
            render_reference(scene, ReferenceSettings(spp=4096, passes=16, seed=s), progress=False),
            200.0,
            mu0,
        )
        for s in (1, 2)
    )
    assert abs(m0 - m1) <= SIGMAS * math.hypot(e0, e1)


# -- IVROM's shadow term (``direct`` with w_D = 0) against the same closed forms -------------

#: IVROM integrates the light's decay inside each slab exactly for piecewise-constant media
#: (docs/design.md §2): on a homogeneous slab whose faces lie in the slice planes of the view
#: and of the light only float32 rounding over the slabs is left.
IVROM_EXACT_RTOL = 1e-4

#: (light angle, view angle, light from behind): faces parallel to the view's and the light's
#: slices (both principal axes are z), on both sides and from behind.
IVROM_ALIGNED = {
    "light40": (40.0, 0.0, False),
    "light-35-view30": (-35.0, 30.0, False),
    "light20-view35": (20.0, 35.0, False),
    "behind-light30-view30": (30.0, -30.0, True),
}


def _ivrom_slab_error(theta_l, theta_v, behind, tau, mode, refine=1):
    from ivrom import render

    d_l = _direction(theta_l, 1.0 if behind else -1.0)
    d_v = _direction(theta_v, -1.0)
    # 16 voxels deep: up to 0.625 optical depth per voxel, 1.25 along a 60° light.
    scene = _slab_scene(
        thickness_vox=16,
        lateral_vox=48,
        spacing=(1.0, 1.0),
        sigma_t=tau / 16,
        omega=0.8,
        d_l=d_l,
        d_v=d_v,
        extent=4.0,
        px=4,
    ).with_overrides(
        [
            "ivrom.w_direct=0",
            "ivrom.w_indirect=0",
            f"ivrom.light_mode={mode}",
            f"ivrom.refine={refine}",
            # Early termination's bound is relative to a white emitter: from behind at τ = 10
            # the whole signal is 1e-4 of that, so the cut would be a visible share of it.
            "ivrom.early_termination=0",
        ]
    )
    image = render(scene, "direct").image[..., 0]
    form = single_scattering_transmitted if behind else single_scattering_reflected
    expected = form(tau, 0.8, 1.0 / (4.0 * math.pi), abs(d_l[2]), abs(d_v[2]))
    return float(image.mean()) / expected - 1.0


@pytest.mark.parametrize("mode", ["interleaved", "volume"])
@pytest.mark.parametrize("tau", [0.1, 1.0, 10.0])
@pytest.mark.parametrize("geometry", list(IVROM_ALIGNED))
def test_ivrom_shadow_term_is_exact_on_slabs_in_both_light_modes(geometry, tau, mode):
    err = _ivrom_slab_error(*IVROM_ALIGNED[geometry], tau, mode)
    assert abs(err) <= IVROM_EXACT_RTOL, err


#: Faces oblique to the slices: the light at 60° (its principal axis turns to x, the slab's top
#: face cuts its slices) or the view at 60°. Within a voxel of such a face the field is sampled at
#: the voxel grid, and the light's depth bends at the face between two light rays, so level 1 is
#: off by up to 14 % at τ = 10 (0.625 per voxel; 0.2 % at τ = 1). Refining must remove it:
#: measured at levels 1, 2, 4: −13.8, −4.8, −1.5 % (light 60°, volume); +0.9, +0.2, +0.1 % (view
#: 60°); −10.5, −4.3, −1.3 % (both, interleaved). Each level at most half the previous error.
IVROM_OBLIQUE = {
    "light60-volume": (60.0, 0.0, False, "volume"),
    "view60-volume": (0.0, 60.0, False, "volume"),
    "light60-view-60-interleaved": (60.0, -60.0, False, "interleaved"),
}


@pytest.mark.parametrize("case", list(IVROM_OBLIQUE))
def test_ivrom_shadow_term_converges_with_refine_at_oblique_faces(case):
    theta_l, theta_v, behind, mode = IVROM_OBLIQUE[case]
    e1 = _ivrom_slab_error(theta_l, theta_v, behind, 10.0, mode, refine=1)
    e2 = _ivrom_slab_error(theta_l, theta_v, behind, 10.0, mode, refine=2)
    assert abs(e2) <= 0.5 * abs(e1), (e1, e2)


@pytest.mark.slow
@pytest.mark.parametrize("case", list(IVROM_OBLIQUE))
def test_ivrom_shadow_term_at_level_4_is_within_2_percent_at_oblique_faces(case):
    theta_l, theta_v, behind, mode = IVROM_OBLIQUE[case]
    assert abs(_ivrom_slab_error(theta_l, theta_v, behind, 10.0, mode, refine=4)) <= 0.02


def test_reference_silhouette_is_the_box_coverage_of_each_pixel():
    # Head-on light and view: single scattering has no lateral transport, so each pixel is the
    # interior radiance times the fraction of its square the box covers. Axis-aligned camera
    # rays beside the grid once sampled the clamped grid in the cube's air margin (+3 % on a
    # 32³ slab's sum; reference/translate.py, tilt_off_axes).
    n, px, tau = 16, 16, 1.6
    scene = load_scene(
        "slab",
        [
            f"volume.shape=[{n},{n},{n}]",
            f"transfer.sigma_t=[0.0,{tau / n}]",
            f"camera.width={px}",
            f"camera.height={px}",
        ],
    )
    r = render_reference(
        scene, ReferenceSettings(spp=4096, passes=8, seed=5, max_depth=2), progress=False
    )
    extent = 2.0 * (n / 2) * math.sqrt(3.0)
    edges = -extent / 2 + extent / px * np.arange(px + 1)
    cover = np.clip(
        (np.minimum(edges[1:], n / 2) - np.maximum(edges[:-1], -n / 2)) * px / extent, 0, 1
    )
    interior = 0.8 / (4.0 * math.pi) * -math.expm1(-2.0 * tau) / 2.0
    expected = float(np.outer(cover, cover).sum()) * interior
    m = r.mean["single"][..., 0].astype(np.float64)
    se = float(np.sqrt(np.sum(r.stderr["single"][..., 0].astype(np.float64) ** 2)))
    assert abs(m.sum() - expected) <= SIGMAS * se + MODEL_RTOL * expected, (m.sum(), expected, se)
