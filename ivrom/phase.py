"""Phase functions at the image's one scattering angle (docs/design.md §2)."""

from __future__ import annotations

import numpy as np

__all__ = ["cos_scattering_angle", "phase_value"]


def cos_scattering_angle(d_l: np.ndarray, d_v: np.ndarray) -> float:
    """cos θ between the light's travel direction and the direction towards the camera.

    ``cos θ = d_l · (−d_v)``: 1 for light from straight behind the medium (forward scattering
    into the camera), −1 for a headlight (back-scattering).
    """
    return float(np.dot(d_l, -np.asarray(d_v)))


def phase_value(phase_type: str, g: float, cos_theta: float) -> float:
    """Phase function value, 1 / steradian.

    Isotropic: ``1 / (4π)``. Henyey–Greenstein (Henyey & Greenstein 1941), the form Mitsuba's
    ``hg`` evaluates: ``(1 − g²) / (4π (1 + g² − 2 g cos θ)^{3/2})``.
    """
    if phase_type == "isotropic":
        return float(1.0 / (4.0 * np.pi))
    if phase_type == "hg":
        return float((1.0 - g * g) / (4.0 * np.pi * (1.0 + g * g - 2.0 * g * cos_theta) ** 1.5))
    raise ValueError(f"unknown phase function {phase_type!r}")
