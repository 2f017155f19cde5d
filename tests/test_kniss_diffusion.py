"""The ``kniss-diffusion`` model (:mod:`ivrom.kniss_diffusion`): Kniss et al. 2003's buffer with
diffusion's attenuation and isotropic emission, held to its transport equation's closed form.

Its buffer solves ``dJ/ds = −σ_eff J + σ_s I_d`` along the light; in a homogeneous medium lit
at path length ``s`` from the surface, ``J = σ_s (e^{−σ_eff s} − e^{−σ_t s}) / (σ_t − σ_eff)``
and a semi-infinite slab lit and seen head-on emits
``L = σ_s/(4π) ∫ J e^{−σ_t z} dz = ω² / (8π (1 + σ_eff/σ_t))``.

Tolerances: ``SLAB_RTOL`` (0.5 %): the sweep takes each voxel's coefficients over its half of
the path exactly, the view composites at the voxel centres; the measured error at 0.125 mean
free paths per voxel is 0.27 % (1.05 % at 0.25, the ×4 per halving of a second-order rule,
``ORDER_RANGE``). ``F32`` (2⁻²⁰, 8 ulp of float32 as in tests/test_equations.py) where the
sweep is exact: the buffer at the centres of a homogeneous column is the closed form's ``J``
to the float32 rounding of the stored field.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from experiments.checks.slab_law import semi_infinite_multiple_only
from ivrom.errors import InputError
from ivrom.kniss_diffusion import KnissDiffusionSettings, kniss_diffusion_light_volume, sigma_eff

SLAB_RTOL = 0.005
ORDER_RANGE = (3.5, 4.5)
F32 = 2.0**-20
HEAD_ON = np.array([0.0, 0.0, 1.0])  # travels +z: enters at index 0


def buffer_closed_form(omega, g, s):
    """``J(s)`` at path length ``s`` mean free paths (σ_t = 1), per unit irradiance."""
    sig_e = float(sigma_eff(np.array(1.0), np.array(omega), g))
    if abs(1.0 - sig_e) < 1e-12:
        return omega * s * np.exp(-s)
    return omega * (np.exp(-sig_e * s) - np.exp(-s)) / (1.0 - sig_e)


def head_on(omega, h, g=0.0, depth=80.0):
    """The slab's head-on radiance composited as the view does, and its field."""
    n = round(depth / h)
    sigma_t = np.ones((n, 3, 3))
    albedo = np.full((n, 3, 3, 3), omega)
    J = kniss_diffusion_light_volume(
        sigma_t, albedo, HEAD_ON, g, (h, h, h), KnissDiffusionSettings(cone_deg=0.0)
    )
    front = np.arange(n) * h
    return float(np.sum(omega * J[:, 1, 1, 0] * -math.expm1(-h) * np.exp(-front))), J


def test_settings_refuse_out_of_range():
    for bad in (-1.0, 90.0):
        with pytest.raises(InputError) as e:
            KnissDiffusionSettings(cone_deg=bad)
        assert "ivrom.kniss_cone_deg" in str(e.value) and "\n" not in str(e.value)


def test_sigma_eff_is_diffusion_s_and_similarity_invariant():
    """``σ_eff = √(3 σ_a σ_t′)`` (σ_t = 1, ω = 0.9, g = 0.5: √(3 · 0.1 · 0.55)), and the same
    for the similarity-scaled isotropic twin (σ_t′, ω′ = ω (1 − g)/(1 − ω g))."""
    omega, g = 0.9, 0.5
    assert float(sigma_eff(np.array(1.0), np.array(omega), g)) == pytest.approx(
        math.sqrt(3 * 0.1 * 0.55), rel=1e-15
    )
    sigma_tr = 1.0 - omega * g
    twin = float(sigma_eff(np.array(sigma_tr), np.array(sigma_tr * omega * (1 - g) / sigma_tr), 0))
    assert twin == pytest.approx(math.sqrt(3 * 0.1 * 0.55), rel=1e-12)


@pytest.mark.parametrize("omega", [0.3, 0.9, 0.99])
@pytest.mark.parametrize("g", [0.0, 0.7])
def test_buffer_is_exact_at_the_centres(omega, g):
    h = 0.25
    _, J = head_on(omega, h, g, depth=20.0)
    s = (np.arange(J.shape[0]) + 0.5) * h
    want = buffer_closed_form(omega, g, s) / (4.0 * math.pi)
    np.testing.assert_allclose(J[:, 1, 1, 0], want, rtol=F32, atol=0)


@pytest.mark.parametrize("omega", [0.5, 0.9, 0.99])
def test_slab_matches_its_closed_form(omega):
    s = float(sigma_eff(np.array(1.0), np.array(omega), 0.0))
    want = omega**2 / (8.0 * math.pi * (1.0 + s))
    assert head_on(omega, 0.125)[0] == pytest.approx(want, rel=SLAB_RTOL)


