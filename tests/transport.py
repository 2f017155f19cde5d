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

# The H-function law and the finite slab's adding–doubling live with the tracking study's
# closed-form row, which uses the former, and the white-slab study, which uses both.
from experiments.checks.slab_law import (
    chandrasekhar_h,
    finite_slab,
    finite_slab_reflectance,
    semi_infinite_reflectance,
)

__all__ = [
    "chandrasekhar_h",
    "finite_slab",
    "finite_slab_reflectance",
    "semi_infinite_reflectance",
    "single_scattering_reflected",
    "single_scattering_transmitted",
]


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
