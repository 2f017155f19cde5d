"""The ``diffusion`` model (:mod:`ivrom.diffusion`, Stam 1995) and the grid's light march
(:mod:`ivrom.light_march`): held to the diffusion equation's closed form for a slab, to
Chandrasekhar's H-function law, to energy conservation and to its own finer grids.

Tolerances:

- ``MARCH_RTOL`` (1e-12): in a homogeneous box the optical depth is linear in position, which
  the march's bilinear shifts carry exactly; only float64 rounding is left.
- ``SLAB_RTOL`` (0.5 %): the cell-centred finite volumes are second order; at 0.125 mean free
  paths per cell the measured error of the head-on radiance is 0.24 % (0.93 % at 0.25, 0.06 % at
  0.0625: the ×4 per halving ``ORDER_RANGE`` asserts).
- ``SOLVE_RTOL`` (1e-9) for the solver, so that its conservation holds to ``CONSERVATION``
  (1e-6; the discrete equations conserve exactly, the residual alone is left).
- ``H_LAW_BAND``: diffusion's head-on multiple-only radiance over the H-law's, 0.941–0.956
  (Milne's boundary) from albedo 0.5 to 0.99 in closed form; asserted within ±0.01 of those
  values, so that a change of the boundary's ``A`` (Marshak's gives 0.92–0.93) or of the source
  shows.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from experiments.checks.slab_law import semi_infinite_multiple_only
from ivrom.diffusion import (
    BOUNDARY_A,
    DiffusionSettings,
    coarsening_factor,
    diffusion_emission,
    diffusion_fields,
    diffusion_fluence,
    diffusion_light_volume,
    reduced_intensity_sources,
)
from ivrom.errors import InputError
from ivrom.light_march import direct_transmittance

MARCH_RTOL = 1e-12
SLAB_RTOL = 0.005
ORDER_RANGE = (3.5, 4.5)
SOLVE_RTOL = 1e-9
CONSERVATION = 1e-6
HEAD_ON = np.array([0.0, 0.0, 1.0])  # world (x, y, z): the light travels +z, into index 0


def slab_first_order_emission(omega: float, g: float, A: float) -> float:
    """The head-on radiance's first-order emission term ``σ_s/(4π) ∫ 3 g F·ω e^{−σ_t z} dz``
    of :func:`slab_closed_form`'s slab, ``ω = −z`` towards the eye and
    ``F_z = −D φ′ + 3 D g σ_s e^{−σ_t z}``."""
    sigma_t, sigma_s = 1.0, omega
    sigma_a = sigma_t - sigma_s
    D = 1.0 / (3.0 * (sigma_a + sigma_s * (1.0 - g)))
    s_eff = math.sqrt(sigma_a / D)
    kappa = 1.0 / (2.0 * A)
    P = sigma_s * (1.0 + 3.0 * D * g * sigma_t) / (sigma_a - D * sigma_t**2)
    C = -(3.0 * D * g * sigma_s + P * (D * sigma_t + kappa)) / (D * s_eff + kappa)
    flux = D * (s_eff * C / (s_eff + sigma_t) + P / 2.0) + 3.0 * D * g * sigma_s / (2.0 * sigma_t)
    return -sigma_s / (4.0 * math.pi) * 3.0 * g * flux


def slab_closed_form(omega: float, g: float, A: float, first_order: bool) -> float:
    """Head-on radiance ``σ_s/(4π) ∫ φ e^{−σ_t z} dz`` of a semi-infinite slab (σ_t = 1) whose
    diffuse fluence solves ``−D φ″ + σ_a φ = σ_s (1 + 3 D g σ_t) e^{−σ_t z}`` (the first-order
    term ``−∇·(3 D Q1)``, ``Q1 = g σ_s e^{−σ_t z}``) with ``D φ′(0) − φ(0)/(2A) = 3 D g σ_s``
    (Marshak's condition on the total flux): ``φ = C e^{−σ_eff z} + P e^{−σ_t z}``."""
    sigma_t, sigma_s = 1.0, omega
    sigma_a = sigma_t - sigma_s
    D = 1.0 / (3.0 * (sigma_a + sigma_s * (1.0 - g)))
    s_eff = math.sqrt(sigma_a / D)
    kappa = 1.0 / (2.0 * A)
    gain = 1.0 + 3.0 * D * g * sigma_t if first_order else 1.0
    P = sigma_s * gain / (sigma_a - D * sigma_t**2)
    q = 3.0 * D * g * sigma_s if first_order else 0.0
    C = -(q + P * (D * sigma_t + kappa)) / (D * s_eff + kappa)
    return sigma_s / (4.0 * math.pi) * (C / (s_eff + sigma_t) + P / (2.0 * sigma_t))


def slab_on_grid(omega, h, g=0.0, boundary="milne", first_order=True, depth=None):
    """The same slab on an ``(n, 1, 1)`` grid of cells ``h`` mean free paths deep, its sides
    closed (laterally infinite), its head-on radiance composited as the view does
    (``Σ ω J α_v T_v``, ``T_v`` the view's transmittance to the cell's front)."""
    depth = depth or (80.0 if omega > 0.95 else 40.0)
    n = round(depth / h)
    sigma_t = np.ones((n, 1, 1))
    albedo = np.full((n, 1, 1, 1), omega)
    q0, q1 = reduced_intensity_sources(sigma_t, albedo, HEAD_ON, g, (h, h, h))
    settings = DiffusionSettings(boundary=boundary, rtol=SOLVE_RTOL)
    q1 = q1[..., 0, :] if first_order and q1 is not None else None
    phi, info = diffusion_fluence(
        sigma_t, omega * sigma_t, g, q0[..., 0], q1, (h, h, h), settings, closed_axes=(1, 2)
    )
    front = np.arange(n) * h
    radiance = omega * phi[:, 0, 0] / (4.0 * math.pi) * -math.expm1(-h) * np.exp(-front)
    return float(np.sum(radiance)), info


@pytest.mark.parametrize(
    ("field", "value", "key"),
    [
        ("boundary", "robin", "ivrom.diffusion_boundary"),
        ("max_cells", 4, "ivrom.diffusion_max_cells"),
        ("max_cells", 1.5e5, "ivrom.diffusion_max_cells"),
        ("rtol", 0.0, "ivrom.diffusion_rtol"),
        ("rtol", 0.5, "ivrom.diffusion_rtol"),
        ("empty_depth", 1.0, "ivrom.diffusion_empty_depth"),
        ("empty_depth", -0.1, "ivrom.diffusion_empty_depth"),
    ],
)
def test_settings_refuse_out_of_range(field, value, key):
    with pytest.raises(InputError) as e:
        DiffusionSettings(**{field: value})
    assert key in str(e.value) and "\n" not in str(e.value)


def test_transmittance_is_exact_in_a_homogeneous_box():
    """An oblique beam through a homogeneous box: ``e^{−σ s} sinh(x)/x`` at every voxel whose
    ray entered through the top face, ``s`` the path from that face to the centre."""
    sigma, spacing = 0.3, (1.0, 0.5, 2.0)
    d_l = np.array([0.3, -0.2, -1.0])
    d_l /= np.linalg.norm(d_l)
    nz, ny, nx = 12, 40, 30
    T = direct_transmittance(np.full((nz, ny, nx), sigma), d_l, spacing)[..., 0]
    k = np.arange(nz)[:, None, None]
    s = (nz - k - 0.5) * spacing[0] / abs(d_l[2])  # the light enters at z = nz (it travels −z)
    x = 0.5 * sigma * spacing[0] / abs(d_l[2])
    want = np.exp(-sigma * s) * np.sinh(x) / x * np.ones((1, ny, nx))
    # After m slices a voxel's value is a bilinear mix of the top slice's over the m + 1
    # columns behind it along each sideways axis (the scheme's numerical spread); where those
    # all lie in the box every read was of exact values. Here the light moves −y and +x.
    m = nz - 1 - k
    j, i = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    inside = (j[None] + m <= ny - 1) & (i[None] - m >= 0)
    np.testing.assert_allclose(T[inside], want[inside], rtol=MARCH_RTOL)
    assert inside.sum() > 0.3 * inside.size


@pytest.mark.parametrize("omega", [0.5, 0.9, 0.99])
@pytest.mark.parametrize(("g", "boundary"), [(0.0, "milne"), (0.0, "marshak"), (0.6, "milne")])
def test_slab_matches_the_diffusion_closed_form(omega, g, boundary):
    got, info = slab_on_grid(omega, 0.125, g, boundary)
    want = slab_closed_form(omega, g, BOUNDARY_A[boundary], first_order=True)
    assert got == pytest.approx(want, rel=SLAB_RTOL)
    assert info["absorbed"] + info["escaped"] == pytest.approx(info["source"], rel=CONSERVATION)


def test_slab_converges_at_second_order():
    want = slab_closed_form(0.9, 0.0, BOUNDARY_A["milne"], first_order=True)
    errors = [abs(slab_on_grid(0.9, h)[0] / want - 1.0) for h in (0.25, 0.125)]
    assert ORDER_RANGE[0] < errors[0] / errors[1] < ORDER_RANGE[1]


@pytest.mark.parametrize(("omega", "ratio"), [(0.5, 0.943), (0.9, 0.941), (0.99, 0.956)])
def test_diffusion_against_the_h_function_law(omega, ratio):
    """Diffusion's multiple-only head-on radiance of the semi-infinite slab over
    Chandrasekhar's: within 6 % at every albedo (diffusion misses some low-order light near the
    surface), so its growth from 0.5 to 0.99 is the law's to 1.4 % (×18.15 against ×17.90)."""
    law = semi_infinite_multiple_only(omega)
    got = slab_closed_form(omega, 0.0, BOUNDARY_A["milne"], first_order=True) / law
    assert got == pytest.approx(ratio, abs=0.01)


def test_growth_with_albedo_follows_the_law():
    def model(omega):
        return slab_closed_form(omega, 0.0, BOUNDARY_A["milne"], True)

    growth = model(0.99) / model(0.5)
    law = semi_infinite_multiple_only(0.99) / semi_infinite_multiple_only(0.5)
    assert law == pytest.approx(17.9, abs=0.05)
    assert growth == pytest.approx(law, rel=0.02)
    assert slab_on_grid(0.99, 0.125)[0] / slab_on_grid(0.5, 0.125)[0] == pytest.approx(
        growth, rel=SLAB_RTOL
    )


def test_first_order_source_matters_for_forward_scattering():
    """At g = 0.6 the first moment sends the once-scattered light deeper: without it the
    head-on radiance is the closed form without it, and the two differ by far more than the
    grid's error."""
    with_q1 = slab_on_grid(0.9, 0.125, 0.6)[0]
    without = slab_on_grid(0.9, 0.125, 0.6, first_order=False)[0]
    want = slab_closed_form(0.9, 0.6, BOUNDARY_A["milne"], first_order=False)
    assert without == pytest.approx(want, rel=SLAB_RTOL)
    assert abs(with_q1 / without - 1.0) > 10 * SLAB_RTOL


def test_decay_is_sigma_eff_with_the_reduced_extinction():
    """Deep in the slab the diffuse fluence less its particular part ``P e^{−σ_t z}`` decays as
    ``e^{−σ_eff z}``, ``σ_eff = √(3 σ_a σ_t′)``, ``σ_t′ = σ_a + σ_s (1 − g)``: the same for an HG
    medium and its similarity-scaled isotropic twin (σ_t′, ω′ = ω (1 − g)/(1 − ω g)), whose
    diffusion operators are the same (Ishimaru 1978, §9-2)."""
    omega, g, h = 0.95, 0.8, 0.125
    sigma_a = 1.0 - omega
    want = math.sqrt(3.0 * sigma_a * (sigma_a + omega * (1.0 - g)))
    n = int(120 / h)
    z = (np.arange(n) + 0.5) * h
    twin = (1.0 - omega * g, omega * (1 - g) / (1 - omega * g), 0.0)
    for sigma_t, w, gg in ((1.0, omega, g), twin):
        sig = np.full((n, 1, 1), sigma_t)
        q0, q1 = reduced_intensity_sources(sig, np.full((n, 1, 1, 1), w), HEAD_ON, gg, (h,) * 3)
        settings = DiffusionSettings(rtol=SOLVE_RTOL)
        q1 = None if q1 is None else q1[..., 0, :]
        phi, _ = diffusion_fluence(
            sig, w * sig, gg, q0[..., 0], q1, (h,) * 3, settings, closed_axes=(1, 2)
        )
        D = 1.0 / (3.0 * (sigma_a + w * sigma_t * (1.0 - gg)))
        gain = 1.0 + 3.0 * D * gg * sigma_t
        P = w * sigma_t * gain / (sigma_a - D * sigma_t**2)
        homogeneous = phi[:, 0, 0] - P * q0[:, 0, 0, 0] / (w * sigma_t)
        z0, z1 = int(20 / h), int(40 / h)
        slope = math.log(homogeneous[z0] / homogeneous[z1]) / (z[z1] - z[z0])
        assert slope == pytest.approx(want, rel=SLAB_RTOL)


def ball(n: int, omega: float = 0.9, size: float = 16.0):
    """A ball of radius 6 (σ_t = 1, a linear edge one unit wide) in a box ``size`` wide, on
    ``n³`` cells: a continuum medium the grid only samples."""
    h = size / n
    c = (np.arange(n) + 0.5) * h - size / 2
    z, y, x = np.meshgrid(c, c, c, indexing="ij")
    sigma_t = np.clip(6.5 - np.sqrt(x * x + y * y + z * z), 0.0, 1.0)
    return sigma_t, np.full((*sigma_t.shape, 3), omega), h


def emitted_power(sigma_t, albedo, J, h):
    """``∫ σ_s J dV``, red channel: the model's multiply scattered power per sr."""
    return float(np.sum(albedo[..., 0] * sigma_t * J[..., 0])) * h**3


OBLIQUE = np.array([0.6, 0.0, -0.8])


def test_grid_refinement_converges():
    """The ball's emitted power on 12³, 24³ and 48³ cells: the last step moves it 0.14 % (the
    first 3.1 %), under 0.5 % and at least 4× less than the step before."""
    powers = []
    for n in (12, 24, 48):
        sigma_t, albedo, h = ball(n)
        J, _ = diffusion_light_volume(sigma_t, albedo, OBLIQUE, 0.0, (h,) * 3)
        powers.append(emitted_power(sigma_t, albedo, J, h))
    coarse, fine = abs(powers[1] - powers[0]), abs(powers[2] - powers[1])
    assert fine / powers[2] < 0.005
    assert fine < coarse / 4


def test_coarsened_solve_stays_close():
    """A 48³ ball solved on 24³ blocks (``max_cells``) and upsampled trilinearly: its emitted
    power within 3 % of the full solve's (1.6 % measured)."""
    sigma_t, albedo, h = ball(48)
    full, _ = diffusion_light_volume(sigma_t, albedo, OBLIQUE, 0.0, (h,) * 3)
    small, info = diffusion_light_volume(
        sigma_t, albedo, OBLIQUE, 0.0, (h,) * 3, DiffusionSettings(max_cells=24**3)
    )
    assert info["factor"] == 2 and small.shape == full.shape
    p_full = emitted_power(sigma_t, albedo, full, h)
    assert emitted_power(sigma_t, albedo, small, h) == pytest.approx(p_full, rel=0.03)


def test_coarsening_factor_is_the_smallest_that_fits():
    assert coarsening_factor((32, 32, 32), 32**3) == 1
    assert coarsening_factor((32, 32, 32), 16**3) == 2
    assert coarsening_factor((33, 32, 32), 16**3) == 3  # 17·16·16 > 16³


def test_energy_is_conserved_and_fluence_positive():
    """A heterogeneous medium, chromatic albedo, forward phase and an oblique light: per
    channel, the power absorbed plus the power leaving the medium's surface is the power the
    beam scattered, to the solver's residual; isotropic, the fluence is non-negative (the
    matrix is an M-matrix and the source non-negative)."""
    from conftest import blobs

    v = blobs((16, 18, 20))
    sigma_t = 0.8 * v
    albedo = np.stack([0.99 * np.ones_like(v), 0.9 * np.ones_like(v), 0.5 + 0.4 * v], axis=-1)
    d_l = np.array([0.3, -0.2, -1.0]) / math.sqrt(1.13)
    for g in (0.0, 0.6):
        settings = DiffusionSettings(rtol=SOLVE_RTOL)
        J, info = diffusion_light_volume(sigma_t, albedo, d_l, g, (1.0, 1.0, 1.0), settings)
        assert len(info["channels"]) == 3
        for chan in info["channels"]:
            total = chan["absorbed"] + chan["escaped"]
            assert total == pytest.approx(chan["source"], rel=CONSERVATION)
        assert np.isfinite(J).all()
        if g == 0.0:
            assert J.min() >= 0.0
    assert J.dtype == np.float32 and J.shape == (*v.shape, 3)


def test_no_albedo_no_light_and_linear_in_nothing_else():
    """Albedo 0: no source, ``J = 0`` exactly; a grey medium's three channels are one solve."""
    sigma_t, albedo, h = ball(12, omega=0.0)
    J, info = diffusion_light_volume(sigma_t, albedo, OBLIQUE, 0.0, (h,) * 3)
    assert not J.any()
    assert len(info["channels"]) == 1


@pytest.mark.parametrize(("omega", "g"), [(0.5, 0.3), (0.9, 0.6), (0.99, 0.8)])
def test_first_order_emission_matches_the_closed_form(omega, g):
    """The view-dependent emission ``(φ + 3 g F·ω)/(4π)`` of a slab lit and seen head-on
    against the closed form: within 1 % at 1/16 mean free path (0.3–0.7 % measured), the error
    at least halving per halving of the cells (the flux's one-sided difference at the surface
    makes it first order there; measured ×3.4–3.8). The slab is 1000 mean free paths wide per
    voxel sideways: its sides are as good as closed."""
    head = np.array([0.0, 0.0, 1.0])
    want = slab_closed_form(omega, g, BOUNDARY_A["milne"], True)
    want += slab_first_order_emission(omega, g, BOUNDARY_A["milne"])
    errors = []
    for h in (0.125, 0.0625):
        n = round(80 / h)
        albedo = np.full((n, 3, 3, 3), omega)
        settings = DiffusionSettings(rtol=SOLVE_RTOL)
        phi, flux, _ = diffusion_fields(
            np.ones((n, 3, 3)), albedo, head, g, (h, 1e3, 1e3), settings
        )
        J = diffusion_emission(phi, flux, g, head)
        front = np.arange(n) * h
        got = float(np.sum(omega * J[:, 1, 1, 0] * -math.expm1(-h) * np.exp(-front)))
        errors.append(abs(got / want - 1.0))
    assert errors[1] < 0.01
    assert errors[0] / errors[1] > 2.0


def test_emission_is_isotropic_without_asymmetry_or_view():
    sigma_t, albedo, h = ball(12)
    phi, flux, _ = diffusion_fields(sigma_t, albedo, OBLIQUE, 0.0, (h,) * 3)
    iso = diffusion_emission(phi, flux, 0.0, np.array([0.0, 0.0, -1.0]))
    np.testing.assert_array_equal(iso, diffusion_emission(phi, flux, 0.5, None))
    np.testing.assert_allclose(iso, phi / (4.0 * math.pi), rtol=1e-6)


def test_first_order_emission_is_flux_limited():
    """In a medium with thin fringes (where ``D`` is large) the limited flux ``|F| ≤ φ/3``
    keeps the P1 emission between ``(1 − g) φ/(4π)`` and ``(1 + g) φ/(4π)`` everywhere, and
    where the first-order source drove ``φ`` below 0 it emits nothing."""
    from conftest import blobs

    v = blobs((16, 18, 20))
    albedo = np.full((*v.shape, 3), 0.95)
    g = 0.7
    d_l = np.array([0.3, -0.2, -1.0]) / math.sqrt(1.13)
    phi, flux, _ = diffusion_fields(0.8 * v, albedo, d_l, g, (1.0, 1.0, 1.0))
    J = diffusion_emission(phi, flux, g, np.array([0.2, -0.15, -1.0]) / math.sqrt(1.0625))
    iso = np.maximum(phi, 0.0) / (4.0 * math.pi)
    assert np.all(J >= (1.0 - g) * iso * (1.0 - 1e-6))
    assert np.all(J <= (1.0 + g) * iso * (1.0 + 1e-6))


def test_finite_slabs_against_adding_doubling():
    """Finite slabs lit and seen head-on, albedo 0.9, against the exact multiple-only radiance
    (tests/transport.py's adding–doubling less single scattering): diffusion's ratio rises
    with the optical thickness, 0.756 / 0.840 / 0.907 / 0.940 at τ = 0.5 / 1 / 2 / 5, to the
    semi-infinite 0.941: its bias is the thin medium's (asserted to ±0.01 of those values)."""
    from transport import finite_slab_reflectance, single_scattering_reflected

    omega, p_iso = 0.9, 1.0 / (4.0 * math.pi)
    for tau, ratio in ((0.5, 0.756), (1.0, 0.840), (2.0, 0.907), (5.0, 0.940)):
        got, _ = slab_on_grid(omega, tau / 40, depth=tau)
        exact = finite_slab_reflectance(tau, omega, 1.0, 1.0)
        exact -= single_scattering_reflected(tau, omega, p_iso, 1.0, 1.0)
        assert got / exact == pytest.approx(ratio, abs=0.01)
