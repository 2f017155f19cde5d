"""Scalar volumes ``v[z, y, x]``: the built-in generators and volume files.

Generators are deterministic functions of the grid shape. Files are read without pickles
(``allow_pickle=False``) and checked: three dimensions, no empty axis, numeric, finite.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache
from pathlib import Path

import numpy as np

from ivrom.budget import check_read
from ivrom.errors import InputError
from ivrom.fingerprint import volume_stamp
from ivrom.formats import check_regular_file, npy_header, npz_member, raw_bytes
from ivrom.frames import check_spacing

__all__ = [
    "GENERATORS",
    "check_regular_file",
    "ct_head",
    "declared_shape",
    "hollow",
    "layers",
    "load_volume",
    "shepp_logan_3d",
    "slab",
    "spheres",
    "volume_spacing",
]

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

    Each ellipsoid is evaluated only inside its bounding box grown by a margin beyond which its
    anti-aliased coverage is exactly zero, in chunks of z-slices so that temporaries stay small;
    the values are those of the whole-grid evaluation, bit for bit (``tests/test_fastpaths.py``).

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
        (zs, ys, xs) = _ellipsoid_box((a, b, c), (x0, y0, z0), p, shape_zyx)
        if zs.start >= zs.stop or ys.start >= ys.stop or xs.start >= xs.stop:
            continue
        xb, yb = x[:, :, xs], y[:, ys, :]
        for z_lo in range(zs.start, zs.stop, _CHUNK_Z):
            zc = slice(z_lo, min(z_lo + _CHUNK_Z, zs.stop))
            xr = (xb - x0) * cos_p + (yb - y0) * sin_p
            yr = -(xb - x0) * sin_p + (yb - y0) * cos_p
            zr = z[zc] - np.float32(z0)
            q = (xr / a) ** 2 + (yr / b) ** 2 + (zr / c) ** 2
            # ∇q in voxel units: unit coordinates span 2 / n per voxel along each axis.
            gx_r, gy_r = 2 * xr / a**2, 2 * yr / b**2
            gx = (gx_r * cos_p - gy_r * sin_p) * (2.0 / nx)
            gy = (gx_r * sin_p + gy_r * cos_p) * (2.0 / ny)
            gz = 2 * zr / c**2 * (2.0 / nz)
            cover = _coverage(q, gx**2 + gy**2 + gz**2).astype(np.float32)
            v[zc, ys, xs] += np.float32(a_int) * cover
    return np.clip(v, 0.0, 1.0) * np.float32(_TWELVE_BIT)


# z-slices per chunk of an ellipsoid's box: bounds the temporaries at 512² slices to ~100 MB.
_CHUNK_Z = 16


def _ellipsoid_box(
    semi: tuple[float, float, float],
    centre: tuple[float, float, float],
    phi: float,
    shape_zyx: tuple[int, int, int],
) -> tuple[slice, slice, slice]:
    """Voxel index ranges ``(z, y, x)`` outside which an ellipsoid's coverage is exactly zero.

    Coverage vanishes where the linearized signed distance ``(1 − q)/|∇q|`` (voxels) is below
    −½. With ``s = √q`` the ellipsoid-normalized radius and ``L`` the smallest semi-axis in
    voxels, ``|∇q| ≤ 2s/L``, so coverage is zero once ``s² − 1 ≥ s/L``, i.e. beyond
    ``s ≈ 1 + 1/(2L)``; a point more than ``m`` voxels outside the axis-aligned box along an
    axis of support ``H`` voxels has ``s ≥ 1 + m/H``. The margin ``m = H/L + 2`` is twice what
    that needs.
    """
    a, b, c = semi
    nz, ny, nx = shape_zyx
    # Support (half-width) of the rotated ellipse along x and y, and of the ellipsoid along z.
    hx = np.hypot(a * np.cos(phi), b * np.sin(phi))
    hy = np.hypot(a * np.sin(phi), b * np.cos(phi))
    half = {"x": (hx, nx, centre[0]), "y": (hy, ny, centre[1]), "z": (c, nz, centre[2])}
    l_min = min(a * nx / 2, b * ny / 2, c * nz / 2, a * ny / 2, b * nx / 2)
    out = {}
    for axis, (h, n, c0) in half.items():
        h_vox = h * n / 2
        m = h_vox / max(l_min, 1e-6) + 2.0
        # Unit coordinate u ↔ voxel index (u + 1) n / 2 − ½.
        lo = (c0 - h + 1.0) * n / 2 - 0.5 - m
        hi = (c0 + h + 1.0) * n / 2 - 0.5 + m
        out[axis] = slice(int(np.clip(np.floor(lo), 0, n)), int(np.clip(np.ceil(hi) + 1, 0, n)))
    return out["z"], out["y"], out["x"]


def slab(shape_zyx: tuple[int, int, int]) -> np.ndarray:
    """A homogeneous box filling the grid: every voxel 1 (closed-form checks)."""
    return np.ones(shape_zyx, dtype=np.float32)


def hollow(shape_zyx: tuple[int, int, int]) -> np.ndarray:
    """An asymmetric ellipsoidal shell (value 0.5) around an off-centre dense ball (value 1),
    edges anti-aliased over one voxel.

    Nothing touches the grid's border, and no mirror or axis swap maps it onto itself, so a
    registration error between two renderers shows as a shift or a flip.
    """
    z, y, x = _unit_grid(shape_zyx)
    nz, ny, nx = shape_zyx

    def inside(cx, cy, cz, ax, ay, az):
        dx, dy, dz = (x - cx) / ax, (y - cy) / ay, (z - cz) / az
        q = dx**2 + dy**2 + dz**2
        g2 = (2 * dx / ax * 2 / nx) ** 2 + (2 * dy / ay * 2 / ny) ** 2 + (2 * dz / az * 2 / nz) ** 2
        return _coverage(q, g2)

    outer = inside(-0.08, 0.05, 0.0, 0.80, 0.70, 0.62)
    inner = inside(-0.08, 0.05, 0.0, 0.58, 0.48, 0.40)
    ball = inside(0.22, -0.15, 0.1, 0.22, 0.22, 0.22)
    shell = np.clip(outer - inner, 0.0, 1.0)
    return (0.5 * shell * (1.0 - ball) + 1.0 * ball).astype(np.float32)


def spheres(shape_zyx: tuple[int, int, int]) -> np.ndarray:
    """Two overlapping balls of different material, value 0.5 (left) and 1 (right; the right
    one wins where they overlap), edges anti-aliased over one voxel.

    Two materials, an interface between them and faces that cut any slicing obliquely: a scene
    on which neither the shadow term's grid nor the model's lengths are exact.
    """
    z, y, x = _unit_grid(shape_zyx)
    nz, ny, nx = shape_zyx

    def inside(cx, cy, cz, r):
        dx, dy, dz = (x - cx) / r, (y - cy) / r, (z - cz) / r
        q = dx**2 + dy**2 + dz**2
        g2 = (2 * dx / r * 2 / nx) ** 2 + (2 * dy / r * 2 / ny) ** 2 + (2 * dz / r * 2 / nz) ** 2
        return _coverage(q, g2)

    left = inside(-0.3, 0.05, 0.0, 0.55)
    right = inside(0.32, -0.05, 0.05, 0.5)
    return (0.5 * left * (1.0 - right) + 1.0 * right).astype(np.float32)


#: ``layers``: the layers' values from ``y`` = 0 up, each a quarter of the height: dense, soft,
#: dense, soft; a camera at α = −90° (rays travel −y, as the phantom's) sees a soft layer first.
_LAYERS = (1.0, 0.5, 1.0, 0.5)


def layers(shape_zyx: tuple[int, int, int]) -> np.ndarray:
    """A box filling the grid in four horizontal layers along ``y`` of alternating dense (value
    1) and soft (value 0.5) medium, the first dense at ``y`` = 0; a boundary that falls inside a
    voxel gives it the mixture of the two (a quarter of the height not a whole number of voxels).

    A layered medium (skin over tissue, cloud over fog): light that crosses a dense layer reaches
    the soft one below it diffused, so a model's attenuation length shows in the lower layers.

    Returns
    -------
    ndarray, shape ``shape_zyx``, float32
        Values 0.5 and 1 (mixtures of the two in a boundary voxel).
    """
    ny = shape_zyx[1]
    # The fraction of each voxel row [j, j + 1) inside each layer [k ny/4, (k + 1) ny/4).
    edges = np.arange(len(_LAYERS) + 1) * ny / len(_LAYERS)
    rows = np.arange(ny, dtype=np.float64)
    profile = np.zeros(ny)
    for k, value in enumerate(_LAYERS):
        overlap = np.clip(np.minimum(rows + 1, edges[k + 1]) - np.maximum(rows, edges[k]), 0, 1)
        profile += value * overlap
    return np.broadcast_to(profile.astype(np.float32)[None, :, None], shape_zyx).copy()


#: ``ct_head``: the phantom's intensities (0 air, 0.2 soft tissue, 0.3 lesions, 1 skull) →
#: Hounsfield units, piecewise linear: air −1000 HU, soft tissue +40 HU (water-like brain),
#: skull +1000 HU (cortical bone's order), so that the CT presets classify it as a CT head.
_CT_INTENSITY = (0.0, 0.2, 1.0)
_CT_HU = (-1000.0, 40.0, 1000.0)


def ct_head(shape_zyx: tuple[int, int, int]) -> np.ndarray:
    """The Shepp–Logan head of :func:`shepp_logan_3d` in Hounsfield units: a synthetic CT for the
    ``ct-*`` presets (:mod:`ivrom.presets`).

    Returns
    -------
    ndarray, shape ``shape_zyx``, float32
        HU in [−1000, 1000]: air −1000, soft tissue +40, lesions +160, skull +1000.
    """
    intensity = shepp_logan_3d(shape_zyx) / np.float32(_TWELVE_BIT)
    return np.interp(intensity, _CT_INTENSITY, _CT_HU).astype(np.float32)


GENERATORS: dict[str, Callable[[tuple[int, int, int]], np.ndarray]] = {
    "phantom": shepp_logan_3d,
    "slab": slab,
    "hollow": hollow,
    "spheres": spheres,
    "layers": layers,
    "ct_head": ct_head,
}


def _check(v: np.ndarray, where: str) -> np.ndarray:
    if np.issubdtype(v.dtype, np.complexfloating):
        raise InputError(f"{where}: complex-valued volume (a scalar field is real); refused")
    if v.dtype == object or not (
        np.issubdtype(v.dtype, np.number) or np.issubdtype(v.dtype, np.bool_)
    ):
        raise InputError(f"{where}: volume must be numeric, got dtype {v.dtype}")
    if v.ndim != 3:
        raise InputError(f"{where}: volume must be 3-D [z, y, x], got shape {list(v.shape)}")
    if 0 in v.shape:
        raise InputError(f"{where}: volume has a zero-length axis, shape {list(v.shape)}")
    # One layout for the kernels, whatever the file's (Fortran order, big-endian, float64,
    # integers): each other layout would compile kernels of its own (about a minute each).
    v = np.ascontiguousarray(v, dtype=np.float32)
    bad = int(np.count_nonzero(~np.isfinite(v)))
    if bad:
        raise InputError(f"{where}: volume has {bad} NaN/Inf voxels")
    return v


def _read_file(
    path: Path, dtype: str = "", shape: tuple[int, int, int] = (0, 0, 0)
) -> tuple[np.ndarray, tuple[float, float, float] | None]:
    """The file's array ``[z, y, x]`` (checked, float32) and its spacing (``None``: not given)."""
    from ivrom import formats

    where = f"volume file {path}"
    if path.is_dir():
        data, spacing = formats.read_dicom_series(path)
        return _check(np.asarray(data), f"DICOM directory {path}"), spacing
    check_regular_file(path, where)
    name = path.name.lower()
    suffix = path.suffix.lower()
    spacing = None
    try:
        if name.endswith((".nii", ".nii.gz")):
            data, spacing = formats.read_nifti(path)
        elif suffix in (".nrrd", ".nhdr"):
            data, spacing = formats.read_nrrd(path)
        elif suffix == ".raw":
            data, spacing = formats.read_raw(path, dtype, shape)
        elif suffix == ".npy":
            with open(path, "rb") as f:
                check_read(where, *npy_header(f, where))
            formats.volume_extents(path)
            # Memory-mapped; classification still makes its float32 tables in memory.
            data = np.load(path, allow_pickle=False, mmap_mode="r")
        elif suffix == ".npz":
            # The member's header, before it is inflated.
            key, member_shape, itemsize = npz_member(path)
            check_read(where, member_shape, itemsize)
            formats.volume_extents(path)
            with np.load(path, allow_pickle=False) as z:
                data = z[key]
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
    return _check(np.asarray(data), where), spacing


