"""Readers for medical volume files: NIfTI, NRRD, DICOM series and raw, all to ``v[z, y, x]``.

Each reader returns ``(array, spacing_zyx)``; ``spacing_zyx`` is the file's voxel spacing (its
own units, mm for medical data) or ``None`` when the file does not say. Orientation rules (the
project's world axes are x right, y up, z towards the default viewer):

- NIfTI: reoriented with :func:`nibabel.as_closest_canonical` to RAS+, so the file's
  R(ight), A(nterior), S(uperior) axes become world x, y, z; the data array ``[i, j, k]`` is
  transposed to ``[k, j, i]``. Oblique affines are snapped to the closest axes (no resampling).
- NRRD: read with ``index_order='C'``, so the fastest file axis is x: ``[z, y, x]`` as stored;
  no reorientation by ``space directions`` (only their lengths give the spacing).
- DICOM series: slices sorted by ascending ``ImagePositionPatient · n`` with
  ``n = row cosines × column cosines`` (z index 0 is the lowest position); within a slice,
  columns → x and rows → y *flipped*, so that the image's top row (DICOM row 0) is at +y, upright
  as a viewer on the display sees it. Values are ``pixel · RescaleSlope + RescaleIntercept``
  (Hounsfield units for CT).
- raw: ``volume.dtype`` and ``volume.shape`` ``[z, y, x]``, C order (x fastest), memory-mapped.

Every byte a reader reads is budgeted from the headers first (docs/stress.md, "The budget"): a
file may hold at most what its header declares plus :data:`SLACK_BYTES` (and, compressed, the
compressor's worst-case overhead), so that neither the reader nor the fingerprint
(:mod:`ivrom.fingerprint`) reads a padded or sparse tail; a detached data file must be a regular
file; NRRD's ``line skip`` and ``byte skip`` must lie inside it; a DICOM folder's candidates are
the regular files that begin as DICOM files do (:func:`dicom_candidates`), others are never
opened beyond their first bytes.
"""

from __future__ import annotations

import io
import math
import os
import stat
from pathlib import Path

import numpy as np

from ivrom.budget import check_read
from ivrom.errors import InputError

__all__ = [
    "SLACK_BYTES",
    "check_regular_file",
    "dicom_candidates",
    "dicom_header",
    "nifti_header",
    "nrrd_header",
    "read_dicom_series",
    "read_nifti",
    "read_nrrd",
    "read_raw",
    "volume_extents",
]

#: A declared array: its shape (the file's own axis order) and the bytes of one stored value.
Declared = tuple[tuple[int, ...], int]

Spacing = tuple[float, float, float] | None


#: Bytes a volume file may hold beyond what its header declares (a header's own size, a
#: container's directory): a larger file is refused before anything reads it.
SLACK_BYTES = 1 << 20
#: A DICOM file's bytes beyond its pixels: the preamble, the meta and data elements (vendors'
#: private tags reach a few MB).
DICOM_SLACK_BYTES = 4 << 20
#: The bytes of a DICOM candidate its header pass reads: the elements up to the image's size
#: (group 0028) come within a few KB; a file of junk costs at most this much parsing.
DICOM_HEADER_BYTES = 1 << 18
#: Compressed data may exceed its raw size by the compressor's worst case: deflate and bzip2
#: add well under 1 % to incompressible data.
COMPRESSED_OVERHEAD = 0.01
#: A text-encoded value: sign, 17 significant digits, exponent and a separator.
TEXT_BYTES_PER_VALUE = 32
_DICM_OFFSET = 128


def check_regular_file(path: Path, where: str) -> None:
    """Refuse anything but an existing regular file before opening it: a FIFO would block the
    open forever, a device would be read without end.

    Raises
    ------
    InputError
    """
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise InputError(f"{where}: no such file") from None
    except OSError as e:
        raise InputError(f"{where}: {e.strerror or e}") from None
    if stat.S_ISDIR(mode):
        raise InputError(f"{where}: is a directory")
    if not stat.S_ISREG(mode):
        kind = "a FIFO" if stat.S_ISFIFO(mode) else "a device or socket"
        raise InputError(f"{where}: is {kind}, not a regular file; refused")


