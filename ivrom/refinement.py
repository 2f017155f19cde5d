"""One knob that refines every discretization of IVROM together: ``ivrom.refine = m``.

IVROM's error against the path-traced reference mixes the optical model's error with the
Shear-Warp's discretization: slabs one voxel thick, one intermediate pixel per voxel column, a
warp that point-samples it, light buffers and light volumes on the voxel grid. At level ``m``:

- the medium is resampled ``m×`` finer per axis on the continuous field Mitsuba interpolates:
  σ_t and the albedo are classified per voxel, then interpolated trilinearly with clamping at the
  box faces (docs/design.md §4), and air beyond; the scalar values, which set
  eq. (8)'s gradient weight and ``w_I``, are resampled the same way;
- slabs are ``1/m`` as thick (``sample_spacing`` stays in voxels, now of the fine grid);
- the intermediate image, the light buffer and the light volume follow the fine grid;
- the image is rendered on an ``m×`` finer pixel grid and box-filtered ``m × m`` into each
  output pixel, as Mitsuba's box reconstruction filter averages over the pixel's square.

Cost: about ``m³`` (``m³`` voxels; ``m²`` pixels per slab and ``m`` times the slabs) and ``m³``
the memory of the classified layouts. Level 1 is the renderer as it is. Refined levels render
with the NumPy engine, which composites pre-classified layouts; the fused engine classifies in
its loops from the scalar values, and classifying interpolated values is not the field Mitsuba
interpolates. The indirect buffer's six-value mean (eq. 20) is one pixel wide in the slice
frame, so refining narrows its blur: for the indirect term the levels change the model too.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MAX_REFINE", "block_mean", "refine_field"]

#: Largest level: ``m³`` the voxels (a 64³ volume at 8 is 134 M voxels, ~4 GB of layouts).
MAX_REFINE = 8


def _axis_weights(n: int, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lower neighbour, upper neighbour and the upper weight of fine sample ``f`` of ``m·n``
    along an axis of ``n`` voxels: its coarse index coordinate ``(f + ½)/m − ½``, clamped to
    ``[0, n − 1]`` (the clamped trilinear lookup of a grid whose box is the voxels' box)."""
    u = np.clip((np.arange(n * m) + 0.5) / m - 0.5, 0.0, n - 1)
    lo = np.floor(u).astype(np.intp)
    hi = np.minimum(lo + 1, n - 1)
    return lo, hi, (u - lo).astype(np.float32)


def refine_field(a: np.ndarray, m: int) -> np.ndarray:
    """Resample a voxel field ``m×`` finer per axis, trilinearly with clamping.

    Voxel ``(k, j, i)`` of the result has its centre at ``(i + ½)/m`` coarse voxels from the box's
    corner (likewise ``j``, ``k``), so the fine grid fills the same box; the value there is the
    coarse grid's clamped trilinear interpolation, separably per axis.

    Parameters
    ----------
    a : ndarray, shape (nz, ny, nx) or (nz, ny, nx, C)
    m : int
        Refinement, ≥ 1.

    Returns
    -------
    ndarray, shape (m·nz, m·ny, m·nx[, C]), float32
    """
    out = np.asarray(a, dtype=np.float32)
    if m == 1:
        return out
    for axis in range(3):
        lo, hi, w = _axis_weights(out.shape[axis], m)
        shape = [1] * out.ndim
        shape[axis] = w.size
        w = w.reshape(shape)
        low = np.take(out, lo, axis=axis)
        out = low + (np.take(out, hi, axis=axis) - low) * w
    return out


def block_mean(image: np.ndarray, m: int) -> np.ndarray:
    """Mean of each ``m × m`` block of an ``(m·H, m·W, C)`` image: the box filter of an output
    pixel over the fine samples inside it. Returns ``(H, W, C)`` float32."""
    if m == 1:
        return image
    h, w = image.shape[0] // m, image.shape[1] // m
    blocks = image.reshape(h, m, w, m, *image.shape[2:]).astype(np.float64)
    return blocks.mean(axis=(1, 3)).astype(np.float32)
