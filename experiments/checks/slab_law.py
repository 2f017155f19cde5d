"""The semi-infinite slab's multiple-only reflectance in closed form (Chandrasekhar's H-function
law), the finite slab's by adding–doubling, and each indirect model's reflectance against the
former: the tracking study's closed-form row (docs/tracking.md).

A homogeneous, isotropically scattering half-space lit head-on and seen head-on (μ0 = μ = 1)
reflects ``L = E ω/(4π) · μ0/(μ + μ0) · H(μ) H(μ0)`` in all orders (Chandrasekhar 1960, §47) and
``E ω/(4π) · μ0/(μ + μ0)`` once scattered; their difference is what an indirect model should
deliver. :func:`slab_law` renders each model on a box thick enough to be semi-infinite for it
(optical depth 40 deep, 0.25 per voxel) and reports its ratio to that difference. IVROM's models
carry no light sideways beyond their blur, so the box's finite width does not bias them; the
closed form is that of an infinitely wide medium.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "HFunction",
    "SlabResponse",
    "chandrasekhar_h",
    "finite_slab",
    "finite_slab_reflectance",
    "semi_infinite_multiple_only",
    "semi_infinite_reflectance",
    "slab_law",
]


def _one_minus_theta_cot(theta: float) -> float:
    """``1 − θ cot θ`` without cancellation near 0 (its Taylor series there)."""
    if theta < 0.05:
        t2 = theta * theta
        return t2 / 3.0 + t2 * t2 / 45.0 + 2.0 * t2**3 / 945.0 + t2**4 / 4725.0
    return 1.0 - theta / math.tan(theta)


class HFunction:
    """Chandrasekhar's H-function for isotropic scattering of one albedo ``0 < ω ≤ 1``.

    ``H(μ)`` from its closed integral form (Chandrasekhar 1960, *Radiative Transfer*, ch. V)
    ``ln H(μ) = −(μ/π) ∫₀^{π/2} ln(1 − ω θ cot θ) / (cos²θ + μ² sin²θ) dθ``, by adaptive
    quadrature. It holds at ω = 1 too, where the iteration of the H-equation converges only
    algebraically (the two roots of the H-equation merge there); the logarithm's singularity at
    θ = 0 is then integrable. Checked in ``tests/test_transport.py`` by the moment identities and
    the H-equation itself.

    Parameters
    ----------
    omega : float
        Single-scattering albedo, in (0, 1].
    """

    def __init__(self, omega: float) -> None:
        if not 0.0 < omega <= 1.0:
            raise ValueError(f"albedo must be in (0, 1], got {omega}")
        self.omega = float(omega)

    def __call__(self, mu: float) -> float:
        from scipy.integrate import quad

        w, m2 = self.omega, float(mu) ** 2

        def integrand(theta: float) -> float:
            t = (1.0 - w) + w * _one_minus_theta_cot(theta)
            return math.log(t) / (math.cos(theta) ** 2 + m2 * math.sin(theta) ** 2)

        value, _ = quad(integrand, 0.0, 0.5 * math.pi, limit=200, epsabs=1e-14, epsrel=1e-13)
        return math.exp(-float(mu) / math.pi * value)

    def moment(self, k: int) -> float:
        """``∫₀¹ μ^k H(μ) dμ``: ``2 (1 − √(1 − ω)) / ω`` for ``k = 0`` (Chandrasekhar 1960,
        §39), ``2 / √3`` for ``k = 1`` at ω = 1."""
        from scipy.integrate import quad

        value, _ = quad(lambda m: m**k * self(m), 0.0, 1.0, epsabs=1e-13, epsrel=1e-12)
        return value


def chandrasekhar_h(omega: float) -> HFunction:
    """Chandrasekhar's H-function of albedo ``omega`` (0 < ω ≤ 1): :class:`HFunction`."""
    return HFunction(omega)


def semi_infinite_reflectance(omega: float, mu0: float, mu: float, E: float = 1.0) -> float:
    """Radiance reflected by a semi-infinite isotropic medium, all orders of scattering:
    ``L = E ω / (4π) · μ0 / (μ + μ0) · H(μ) H(μ0)`` (Chandrasekhar 1960, §47)."""
    H = chandrasekhar_h(omega)
    return E * omega / (4.0 * math.pi) * mu0 / (mu + mu0) * H(mu) * H(mu0)


