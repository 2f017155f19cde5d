"""Volume files: NIfTI, NRRD, DICOM series, raw and npy — orientation, spacing, errors, presets."""

from __future__ import annotations

import random
from pathlib import Path

import nibabel as nib
import nrrd
import numpy as np
import pydicom
import pytest
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import ExplicitVRLittleEndian, generate_uid

from ivrom.cli import main
from ivrom.errors import InputError
from ivrom.presets import PRESETS, resolve_transfer
from ivrom.render import prepare
from ivrom.scene import load_scene
from ivrom.volume import load_volume, volume_spacing

CT_SOP = "1.2.840.10008.5.1.4.1.1.2"


def _asym(shape=(3, 4, 5)) -> np.ndarray:
    """Every voxel distinct: any flip or axis swap changes the array."""
    return np.arange(np.prod(shape), dtype=np.float32).reshape(shape)


def _scene(source: Path, *extra: str):
    return load_scene("slab", [f"volume.source='{source}'", *extra])


def _free(source: Path, *extra: str):
    """Scene with the spacing left to the file."""
    from ivrom.scene import scene_from_dict

    raw = {"volume": {"source": str(source)}}
    s = scene_from_dict(raw)
    return s.with_overrides(extra) if extra else s


def _write_dicom(
    folder: Path,
    pixels: np.ndarray,  # [k, row, col], stored values
    *,
    slope: float = 1.0,
    intercept: float = 0.0,
    z0: float = 10.0,
    dz: float = 2.5,
    spacing=(0.7, 0.6),
    series=None,
    orient=(1.0, 0.0, 0.0, 0.0, 1.0, 0.0),
    names=None,
) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    series = series or generate_uid()
    out = []
    for k in range(pixels.shape[0]):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CT_SOP
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = Dataset()
        ds.file_meta = meta
        ds.SOPClassUID = CT_SOP
        ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
        ds.Modality = "CT"
        ds.SeriesInstanceUID = series if isinstance(series, str) else series[k]
        ds.StudyInstanceUID = "1.2.3"
        ds.ImagePositionPatient = [0.0, 0.0, z0 + k * dz]
        ds.ImageOrientationPatient = list(orient)
        ds.PixelSpacing = list(spacing)
        ds.Rows, ds.Columns = pixels.shape[1:]
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit = 16, 16, 15
        ds.PixelRepresentation = 1
        ds.RescaleSlope, ds.RescaleIntercept = slope, intercept
        ds.PixelData = pixels[k].astype("<i2").tobytes()
        name = names[k] if names else f"slice{k}.dcm"
        ds.save_as(folder / name, enforce_file_format=True)
        out.append(folder / name)
    return out


def test_npy_and_npz_read_as_is(tmp_path):
    a = _asym()
    np.save(tmp_path / "a.npy", a)
    np.savez(tmp_path / "a.npz", volume=a)
    for f in ("a.npy", "a.npz"):
        s = _free(tmp_path / f)
        np.testing.assert_array_equal(load_volume(s), a)
        assert volume_spacing(s) == (1.0, 1.0, 1.0)


def test_nifti_orientation_and_spacing(tmp_path):
    a = _asym()
    # Identity-like RAS affine with zooms (x 0.5, y 0.75, z 2): data [i, j, k] = a[k, j, i].
    aff = np.diag([0.5, 0.75, 2.0, 1.0])
    nib.save(nib.Nifti1Image(a.transpose(2, 1, 0), aff), tmp_path / "a.nii.gz")
    s = _free(tmp_path / "a.nii.gz")
    np.testing.assert_array_equal(load_volume(s), a)
    assert volume_spacing(s) == (2.0, 0.75, 0.5)
    # An LAS file (x runs right-to-left): reoriented so that x is R again, i.e. flipped.
    aff = np.diag([-1.0, 1.0, 1.0, 1.0])
    nib.save(nib.Nifti1Image(a.transpose(2, 1, 0), aff), tmp_path / "las.nii")
    np.testing.assert_array_equal(load_volume(_free(tmp_path / "las.nii")), a[:, :, ::-1])
    # The scene's spacing wins over the file's.
    s = _free(tmp_path / "a.nii.gz", "volume.spacing=[1.0, 1.0, 3.0]")
    assert volume_spacing(s) == (1.0, 1.0, 3.0)
    assert s.geometry(load_volume(s).shape).spacing_zyx == (1.0, 1.0, 3.0)


def test_nrrd_orientation_and_spacing(tmp_path):
    a = _asym()
    header = {"space directions": np.diag([0.5, 0.75, 2.0]), "space": "left-posterior-superior"}
    nrrd.write(str(tmp_path / "a.nrrd"), a, header, index_order="C")
    s = _free(tmp_path / "a.nrrd")
    np.testing.assert_array_equal(load_volume(s), a)
    assert volume_spacing(s) == (2.0, 0.75, 0.5)
    nrrd.write(
        str(tmp_path / "b.nhdr"),
        a,
        {"spacings": [0.5, 0.75, 2.0]},
        index_order="C",
        detached_header=True,
    )
    s = _free(tmp_path / "b.nhdr")
    np.testing.assert_array_equal(load_volume(s), a)
    assert volume_spacing(s) == (2.0, 0.75, 0.5)