def _check_size(path: Path, where: str, limit: int) -> int:
    """The size of the regular file ``path``, refused above ``limit`` bytes."""
    check_regular_file(path, where)
    size = os.stat(path).st_size
    if size > limit:
        raise InputError(
            f"{where}: {size} bytes, more than the {limit} its header allows (padded, sparse or "
            "another volume's file); refused before reading"
        )
    return size


def _spacing(s) -> Spacing:
    """A file's spacing as it says it: ``None`` where it gives no spacing (too few values, or
    zeros: NIfTI's "unset"); a non-finite or huge value is kept for
    :func:`ivrom.frames.check_spacing` to refuse where it is used."""
    s = tuple(float(x) for x in s)
    if len(s) != 3 or (all(np.isfinite(x) for x in s) and not all(x > 0 for x in s)):
        return None
    return s  # type: ignore[return-value]


def _squeeze_to_3d(data, where: str):
    while data.ndim > 3 and data.shape[-1] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise InputError(f"{where}: volume must be 3-D, got shape {list(data.shape)}")
    return data


def _complex(kind: str, where: str) -> None:
    if kind == "c":
        raise InputError(f"{where}: complex-valued volume (a scalar field is real); refused")


def nifti_header(path: Path) -> Declared:
    """A NIfTI file's declared shape and bytes per value after scaling, from its header alone
    (a ``.nii.gz`` is not inflated beyond it)."""
    import nibabel as nib

    where = f"volume file {path}"
    try:
        img = nib.load(str(path))
        dtype = np.dtype(img.get_data_dtype())
        shape = tuple(int(n) for n in img.shape)
        slope, inter = getattr(img.dataobj, "slope", 1.0), getattr(img.dataobj, "inter", 0.0)
    except Exception as e:
        raise InputError(f"{where}: unreadable NIfTI: {e}") from None
    _complex(dtype.kind, where)
    scaled = not (slope in (1.0, None) and inter in (0.0, None))
    return shape, max(dtype.itemsize, 8 if scaled else 0)


def _nifti_limit(path: Path) -> int:
    """The most bytes a NIfTI file may hold: its header, extensions and declared voxels."""
    import nibabel as nib

    where = f"volume file {path}"
    try:
        img = nib.load(str(path))
        stored = math.prod(int(n) for n in img.shape) * np.dtype(img.get_data_dtype()).itemsize
        offset = int(img.header.get("vox_offset", 0) or 0)
    except Exception as e:
        raise InputError(f"{where}: unreadable NIfTI: {e}") from None
    declared = max(offset, 0) + stored
    if path.name.lower().endswith(".gz"):
        declared += math.ceil(declared * COMPRESSED_OVERHEAD)
    return declared + SLACK_BYTES


def read_nifti(path: Path) -> tuple[np.ndarray, Spacing]:
    """NIfTI-1/2 ``.nii`` or ``.nii.gz``, reoriented to RAS+ and transposed to ``[z, y, x]``."""
    import nibabel as nib

    where = f"volume file {path}"
    shape, itemsize = nifti_header(path)
    check_read(where, shape, itemsize)
    volume_extents(path)
    try:
        img = nib.load(str(path))
        img = nib.as_closest_canonical(img)
        # Uncompressed files without scaling stay memory-mapped; scaling makes a float copy.
        data = np.asanyarray(img.dataobj)
        zooms = img.header.get_zooms()[:3]
    except InputError:
        raise
    except Exception as e:
        raise InputError(f"{where}: unreadable NIfTI: {e}") from None
    data = _squeeze_to_3d(data, where)
    return data.transpose(2, 1, 0), _spacing(zooms[::-1])


def nrrd_header(path: Path) -> Declared:
    """An NRRD file's declared ``sizes`` and bytes per value, from its header alone."""
    import nrrd

    where = f"volume file {path}"
    try:
        header = nrrd.read_header(str(path))
        shape = tuple(int(n) for n in header["sizes"])
        dtype = np.dtype(nrrd.reader._determine_datatype(header))
    except Exception as e:
        raise InputError(f"{where}: unreadable NRRD: {e}") from None
    if any(n < 0 for n in shape):
        raise InputError(f"{where}: unreadable NRRD: negative sizes {list(shape)}")
    return shape, dtype.itemsize


