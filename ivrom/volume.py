"""Scalar volumes ``v[z, y, x]``: the built-in generators and volume files.

Generators are deterministic functions of the grid shape. Files are read without pickles
(``allow_pickle=False``) and checked: three dimensions, no empty axis, numeric, finite.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache
from pathlib import Path

import numpy as np

from ivrom.errors import InputError

__all__ = ["GENERATORS", "hollow", "load_volume", "shepp_logan_3d", "slab"]

# Kak & Slaney's 3-D Shepp–Logan head, with Toft's higher-contrast intensities ("modified"):
# (A, a, b, c, x0, y0, z0, phi_deg) per ellipsoid, in the phantom's [-1, 1]^3 box, rotated by
# phi about z. Intensities add; the skull's 1.0 minus the brain's 0.8 leaves soft tissue at 0.2.
_SHEPP_LOGAN = (
    (1.0, 0.6900, 0.920, 0.810, 0.0, 0.0, 0.0, 0.0),
    (-0.8, 0.6624, 0.874, 0.780, 0.0, -0.0184, 0.0, 0.0),
    (-0.2, 0.1100, 0.310, 0.220, 0.22, 0.0, 0.0, -18.0),
    (-0.2, 0.1600, 0.410, 0.280, -0.22, 0.0, 0.0, 18.0),
    (0.1, 0.2100, 0.250, 0.410, 0.0, 0.35, -0.15, 0.0),
    (0.1, 0.0460, 0.046, 0.050, 0.0, 0.1, 0.25, 0.0),
    (0.1, 0.0460, 0.046, 0.050, 0.0, -0.1, 0.25, 0.0),
    (0.1, 0.0460, 0.023, 0.050, -0.08, -0.605, 0.0, 0.0),
    (0.1, 0.0230, 0.023, 0.020, 0.0, -0.606, 0.0, 0.0),
    (0.1, 0.0230, 0.046, 0.020, 0.06, -0.605, 0.0, 0.0),
)

_TWELVE_BIT = 4095.0


def _unit_grid(shape_zyx: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Voxel-centre coordinates in [-1, 1] per axis, broadcastable ``[z, y, x]``."""
    nz, ny, nx = shape_zyx
    z = ((np.arange(nz) + 0.5) / nz * 2 - 1).astype(np.float32)[:, None, None]
    y = ((np.arange(ny) + 0.5) / ny * 2 - 1).astype(np.float32)[None, :, None]
    x = ((np.arange(nx) + 0.5) / nx * 2 - 1).astype(np.float32)[None, None, :]
    return z, y, x


def _coverage(q: np.ndarray, grad_sq: np.ndarray) -> np.ndarray:
    """Fraction of a voxel inside the surface ``q = 1``, from the signed distance
    ``(1 − q) / |∇q|`` in voxels: anti-aliased edges, so gradients see surfaces, not stairs."""
    dist = (1.0 - q) / np.sqrt(np.maximum(grad_sq, 1e-12))
    return np.clip(dist + 0.5, 0.0, 1.0)


def shepp_logan_3d(shape_zyx: tuple[int, int, int]) -> np.ndarray:
    """3-D Shepp–Logan head phantom in 12-bit-style values, edges anti-aliased over one voxel.

    Returns
    -------
    ndarray, shape ``shape_zyx``, float32
        Values in [0, 4095]: air 0, soft tissue ≈ 819, small lesions ≈ 1228, skull 4095.
    """
    z, y, x = _unit_grid(shape_zyx)
    nz, ny, nx = shape_zyx
    v = np.zeros(shape_zyx, dtype=np.float32)
    for a_int, a, b, c, x0, y0, z0, phi in _SHEPP_LOGAN:
        p = np.deg2rad(phi)
        cos_p, sin_p = np.float32(np.cos(p)), np.float32(np.sin(p))
        xr = (x - x0) * cos_p + (y - y0) * sin_p
        yr = -(x - x0) * sin_p + (y - y0) * cos_p
        zr = z - np.float32(z0)
        q = (xr / a) ** 2 + (yr / b) ** 2 + (zr / c) ** 2
        # ∇q in voxel units: unit coordinates span 2 / n per voxel along each axis.
        gx_r, gy_r = 2 * xr / a**2, 2 * yr / b**2
        gx = (gx_r * cos_p - gy_r * sin_p) * (2.0 / nx)
        gy = (gx_r * sin_p + gy_r * cos_p) * (2.0 / ny)
        gz = 2 * zr / c**2 * (2.0 / nz)
        v += np.float32(a_int) * _coverage(q, gx**2 + gy**2 + gz**2).astype(np.float32)
    return np.clip(v, 0.0, 1.0) * np.float32(_TWELVE_BIT)