#: Gauss–Legendre nodes on [0, 1] of :func:`finite_slab`'s directions: 32 and 64 give
#: reflectances within 5e-9 of each other up to τ = 1000 and 3e-8 at τ = 5000 (ω = 0.9 and 1).
SLAB_NODES = 64
#: The thinnest layer of the doubling (optical depth): its diamond-difference start has an
#: O(δ²) error; starting at 1e-4 instead moves the reflectance by at most 6e-9 up to τ = 1000
#: and 3e-8 at τ = 5000 (rounding over the doublings).
SLAB_START_DEPTH = 1e-5


def _thin_layer(mu, wt, omega: float, mu0: float, delta: float):
    """Reflection and transmission of a layer of optical depth ``delta`` for diffuse light on
    the directions ``mu`` (weights ``wt``) and for a collimated beam of direction ``mu0``, by the
    diamond-difference (trapezoidal) rule of the discrete-ordinates equations (Wiscombe 1976,
    *JQSRT* 16, 637: "On initialization, error and flux conservation in the doubling method"),
    as matrices on radiance vectors (the weights inside). At ω = 1 it
    conserves the flux exactly (Σ wt = 1), so the doubled slab does too; a thin layer's
    single-scattering form does not, and its O(δ) loss acts as an absorption that a thick
    white slab amplifies to per cent."""
    n = mu.size
    eye = np.eye(n)
    scatter = 0.5 * omega * np.outer(np.ones(n), wt)  # (ω/2) Σ_j wt_j I_j, the isotropic source
    alpha = 0.5 * delta * (eye - scatter) / mu[:, None]
    beta = 0.5 * delta * scatter / mu[:, None]
    system = np.block([[eye + alpha, -beta], [-beta, eye + alpha]])
    rt = np.linalg.solve(system, np.vstack([beta, eye - alpha]))
    # The beam's single-scattering source ω/(4π) e^{−τ/μ0}, integrated exactly over the layer.
    q = omega / (4.0 * math.pi) * mu0 * -math.expm1(-delta / mu0) / mu
    beam = np.linalg.solve(system, np.concatenate([q, q]))
    return rt[:n], rt[n:], beam[:n], beam[n:]


@dataclass(frozen=True)
class SlabResponse:
    """A finite slab's response to a collimated beam (:func:`finite_slab`).

    Attributes
    ----------
    reflected : float
        Radiance leaving the lit face at the view cosine, units of ``E`` per steradian.
    reflected_flux, transmitted_flux : float
        Diffuse flux leaving the lit face and the far face, per unit area of the slab.
    direct_flux : float
        The beam's flux through the far face unscattered, ``E μ0 e^{−τ/μ0}``.
    incident_flux : float
        ``E μ0``: at ω = 1 the three fluxes add up to it.
    """

    reflected: float
    reflected_flux: float
    transmitted_flux: float
    direct_flux: float
    incident_flux: float