def _nrrd_extents(path: Path) -> list[tuple[Path, int]]:
    """The NRRD header and its detached data file, if any, each with its size, checked: regular
    files, within what the header declares, ``line skip`` and ``byte skip`` inside the data.

    Raises
    ------
    InputError
    """
    import nrrd

    where = f"volume file {path}"
    shape, itemsize = nrrd_header(path)
    header = nrrd.read_header(str(path))
    values = math.prod(shape)
    encoding = str(header.get("encoding", "raw")).lower()
    if encoding in ("ascii", "text", "txt"):
        data = values * TEXT_BYTES_PER_VALUE
    else:
        data = values * itemsize
        if encoding != "raw":
            data += math.ceil(data * COMPRESSED_OVERHEAD)
    try:
        line_skip = int(header.get("line skip", header.get("lineskip", 0)))
        byte_skip = int(header.get("byte skip", header.get("byteskip", 0)))
    except (TypeError, ValueError):
        raise InputError(f"{where}: unreadable NRRD: line skip / byte skip not integers") from None
    name = header.get("data file", header.get("datafile"))
    limit = data + max(byte_skip, 0) + line_skip + SLACK_BYTES
    if isinstance(name, str) and name:
        data_path = Path(name) if Path(name).is_absolute() else path.parent / name
        out = [(path, _check_size(path, where, SLACK_BYTES))]
        out.append((data_path, _check_size(data_path, f"{where}: data file {name}", limit)))
    else:
        out = [(path, _check_size(path, where, limit))]
    size = out[-1][1]
    # Each skipped line is at least one byte: more lines than bytes would be read one by one.
    for key, n in (("line skip", line_skip), ("byte skip", byte_skip)):
        if n > size:
            raise InputError(f"{where}: {key} {n} lies beyond the data's {size} bytes")
    return out


def read_nrrd(path: Path) -> tuple[np.ndarray, Spacing]:
    """NRRD ``.nrrd`` or detached ``.nhdr``, in C index order (``[z, y, x]``)."""
    import nrrd

    where = f"volume file {path}"
    shape, itemsize = nrrd_header(path)
    check_read(where, shape, itemsize)
    volume_extents(path)
    try:
        data, header = nrrd.read(str(path), index_order="C")
    except Exception as e:
        raise InputError(f"{where}: unreadable NRRD: {e}") from None
    data = _squeeze_to_3d(np.asarray(data), where) if data.ndim > 3 else data
    spacing: Spacing = None
    dirs = header.get("space directions")
    if dirs is not None:
        rows = [np.asarray(r, dtype=float) for r in dirs]
        # pynrrd reads a "none" direction (a non-spatial axis) as all NaN; any other
        # non-finite row is kept, for check_spacing to refuse where the spacing is used.
        rows = [r for r in rows if r.ndim == 1 and not np.all(np.isnan(r))]
        if len(rows) == 3:  # file order x, y, z
            # math.hypot scales: a norm by sqrt(dot) underflows to 0 ("unset") at 1e-300.
            spacing = _spacing([math.hypot(*r) for r in rows][::-1])
    if spacing is None and header.get("spacings") is not None:
        spacing = _spacing(list(header["spacings"])[::-1])
    return data, spacing


def npy_header(f, where: str) -> tuple[tuple[int, ...], int]:
    """A ``.npy`` stream's declared shape and bytes per value, from its header alone (the
    stream is left at the first data byte)."""
    try:
        version = np.lib.format.read_magic(f)
        reader = {
            (1, 0): np.lib.format.read_array_header_1_0,
            (2, 0): np.lib.format.read_array_header_2_0,
        }.get(version)
        if reader is None:
            raise ValueError(f"unsupported .npy version {version}")
        shape, _, dtype = reader(f, max_header_size=1 << 16)
    except ValueError as e:
        raise InputError(f"{where}: unreadable: not a NumPy .npy file ({e})") from None
    if np.issubdtype(dtype, np.complexfloating):
        raise InputError(f"{where}: complex-valued volume (a scalar field is real); refused")
    return tuple(int(n) for n in shape), max(int(dtype.itemsize), 1)


#: Members an ``.npz`` may hold (each one's header is read to bound the file).
MAX_NPZ_MEMBERS = 64


