"""Closed forms of radiative transfer for plane-parallel media, computed here from first
principles so that both renderers are checked against results neither of them wrote.

Conventions: a slab of optical thickness ``tau`` lit by a collimated beam of irradiance ``E``
(measured perpendicular to the beam) whose direction makes cosine ``mu0`` with the slab's normal;
viewed along a direction of cosine ``mu``; single-scattering albedo ``omega``; phase function value
``p`` (1 / sr) at the one scattering angle. Radiances in the units of ``E`` per steradian.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "chandrasekhar_h",
    "semi_infinite_reflectance",
    "single_scattering_reflected",
    "single_scattering_transmitted",
]

#: Gauss–Legendre nodes on [0, 1] for the H-function's integral: its integrand is smooth, and
#: 128 nodes resolve it to ~1e-12 for albedo ≤ 0.99 (checked by the moment identity in the tests).
_NODES = 128


def chandrasekhar_h(omega: float, nodes: int = _NODES):
    """Chandrasekhar's H-function for isotropic scattering of albedo ``omega < 1``.

    Solves ``1 / H(μ) = √(1 − ω) + (ω / 2) ∫₀¹ μ' H(μ') / (μ + μ') dμ'`` (Chandrasekhar 1960,
    *Radiative Transfer*, §39, the form that converges by simple iteration) on Gauss–Legendre
    nodes, then evaluates the right-hand side at any μ.

    Returns
    -------
    callable
        ``H(mu)`` for ``mu`` in [0, 1].
    """
    x, w = np.polynomial.legendre.leggauss(nodes)
    mu, wt = 0.5 * (x + 1.0), 0.5 * w
    root = math.sqrt(1.0 - omega)
    h = np.ones(nodes)
    for _ in range(100_000):
        integral = ((wt * mu * h)[None, :] / (mu[:, None] + mu[None, :])).sum(axis=1)
        new = 1.0 / (root + 0.5 * omega * integral)
        if np.max(np.abs(new - h)) < 1e-14:
            h = new
            break
        h = new
    else:
        raise RuntimeError(f"H-function iteration did not converge for omega={omega}")

    def H(m: float) -> float:
        return float(1.0 / (root + 0.5 * omega * np.sum(wt * mu * h / (m + mu))))

    H.moment0 = float(np.sum(wt * h))  # ∫₀¹ H dμ, = 2 (1 − √(1 − ω)) / ω exactly
    return H


def semi_infinite_reflectance(omega: float, mu0: float, mu: float, E: float = 1.0) -> float:
    """Radiance reflected by a semi-infinite isotropic medium, all orders of scattering:
    ``L = E ω / (4π) · μ0 / (μ + μ0) · H(μ) H(μ0)`` (Chandrasekhar 1960, §47)."""
    H = chandrasekhar_h(omega)
    return E * omega / (4.0 * math.pi) * mu0 / (mu + mu0) * H(mu) * H(mu0)


def single_scattering_reflected(tau, omega, p, mu0, mu, E=1.0):
    """Once-scattered radiance leaving the lit face of a slab:
    ``E ω p μ0 / (μ + μ0) · (1 − exp(−τ (1/μ + 1/μ0)))``."""
    return E * omega * p * mu0 / (mu + mu0) * -np.expm1(-tau * (1.0 / mu + 1.0 / mu0))


def single_scattering_transmitted(tau, omega, p, mu0, mu, E=1.0):
    """Once-scattered radiance leaving the far face of a slab lit from behind:
    ``E ω p μ0 / (μ − μ0) · (exp(−τ/μ) − exp(−τ/μ0))`` (``E ω p τ/μ · exp(−τ/μ)`` at μ = μ0)."""
    if abs(mu - mu0) < 1e-9:
        return E * omega * p * tau / mu * math.exp(-tau / mu)
    return E * omega * p * mu0 / (mu - mu0) * (math.exp(-tau / mu) - math.exp(-tau / mu0))