def test_slab_converges_at_second_order():
    s = float(sigma_eff(np.array(1.0), np.array(0.9), 0.0))
    want = 0.81 / (8.0 * math.pi * (1.0 + s))
    errors = [abs(head_on(0.9, h)[0] / want - 1.0) for h in (0.25, 0.125)]
    assert ORDER_RANGE[0] < errors[0] / errors[1] < ORDER_RANGE[1]


def test_growth_with_albedo_against_the_law():
    """The forward sweep's growth from albedo 0.5 to 0.99 on the semi-infinite slab:
    ``(0.99² / (1 + √0.03)) / (0.25 / (1 + √1.5)) = ×7.43``, against the H-law's ×17.9 and
    today's ``kniss``'s ×5.8: diffusion's attenuation alone does not bring the light a forward
    sweep never sends back to a headlight's viewer (its ratio to the law falls 0.40 → 0.165)."""

    def model(omega):
        s = math.sqrt(3.0 * (1.0 - omega))
        return omega**2 / (8.0 * math.pi * (1.0 + s))

    assert model(0.99) / model(0.5) == pytest.approx(7.43, abs=0.01)
    assert model(0.5) / semi_infinite_multiple_only(0.5) == pytest.approx(0.397, abs=0.002)
    assert model(0.99) / semi_infinite_multiple_only(0.99) == pytest.approx(0.165, abs=0.002)


def test_oblique_light_in_a_wide_slab():
    """Light at 45° in a slab wide enough that the centre's light entered through the top:
    the buffer follows the closed form along the slanted path (the march's sideways shifts do
    not bias it; bilinear shifts of a field linear in position are exact, but ``J`` is not
    linear, so to the grid's second-order error)."""
    h, omega = 0.125, 0.9
    nz, nw = 48, 160
    d_l = np.array([math.sqrt(0.5), 0.0, math.sqrt(0.5)])
    J = kniss_diffusion_light_volume(
        np.ones((nz, 4, nw)),
        np.full((nz, 4, nw, 3), omega),
        d_l,
        0.0,
        (h, h, h),
        KnissDiffusionSettings(cone_deg=0.0),
    )
    s = (np.arange(nz) + 0.5) * h * math.sqrt(2.0)
    want = buffer_closed_form(omega, 0.0, s) / (4.0 * math.pi)
    np.testing.assert_allclose(J[:, 2, nw - 8, 0], want, rtol=SLAB_RTOL)


def test_blur_conserves_and_albedo_zero_is_black():
    """The cone's blur moves light sideways and loses it only at the box's edge; albedo 0
    gives ``J = 0`` exactly; ``J`` is finite, non-negative, and below the light the beam lost
    (``4π J ≤ 1 − I_d``: the buffer is fed by ``σ_s I_d`` and drained by ``σ_eff ≥ 0``)."""
    rng = np.random.default_rng(3)
    sigma_t = rng.uniform(0.0, 0.6, (20, 16, 18))
    albedo = rng.uniform(0.0, 1.0, (20, 16, 18, 3))
    d_l = np.array([0.3, -0.2, -1.0]) / math.sqrt(1.13)
    J = kniss_diffusion_light_volume(sigma_t, albedo, d_l, 0.3, (1.0, 1.0, 1.0))
    assert np.isfinite(J).all() and J.min() >= 0.0
    assert 4.0 * math.pi * J.max() <= 1.0
    black = kniss_diffusion_light_volume(sigma_t, 0.0 * albedo, d_l, 0.3, (1.0, 1.0, 1.0))
    assert not black.any()


def test_refined_level_keeps_the_cone_s_spread():
    """A blocky medium on its grid and on a grid twice as fine (each voxel 2³, ``refine=2``),
    cone 60°: the fine field's block means within 10 % (relative L2) of the base field's
    (6.6 % measured; 10.9 % at cone 0, the sweep's own error at the blocks' sharp edges), and
    under half the difference without the ``√refine`` (19.7 %): one base slab's thinner discs
    then spread the light ``√2`` less."""
    from ivrom.diffusion import _block_mean

    sigma_t = np.zeros((16, 16, 16))
    sigma_t[:, 4:12, 2:9] = 0.5
    sigma_t[8:] += 0.2
    albedo = np.full((*sigma_t.shape, 3), 0.9)
    d_l = np.array([0.3, 0.1, -1.0]) / math.sqrt(1.1)
    settings = KnissDiffusionSettings(cone_deg=60.0)
    base = kniss_diffusion_light_volume(sigma_t, albedo, d_l, 0.0, (1.0,) * 3, settings)[..., 0]

    def fine(refine):
        def up(a):
            return a.repeat(2, 0).repeat(2, 1).repeat(2, 2)

        J = kniss_diffusion_light_volume(
            up(sigma_t), up(albedo), d_l, 0.0, (0.5,) * 3, settings, refine=refine
        )
        return np.linalg.norm(_block_mean(J[..., 0], 2) - base) / np.linalg.norm(base)

    scaled, unscaled = fine(2), fine(1)
    assert scaled < 0.1
    assert scaled < 0.5 * unscaled