def npz_member(path: Path) -> tuple[str, tuple[int, ...], int]:
    """The ``.npz`` member the volume is read from (``volume``, or the only one), its declared
    shape and bytes per value, from its header alone (nothing inflated beyond it).

    Raises
    ------
    InputError
        Unreadable, several members none named ``volume``, or too many members.
    """
    import zipfile

    where = f"volume file {path}"
    try:
        with zipfile.ZipFile(path) as z:
            names = [n for n in z.namelist() if n.endswith(".npy")]
            if len(z.namelist()) > MAX_NPZ_MEMBERS:
                raise InputError(f"{where}: .npz holds {len(z.namelist())} members; refused")
            key = "volume.npy" if "volume.npy" in names else names[0] if len(names) == 1 else None
            if key is None:
                raise InputError(f"{where}: .npz holds {len(names)} arrays; name one 'volume'")
            with z.open(key) as member:
                shape, itemsize = npy_header(member, where)
    except InputError:
        raise
    except Exception as e:  # zipfile.BadZipFile, a truncated member: the file's fault
        raise InputError(f"{where}: unreadable: {e}") from None
    return key.removesuffix(".npy"), shape, itemsize


def _npy_limit(path: Path) -> int:
    with open(path, "rb") as f:
        shape, itemsize = npy_header(f, f"volume file {path}")
        return f.tell() + math.prod(shape) * itemsize + SLACK_BYTES


def _npz_limit(path: Path) -> int:
    _, shape, itemsize = npz_member(path)
    declared = math.prod(shape) * itemsize
    return declared + math.ceil(declared * COMPRESSED_OVERHEAD) + SLACK_BYTES


def volume_extents(path: Path, raw_bytes: int | None = None) -> list[tuple[Path, int]]:
    """Every file the volume reader opens for ``path``, with its size, each checked first: a
    regular file no larger than its header declares (plus :data:`SLACK_BYTES`), so that no
    reader and no fingerprint reads bytes beyond the volume's.

    Parameters
    ----------
    path : Path
        The volume file or DICOM folder.
    raw_bytes : int, optional
        A ``.raw`` file's expected size (``volume.shape`` × the dtype's bytes); unchecked when
        ``None``.

    Raises
    ------
    InputError
        Naming the file and the problem.
    """
    path = Path(path)
    where = f"volume file {path}"
    if path.is_dir():
        return [(f, size) for f, size, _ in _dicom_headers(path, f"DICOM directory {path}")]
    check_regular_file(path, where)
    name, suffix = path.name.lower(), path.suffix.lower()
    if suffix in (".nrrd", ".nhdr"):
        return _nrrd_extents(path)
    if name.endswith((".nii", ".nii.gz")):
        limit = _nifti_limit(path)
    elif suffix == ".npy":
        limit = _npy_limit(path)
    elif suffix == ".npz":
        limit = _npz_limit(path)
    elif suffix == ".raw" and raw_bytes is not None:
        limit = raw_bytes
    else:
        return [(path, os.stat(path).st_size)]
    return [(path, _check_size(path, where, limit))]


def raw_bytes(dtype: str, shape) -> int | None:
    """The size in bytes of a ``.raw`` volume of ``shape`` voxels of ``dtype``; ``None`` where
    the dtype is missing or unusable (:func:`read_raw` says why)."""
    try:
        itemsize = np.dtype(dtype).itemsize if dtype else 0
    except (TypeError, ValueError):
        return None
    return math.prod(int(n) for n in shape) * itemsize if itemsize else None


def read_raw(path: Path, dtype: str, shape: tuple[int, int, int]) -> tuple[np.ndarray, Spacing]:
    """Headerless voxels in C order ``[z, y, x]``, memory-mapped read-only."""
    where = f"volume file {path}"
    if not dtype:
        raise InputError(f"{where}: a .raw volume needs volume.dtype (e.g. 'uint16', '<i2')")
    try:
        dt = np.dtype(dtype)
    except TypeError:
        raise InputError(f"{where}: unknown volume.dtype {dtype!r}") from None
    _complex(dt.kind, where)
    if dt.kind not in "biuf" or dt.itemsize == 0:
        raise InputError(f"{where}: volume.dtype must be numeric, got {dtype!r}")
    expected = raw_bytes(dtype, shape)
    size = path.stat().st_size
    if size != expected:
        raise InputError(
            f"{where}: size {size} bytes does not match volume.shape {list(shape)} × "
            f"{dt.itemsize}-byte {dt} = {expected} bytes"
        )
    check_read(where, shape, dt.itemsize)
    return np.memmap(path, dtype=dt, mode="r", shape=tuple(shape)), None