def declared_shape(scene) -> tuple[int, ...]:
    """The shape the scene's volume will have, from a generator's ``volume.shape`` or the file's
    header alone (nothing inflated or read beyond it): the budget's voxels. A file's axes are in
    its own order (only their product is used)."""
    from ivrom import formats

    path = scene.volume_path()
    if path is None:
        return tuple(scene.volume.shape)
    where = f"volume file {path}"
    if path.is_dir():
        return formats.dicom_header(path)[0]
    check_regular_file(path, where)
    name, suffix = path.name.lower(), path.suffix.lower()
    if name.endswith((".nii", ".nii.gz")):
        return formats.nifti_header(path)[0]
    if suffix in (".nrrd", ".nhdr"):
        return formats.nrrd_header(path)[0]
    if suffix == ".npy":
        with open(path, "rb") as f:
            return npy_header(f, where)[0]
    if suffix == ".npz":
        return npz_member(path)[1]
    # .raw: volume.shape (read_raw checks it against the file's size).
    return tuple(scene.volume.shape)


@lru_cache(maxsize=8)
def _cached(
    source: str, shape: tuple[int, int, int], stamp: tuple[tuple[int, ...], ...], dtype: str = ""
) -> tuple[np.ndarray, tuple[float, float, float] | None]:
    spacing = None
    if source in GENERATORS:
        v = GENERATORS[source](shape)
    else:
        v, spacing = _read_file(Path(source), dtype, shape)
    if v.flags.writeable:
        v.setflags(write=False)
    return v, spacing