def finite_slab(
    tau: float, omega: float, mu0: float, mu: float, E: float = 1.0, nodes: int = SLAB_NODES
) -> SlabResponse:
    """A homogeneous, isotropically scattering slab of optical thickness ``tau`` on a black
    background, all orders, lit by a collimated beam of irradiance ``E`` (perpendicular to the
    beam) at cosine ``mu0`` and seen at cosine ``mu`` from the lit side.

    Adding–doubling (Hansen & Travis 1974, *Space Sci. Rev.* 16, 527) on Gauss–Legendre
    directions plus ``mu0`` and ``mu`` at weight zero: a layer of depth ``SLAB_START_DEPTH`` or
    less (:func:`_thin_layer`) doubled until it is ``tau`` thick. The beam is followed apart
    from the diffuse light (its direct part decays exactly), so any ``mu0`` is exact. It tends to
    :func:`semi_infinite_reflectance` as ``tau`` grows (``tests/test_transport.py``).
    """
    x, w = np.polynomial.legendre.leggauss(nodes)
    mus = np.concatenate([0.5 * (x + 1.0), [mu0, mu]])
    wt = np.concatenate([0.5 * w, [0.0, 0.0]])
    doublings = max(0, math.ceil(math.log2(tau / SLAB_START_DEPTH)))
    delta = tau / 2.0**doublings
    R, T, r_beam, t_beam = _thin_layer(mus, wt, omega, mu0, delta)
    direct = math.exp(-delta / mu0)
    eye = np.eye(mus.size)
    for _ in range(doublings):
        # Two equal layers, the beam's diffuse light going down (D) and up (U) between them.
        G = np.linalg.inv(eye - R @ R)
        down = G @ (t_beam + direct * (R @ r_beam))
        up = R @ down + direct * r_beam
        r_beam, t_beam = r_beam + T @ up, T @ down + direct * t_beam
        direct *= direct
        TG = T @ G
        R, T = R + TG @ R @ T, TG @ T
    flux = 2.0 * math.pi * wt * mus  # ∫ I μ dΩ over a hemisphere of azimuth-independent light
    return SlabResponse(
        reflected=E * float(r_beam[-1]),
        reflected_flux=E * float(flux @ r_beam),
        transmitted_flux=E * float(flux @ t_beam),
        direct_flux=E * mu0 * direct,
        incident_flux=E * mu0,
    )


def finite_slab_reflectance(
    tau: float, omega: float, mu0: float, mu: float, E: float = 1.0
) -> float:
    """Radiance reflected by the finite slab of :func:`finite_slab`, units of ``E`` per sr."""
    return finite_slab(tau, omega, mu0, mu, E).reflected


def semi_infinite_multiple_only(omega: float, E: float = 1.0) -> float:
    """Multiple-only radiance (all orders but the first) of a semi-infinite isotropic medium lit
    and seen head-on: ``E ω/(4π) · (H(1)² − 1) / 2``."""
    return semi_infinite_reflectance(omega, 1.0, 1.0, E) - E * omega / (4.0 * math.pi) / 2.0


#: The box of :func:`slab_law`: 160 voxels deep at σ_t = 0.25 per voxel (optical depth 40, where
#: e^{−2τ} is 1e-35 and IVROM's models, whose light decays at least as e^{−σ_t (1−ω) s}, see
#: less than 1e-4 of the back at ω = 0.99 ... 0.6), 24 × 24 wide, viewed over its centre;
#: ``w_indirect = 1`` gives the ``indirect`` model its paper weight (``w_I = v / max v = 1``).
SLAB_SETTINGS = (
    "volume.shape=[160, 24, 24]",
    "transfer.values=[0.0, 1.0]",
    "transfer.sigma_t=[0.0, 0.25]",
    "light.direction=[0, 0, -1]",
    "camera.alpha_deg=0",
    "camera.beta_deg=0",
    "camera.width=24",
    "camera.height=24",
    "camera.extent=24",
    "phase.type='isotropic'",
    "ivrom.w_indirect=1",
)


def slab_law(
    models: Sequence[str],
    omegas: Sequence[float] = (0.5, 0.7, 0.9, 0.95, 0.99),
    overrides: dict[str, Sequence[str]] | None = None,
) -> dict[str, dict[str, float]]:
    """Each model's head-on reflectance of the semi-infinite slab over the closed form's
    multiple-only radiance, per albedo: ``{model: {f"{ω:g}": ratio}}`` (the centre 8 × 8 pixels'
    mean, red channel; the albedo is grey). ``overrides`` adds scene keys per model (e.g. its
    fitted parameters)."""
    from ivrom import load_scene, render

    out: dict[str, dict[str, float]] = {}
    for model in models:
        extra = tuple((overrides or {}).get(model, ()))
        out[model] = {}
        for omega in omegas:
            a = f"[{omega}, {omega}, {omega}]"
            scene = load_scene("slab", [*SLAB_SETTINGS, f"transfer.albedo=[{a}, {a}]", *extra])
            img = render(scene, model).image
            got = float(np.mean(img[8:16, 8:16, 0], dtype=np.float64))
            out[model][f"{omega:g}"] = got / semi_infinite_multiple_only(omega)
    return out