def test_raw_memmap(tmp_path):
    a = _asym().astype("<u2")
    a.tofile(tmp_path / "a.raw")
    s = _free(tmp_path / "a.raw", "volume.dtype='<u2'", "volume.shape=[3, 4, 5]")
    np.testing.assert_array_equal(load_volume(s), a.astype(np.float32))
    assert volume_spacing(s) == (1.0, 1.0, 1.0)


def test_dicom_series_sorted_rescaled_and_oriented(tmp_path):
    a = _asym()  # the [z, y, x] the reader must give
    stored = a[:, ::-1, :].astype(np.int16)  # DICOM row 0 is the top: +y
    folder = tmp_path / "ct"
    # File names in shuffled order, unrelated to the position.
    names = [f"img{n}.dcm" for n in random.Random(3).sample(range(10), 3)]
    _write_dicom(folder, stored, slope=2.0, intercept=-1024.0, names=names)
    # Shuffle positions vs names too: rewrite with the slices in reverse file order.
    for f, k in zip(sorted(folder.iterdir()), (2, 0, 1), strict=True):
        ds = pydicom.dcmread(f)
        ds.ImagePositionPatient = [0.0, 0.0, 10.0 + k * 2.5]
        ds.PixelData = stored[k].astype("<i2").tobytes()
        ds.save_as(f)
    (folder / "notes.txt").write_text("not dicom")
    s = _free(folder)
    np.testing.assert_array_equal(load_volume(s), a * 2.0 - 1024.0)
    assert volume_spacing(s) == pytest.approx((2.5, 0.7, 0.6))


@pytest.mark.parametrize(
    "make, message",
    [
        (
            lambda f: _write_dicom(f, np.zeros((3, 4, 5)), series=["1.1", "1.1", "1.2"]),
            "mixed series: 2 SeriesInstanceUIDs",
        ),
        (
            lambda f: (
                _write_dicom(f, np.zeros((2, 4, 5)), series="9.9"),
                _write_dicom(
                    f,
                    np.zeros((1, 4, 5)),
                    series="9.9",
                    z0=20.0,
                    orient=(0, 1, 0, 1, 0, 0),
                    names=["x.dcm"],
                ),
            ),
            "another ImageOrientationPatient",
        ),
        (
            lambda f: (
                _write_dicom(f, np.zeros((2, 4, 5)), series="9.9"),
                _write_dicom(
                    f,
                    np.zeros((1, 4, 5)),
                    series="9.9",
                    z0=20.0,
                    spacing=(1.0, 1.0),
                    names=["x.dcm"],
                ),
            ),
            "another PixelSpacing",
        ),
        (
            lambda f: (
                _write_dicom(f, np.zeros((2, 4, 5)), series="9.9"),
                _write_dicom(f, np.zeros((1, 4, 5)), series="9.9", z0=10.0, names=["x.dcm"]),
            ),
            "share one position",
        ),
        (lambda f: (f.mkdir(), (f / "a.txt").write_text("hi")), "no DICOM image files"),
    ],
)
def test_bad_dicom_series(tmp_path, make, message):
    folder = tmp_path / "bad"
    make(folder)
    with pytest.raises(InputError, match=message) as e:
        load_volume(_free(folder))
    assert str(folder) in str(e.value)


def test_bad_files_fail_cleanly(tmp_path, capsys):
    (tmp_path / "junk.nii").write_bytes(b"\0" * 400)
    (tmp_path / "junk.nrrd").write_bytes(b"NRRD0004\ntype: float\ndimension: 3\n")
    (tmp_path / "detached.nhdr").write_text(
        "NRRD0004\ntype: float\ndimension: 3\nsizes: 2 2 2\nencoding: raw\n"
        "data file: missing.raw\n\n"
    )
    np.zeros(10, dtype="<u2").tofile(tmp_path / "short.raw")
    np.zeros(24, dtype="<u2").tofile(tmp_path / "ok.raw")
    cases = [
        (["--volume", str(tmp_path / "junk.nii")], "unreadable NIfTI"),
        (["--volume", str(tmp_path / "junk.nrrd")], "unreadable NRRD"),
        (["--volume", str(tmp_path / "detached.nhdr")], "unreadable NRRD"),
        (
            [
                "--volume",
                str(tmp_path / "short.raw"),
                "--set",
                "volume.dtype='<u2'",
                "--set",
                "volume.shape=[2, 3, 4]",
            ],
            "does not match volume.shape",
        ),
        (
            [
                "--volume",
                str(tmp_path / "ok.raw"),
                "--set",
                "volume.dtype='nonsense'",
                "--set",
                "volume.shape=[2, 3, 4]",
            ],
            "unknown volume.dtype",
        ),
        (["--volume", str(tmp_path / "ok.raw")], "needs volume.dtype"),
        (["--set", "transfer.preset='ct-nope'"], "transfer.preset must be one of"),
    ]
    for extra, message in cases:
        out = tmp_path / "out.exr"
        rc = main(["render", "slab", *extra, "-o", str(out)])
        err = capsys.readouterr().err
        assert rc == 2, extra
        assert message in err, (extra, err)
        assert err.count("\n") == 1 and "Traceback" not in err
        assert not out.exists()