def _loaded(scene) -> tuple[np.ndarray, tuple[float, float, float] | None]:
    path = scene.volume_path()
    if path is None:
        return _cached(scene.volume.source, tuple(scene.volume.shape), ())
    raw = path.suffix.lower() == ".raw"
    stamp = volume_stamp(path, raw_bytes(scene.volume.dtype, scene.volume.shape) if raw else None)
    shape = tuple(scene.volume.shape) if raw else (0, 0, 0)
    return _cached(str(path), shape, stamp, (scene.volume.dtype or "") if raw else "")


def load_volume(scene) -> np.ndarray:
    """The scene's scalar volume, read-only, shape ``[z, y, x]``, float32.

    Generated or read once and cached; a file is read again when any file it is read from
    changes (:func:`ivrom.fingerprint.volume_stamp`: inode, size, modification and
    status-change times, of a detached NRRD's data file and every DICOM slice too).
    """
    return _loaded(scene)[0]


def volume_spacing(scene) -> tuple[float, float, float]:
    """The voxel spacing ``[z, y, x]``: the scene's ``volume.spacing`` if set, else the file's
    (NIfTI pixdim, NRRD space directions/spacings, DICOM PixelSpacing and slice positions),
    else 1 per axis. The one place spacing is resolved.

    Raises
    ------
    InputError
        The file's spacing is not finite or outside the scene's range
        (:func:`ivrom.frames.check_spacing`).
    """

    if scene.volume.spacing is not None:
        return tuple(scene.volume.spacing)
    if scene.volume_path() is None:
        return (1.0, 1.0, 1.0)
    spacing = _loaded(scene)[1]
    if spacing is None:
        return (1.0, 1.0, 1.0)
    # The file's numbers obey the scene's rule: a huge pixdim would make a black image.
    return check_spacing(
        spacing,
        f"volume file {scene.volume_path()}: its voxel spacing (set volume.spacing to override)",
    )