def dicom_candidates(path: Path) -> list[Path]:
    """The files of a folder that pydicom would read: regular files (a FIFO or a device is never
    opened) whose bytes 128–131 are ``DICM`` (the DICOM file format's prefix; pydicom refuses a
    file without it), by name. Only their first bytes are read."""
    out = []
    for f in sorted(p for p in path.iterdir() if p.is_file()):
        try:
            with open(f, "rb") as fh:
                fh.seek(_DICM_OFFSET)
                if fh.read(4) == b"DICM":
                    out.append(f)
        except OSError:
            continue
    return out


#: Elements longer than this are read from the file only when used (the pixels, a vendor's
#: blob): a header pass holds a few KB per file.
_DEFER_BYTES = 4096


def _dicom_pixel_bytes(ds) -> int:
    """The pixel bytes a DICOM header declares (0 without Rows/Columns)."""
    try:
        rows, cols = int(ds.get("Rows", 0) or 0), int(ds.get("Columns", 0) or 0)
        bits = int(ds.get("BitsAllocated", 16) or 16)
        samples = int(ds.get("SamplesPerPixel", 1) or 1)
        frames = int(ds.get("NumberOfFrames", 1) or 1)
    except (TypeError, ValueError):
        return 0
    return max(rows, 0) * max(cols, 0) * max(-(-bits // 8), 1) * max(samples, 1) * max(frames, 1)


def _dicom_read(f: Path, *, header: bool):
    """A DICOM file's elements, large values deferred: the header pass reads at most
    :data:`DICOM_HEADER_BYTES` and stops after group 0028 (the image's size); the full pass
    stops after the pixels (what follows them is never parsed)."""
    from pydicom.filereader import read_partial
    from pydicom.tag import Tag

    pixels = Tag(0x7FE0, 0x0010)
    with open(f, "rb") as fh:
        if header:
            prefix = io.BytesIO(fh.read(DICOM_HEADER_BYTES))
            return read_partial(
                prefix, stop_when=lambda tag, vr, n: tag.group > 0x0028, defer_size=_DEFER_BYTES
            )
        return read_partial(fh, stop_when=lambda tag, vr, n: tag > pixels, defer_size=_DEFER_BYTES)


def _dicom_headers(path: Path, where: str, *, full: bool = False) -> list[tuple[Path, int, object]]:
    """Every DICOM candidate, its size (checked against its declared pixels before anything
    but its header is parsed) and, with ``full``, its dataset (values deferred); else its
    header's."""
    from pydicom.errors import InvalidDicomError

    out = []
    for f in dicom_candidates(path):
        try:
            ds = _dicom_read(f, header=True)
            size = _check_size(f, f"{where}: {f.name}", _dicom_pixel_bytes(ds) + DICOM_SLACK_BYTES)
            if full:
                ds = _dicom_read(f, header=False)
        except InputError:
            raise
        except (InvalidDicomError, OSError):
            continue
        except Exception as e:
            raise InputError(f"{where}: unreadable DICOM file {f.name}: {e}") from None
        out.append((f, size, ds))
    return out


def _dicom_slices(path: Path, where: str) -> list:
    """``(name, dataset)`` of the candidates holding pixels, values deferred."""
    return [
        (f.name, ds) for f, _, ds in _dicom_headers(path, where, full=True) if "PixelData" in ds
    ]


def _dicom_size(ds, name: str, where: str) -> tuple[int, int]:
    for key in ("Rows", "Columns"):
        if key not in ds:
            raise InputError(f"{where}: {name} lacks {key}")
    try:
        rows, cols = int(ds.Rows), int(ds.Columns)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {name} has unreadable Rows/Columns") from None
    if rows < 1 or cols < 1:
        raise InputError(f"{where}: {name} has an empty image ({rows} × {cols})")
    return rows, cols


def dicom_header(path: Path) -> Declared:
    """A DICOM series' declared shape (files × Rows × Columns of the first) and 4 bytes per value
    (float32 after rescaling), from the headers alone."""
    where = f"DICOM directory {path}"
    slices = _dicom_slices(path, where)
    if not slices:
        raise InputError(f"{where}: is a directory with no DICOM image files")
    rows, cols = _dicom_size(slices[0][1], slices[0][0], where)
    return (len(slices), rows, cols), 4


def read_dicom_series(path: Path) -> tuple[np.ndarray, Spacing]:
    """One DICOM series in a directory: sorted along the slice normal, rescaled (HU for CT)."""
    where = f"DICOM directory {path}"
    slices = _dicom_slices(path, where)
    if not slices:
        raise InputError(f"{where}: is a directory with no DICOM image files")

    def attr(name, ds, fname):
        if name not in ds:
            raise InputError(f"{where}: {fname} lacks {name}")
        return ds[name].value

    uids = {str(ds.get("SeriesInstanceUID", "")) for _, ds in slices}
    if len(uids) > 1:
        raise InputError(f"{where}: mixed series: {len(uids)} SeriesInstanceUIDs; keep one")

    def numbers(name, ds, fname, n):
        try:
            value = np.asarray(attr(name, ds, fname), dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise InputError(f"{where}: {fname} has an unreadable {name}") from None
        # argsort puts a NaN last and every comparison with one is False: refused, not sorted.
        if value.size != n or not np.all(np.isfinite(value)):
            raise InputError(f"{where}: {fname} has a non-finite or malformed {name} {list(value)}")
        return value

    name0, ds0 = slices[0]
    orient = numbers("ImageOrientationPatient", ds0, name0, 6)
    pix = numbers("PixelSpacing", ds0, name0, 2)
    rows, cols = _dicom_size(ds0, name0, where)
    for name, ds in slices[1:]:
        o = numbers("ImageOrientationPatient", ds, name, 6)
        if not np.allclose(o, orient, atol=1e-4):
            raise InputError(f"{where}: mixed series: {name} has another ImageOrientationPatient")
        if not np.allclose(numbers("PixelSpacing", ds, name, 2), pix):
            raise InputError(f"{where}: mixed series: {name} has another PixelSpacing")
        if _dicom_size(ds, name, where) != (rows, cols):
            raise InputError(f"{where}: mixed series: {name} has another image size")
    normal = np.cross(orient[:3], orient[3:])
    pos = np.array(
        [float(np.dot(numbers("ImagePositionPatient", ds, n, 3), normal)) for n, ds in slices]
    )
    if not np.all(np.isfinite(pos)):
        raise InputError(f"{where}: slice positions along the normal overflow: {list(pos)[:3]}…")
    order = np.argsort(pos, kind="stable")
    pos = pos[order]
    gaps = np.diff(pos)
    if len(gaps) and np.min(gaps) <= 1e-6:
        raise InputError(f"{where}: mixed series: two slices share one position")
    if len(gaps) and np.ptp(gaps) > 1e-3 * max(float(np.median(gaps)), 1e-6) + 1e-4:
        raise InputError(f"{where}: mixed series: uneven slice spacing {sorted(set(gaps))[:3]}…")
    dz = float(np.median(gaps)) if len(gaps) else float(ds0.get("SliceThickness", 1.0) or 1.0)
    # The slice's own array and its float32 copy come on top of the stack: 8 more bytes a pixel.
    check_read(where, (len(slices) + 2, rows, cols), 4)
    out = np.empty((len(slices), rows, cols), dtype=np.float32)
    for k, idx in enumerate(order):
        name, ds = slices[idx]
        slices[idx] = (name, None)  # its pixels are freed once copied, not held to the end
        try:
            a = ds.pixel_array.astype(np.float32)
        except Exception as e:
            raise InputError(f"{where}: unreadable pixel data in {name}: {e}") from None
        slope = float(ds.get("RescaleSlope", 1.0) or 1.0)
        intercept = float(ds.get("RescaleIntercept", 0.0) or 0.0)
        out[k] = a[::-1, :] * np.float32(slope) + np.float32(intercept)  # row 0 → top (+y)
    # PixelSpacing is [row spacing (between rows, y), column spacing (between columns, x)].
    return out, _spacing((dz, pix[0], pix[1]))