def test_presets_resolve_and_list(tmp_path, capsys):
    ct = np.full((4, 6, 8), -1000.0, dtype=np.float32)
    ct[1:3, 2:4, 2:6] = 1000.0
    np.save(tmp_path / "ct.npy", ct)
    s = _free(tmp_path / "ct.npy", "transfer.preset='ct-head'")
    t = resolve_transfer(s)
    assert t.values == PRESETS["ct-head"].values and t.preset is None
    assert t.sigma_i_ratio == s.transfer.sigma_i_ratio
    assert prepare(s).transfer == t
    mri = _free(tmp_path / "ct.npy", "transfer.preset='mri-t1'")
    tm = resolve_transfer(mri)
    assert len(tm.values) == len(PRESETS["mri-t1"].values)
    assert all(b > a for a, b in zip(tm.values, tm.values[1:], strict=False))
    assert tm.values[0] == -1000.0 and tm.values[-1] == pytest.approx(1000.0, abs=0.01)
    # Round trip of a scene with a preset and no spacing.
    again = load_scene("slab").with_overrides(["transfer.preset='ct-bone'"])
    assert "preset" in again.to_toml()
    assert main(["presets"]) == 0
    out = capsys.readouterr().out
    for name in PRESETS:
        assert name in out
    assert "HU    -1000" in out


def test_render_each_format_with_volume_flag(tmp_path):
    a = np.zeros((8, 10, 12), dtype=np.float32) - 1000.0
    a[2:6, 3:7, 2:9] = 60.0
    a[3:5, 4:6, 4:7] = 1200.0
    np.save(tmp_path / "v.npy", a)
    nib.save(nib.Nifti1Image(a.transpose(2, 1, 0), np.eye(4)), tmp_path / "v.nii")
    nrrd.write(str(tmp_path / "v.nrrd"), a, index_order="C")
    a.astype("<f4").tofile(tmp_path / "v.raw")
    _write_dicom(
        tmp_path / "dcm", a[:, ::-1, :] + 1024.0, intercept=-1024.0, spacing=(1, 1), dz=1.0
    )
    images = {}
    for name in ("v.npy", "v.nii", "v.nrrd", "v.raw", "dcm"):
        out = tmp_path / f"{name}.exr"
        extra = ["--set", "volume.dtype='<f4'", "--set", "volume.shape=[8, 10, 12]"]
        rc = main(
            [
                "render",
                "slab",
                "--volume",
                str(tmp_path / name),
                *(extra if name.endswith(".raw") else []),
                "--set",
                "transfer.preset='ct-head'",
                "--set",
                "camera.width=16",
                "--set",
                "camera.height=16",
                "--model",
                "direct",
                "-o",
                str(out),
            ]
        )
        assert rc == 0, name
        from ivrom.exr import read_exr

        images[name] = read_exr(out)[0]["R"]
    ref = images["v.npy"]
    assert ref.max() > 0
    for name, img in images.items():
        np.testing.assert_allclose(img, ref, rtol=1e-5, atol=1e-7, err_msg=name)


def test_volume_flag_takes_the_file_spacing_and_name(tmp_path):
    import argparse

    from ivrom.cli import add_scene_arguments, scene_from_args

    a = _asym()
    nib.save(
        nib.Nifti1Image(a.transpose(2, 1, 0), np.diag([0.5, 0.75, 2.0, 1.0])), tmp_path / "h.nii"
    )
    p = argparse.ArgumentParser()
    add_scene_arguments(p, optional=True)
    s = scene_from_args(p.parse_args(["--volume", str(tmp_path / "h.nii")]))  # phantom: 1 mm
    assert s.name == "h" and s.volume.spacing is None
    assert s.geometry(load_volume(s).shape).spacing_zyx == (2.0, 0.75, 0.5)
    s = scene_from_args(
        p.parse_args(["--volume", str(tmp_path / "h.nii"), "--set", "volume.spacing=[1, 1, 1]"])
    )
    assert volume_spacing(s) == (1.0, 1.0, 1.0)
    again = load_scene("slab").replace(volume=s.volume).with_overrides(["camera.width=8"])
    assert again.volume.spacing == (1.0, 1.0, 1.0) and again.camera.width == 8


def test_npy_and_raw_are_memory_mapped(tmp_path):
    a = _asym()
    np.save(tmp_path / "a.npy", a)
    a.tofile(tmp_path / "a.raw")
    for s in (
        _free(tmp_path / "a.npy"),
        _free(tmp_path / "a.raw", "volume.dtype='float32'", "volume.shape=[3, 4, 5]"),
    ):
        v = load_volume(s)
        base = v
        while base.base is not None and not isinstance(base, np.memmap):
            base = base.base
        assert isinstance(base, np.memmap) or "mmap" in type(base).__name__, type(base)
        assert not v.flags.writeable