def slab(shape_zyx: tuple[int, int, int]) -> np.ndarray:
    """A homogeneous box filling the grid: every voxel 1 (closed-form checks)."""
    return np.ones(shape_zyx, dtype=np.float32)


def hollow(shape_zyx: tuple[int, int, int]) -> np.ndarray:
    """An asymmetric ellipsoidal shell (value 1) around an off-centre inner ball (value 0.5).

    Nothing touches the grid's border, and no mirror or axis swap maps it onto itself, so a
    registration error between two renderers shows as a shift or a flip.
    """
    z, y, x = _unit_grid(shape_zyx)
    r_outer = ((x + 0.08) / 0.80) ** 2 + ((y - 0.05) / 0.70) ** 2 + (z / 0.62) ** 2
    r_inner = ((x + 0.08) / 0.62) ** 2 + ((y - 0.05) / 0.52) ** 2 + (z / 0.44) ** 2
    shell = (r_outer <= 1.0) & (r_inner > 1.0)
    ball = ((x - 0.22) ** 2 + (y + 0.15) ** 2 + (z - 0.1) ** 2) <= 0.22**2
    v = np.zeros(shape_zyx, dtype=np.float32)
    v[shell] = 1.0
    v[ball] = 0.5
    return v


GENERATORS: dict[str, Callable[[tuple[int, int, int]], np.ndarray]] = {
    "phantom": shepp_logan_3d,
    "slab": slab,
    "hollow": hollow,
}


def _check(v: np.ndarray, where: str) -> np.ndarray:
    if v.dtype == object or not (
        np.issubdtype(v.dtype, np.number) or np.issubdtype(v.dtype, np.bool_)
    ):
        raise InputError(f"{where}: volume must be numeric, got dtype {v.dtype}")
    if v.ndim != 3:
        raise InputError(f"{where}: volume must be 3-D [z, y, x], got shape {list(v.shape)}")
    if 0 in v.shape:
        raise InputError(f"{where}: volume has a zero-length axis, shape {list(v.shape)}")
    v = v.astype(np.float32, copy=False)
    bad = int(np.count_nonzero(~np.isfinite(v)))
    if bad:
        raise InputError(f"{where}: volume has {bad} NaN/Inf voxels")
    return v


def _read_file(path: Path) -> np.ndarray:
    where = f"volume file {path}"
    if path.is_dir():
        raise InputError(f"{where}: is a directory, expected a file")
    if not path.exists():
        raise InputError(f"{where}: no such file")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            with open(path, "rb") as f:
                if f.read(6) != b"\x93NUMPY":
                    raise InputError(f"{where}: unreadable: not a NumPy .npy file")
            data = np.load(path, allow_pickle=False)
        elif suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                keys = list(z.keys())
                if "volume" in keys:
                    data = z["volume"]
                elif len(keys) == 1:
                    data = z[keys[0]]
                else:
                    raise InputError(f"{where}: .npz holds {len(keys)} arrays; name one 'volume'")
        else:
            raise InputError(f"{where}: unsupported volume format {suffix or '(none)'}")
    except InputError:
        raise
    except ValueError as e:
        if "object arrays" in str(e).lower():
            raise InputError(f"{where}: holds Python objects (pickles are refused)") from None
        raise InputError(f"{where}: unreadable: {e}") from None
    except (OSError, EOFError) as e:
        raise InputError(f"{where}: unreadable: {getattr(e, 'strerror', None) or e}") from None
    except Exception as e:  # zipfile.BadZipFile and friends: still the file's fault
        raise InputError(f"{where}: unreadable: {e}") from None
    return _check(np.asarray(data), where)


@lru_cache(maxsize=8)
def _cached(source: str, shape: tuple[int, int, int], stamp: tuple[float, int]) -> np.ndarray:
    if source in GENERATORS:
        v = GENERATORS[source](shape)
    else:
        v = _read_file(Path(source))
    v.setflags(write=False)
    return v


def load_volume(scene) -> np.ndarray:
    """The scene's scalar volume, read-only, shape ``[z, y, x]``, float32.

    Generated or read once and cached (a file is re-read when its size or mtime change).
    """
    path = scene.volume_path()
    if path is None:
        return _cached(scene.volume.source, tuple(scene.volume.shape), (0.0, 0))
    try:
        st = path.stat()
        stamp = (st.st_mtime, st.st_size)
    except OSError:
        stamp = (0.0, -1)
    return _cached(str(path), (0, 0, 0), stamp)
