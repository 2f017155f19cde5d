"""The warp as a compiled loop: the intermediate image resampled onto the camera's pixel grid
along the affine map of :func:`ivrom.shearwarp.warp_affine`, the image that
:func:`ivrom.shearwarp.warp` gives (``tests/test_fused.py``) in a few milliseconds instead of
~50 (VolPack's warp is likewise one affine pass)."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ivrom.frames import View, VolumeGeometry
from ivrom.fused.fastmath import LOCK
from ivrom.shearwarp import Factorization, ImagePlane, warp_affine

__all__ = ["warp_fused"]


@njit(parallel=True, cache=True, error_model="numpy")
def _warp(inter, origin, d_col, d_row, out):
    """``out[r, c, ch]``: bilinear ``inter[ch]`` at ``origin + c d_col + r d_row``; 0 outside
    the image, as ``scipy.ndimage.map_coordinates(order=1, mode="constant")`` (no interpolation
    beyond the edges)."""
    height, width, nch = out.shape
    hi, wi = inter.shape[1], inter.shape[2]
    for r in prange(height):
        for c in range(width):
            y = origin[0] + c * d_col[0] + r * d_row[0]
            x = origin[1] + c * d_col[1] + r * d_row[1]
            if not (0.0 <= y <= hi - 1 and 0.0 <= x <= wi - 1):
                for ch in range(nch):
                    out[r, c, ch] = 0.0
                continue
            y0 = min(int(y), hi - 2)
            x0 = min(int(x), wi - 2)
            fy, fx = y - y0, x - x0
            for ch in range(nch):
                top = inter[ch, y0, x0] * (1.0 - fx) + inter[ch, y0, x0 + 1] * fx
                bot = inter[ch, y0 + 1, x0] * (1.0 - fx) + inter[ch, y0 + 1, x0 + 1] * fx
                out[r, c, ch] = top * (1.0 - fy) + bot * fy


def warp_fused(
    intermediate: np.ndarray,
    plane: ImagePlane,
    fac: Factorization,
    geometry: VolumeGeometry,
    view: View,
) -> np.ndarray:
    """:func:`ivrom.shearwarp.warp` at full resolution: ``(C, Hi, Wi)`` → ``(H, W, C)``
    float32."""
    origin, d_col, d_row = warp_affine(plane, fac, geometry, view)
    out = np.empty((view.height, view.width, intermediate.shape[0]), dtype=np.float32)
    inter = np.ascontiguousarray(intermediate, dtype=np.float32)
    with LOCK:
        _warp(inter, origin, d_col, d_row, out)
    return out
