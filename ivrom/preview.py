"""sRGB previews of physical radiance images.

Exposure: a radiance ``L`` is shown as ``L / L_white · 2^stops``, where ``L_white = max(E) p(θ)``
is what an opaque white emitter lit by the light would give (docs/design.md §2's ``L_g``). So 1
means "as bright as a white opaque surface", whatever the irradiance or phase function, and images
of the same scene share one exposure. The result is encoded with colour-science's sRGB transfer
function (IEC 61966-2-1), clipped to [0, 1] and written as 8-bit PNG.
"""

from __future__ import annotations

from pathlib import Path

import colour
import numpy as np

from ivrom.atomic import atomic_path
from ivrom.phase import cos_scattering_angle, phase_value

__all__ = ["to_srgb8", "white_radiance", "write_png"]


def white_radiance(scene) -> float:
    """``max(E) p(θ)``: the radiance of an opaque white emitter lit by the scene's light."""
    geometry = scene.geometry()
    d_v = scene.view(geometry).d_v
    p = phase_value(
        scene.phase.type, scene.phase.g, cos_scattering_angle(scene.light_direction, d_v)
    )
    return float(max(scene.light.irradiance)) * p or 1.0


def to_srgb8(image: np.ndarray, white: float, stops: float = 0.0) -> np.ndarray:
    """Linear radiance (H, W, 3) → 8-bit sRGB (H, W, 3) at the exposure described above."""
    x = np.clip(np.asarray(image, dtype=np.float64) / white * 2.0**stops, 0.0, 1.0)
    encoded = colour.cctf_encoding(x, function="sRGB")
    return np.round(np.clip(encoded, 0.0, 1.0) * 255.0).astype(np.uint8)


def write_png(path: str | Path, image: np.ndarray, white: float, stops: float = 0.0) -> None:
    """Write the preview atomically."""
    import matplotlib.image

    rgb = to_srgb8(image, white, stops)
    with atomic_path(path) as tmp:
        matplotlib.image.imsave(tmp, rgb, format="png")
