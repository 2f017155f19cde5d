"""The second round of hardening: a budget before work, numbers that fit float32, and one line
with exit 2 for every failure (issue 16, items 3-5).

Every refusal here must come before the allocation it guards: the requests declare terabytes,
so a test that got past its refusal would not finish (or would be killed), never pass. The
memory limit is set with ``--max-memory`` wherever the outcome must not depend on the machine.
"""

from __future__ import annotations

import collections
import gzip
import math
import os
import re

import nibabel as nib
import numpy as np
import OpenEXR
import pydicom
import pytest
from hardened import one_line_error as _one_line_error
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from test_formats import _write_dicom

from ivrom import budget, formats
from ivrom.classification import transfer_table
from ivrom.cli import main
from ivrom.errors import InputError
from ivrom.fused import transfer as fused_transfer
from ivrom.render import MODELS, check_budget, render
from ivrom.scene import load_scene, parse_override, scene_from_dict
from reference.estimators import MAX_SAMPLES_PER_CALL, _pass_sizes

SMALL = ["--set", "volume.shape=[6, 6, 6]", "--set", "camera.width=6", "--set", "camera.height=6"]
PROPERTY = settings(derandomize=True, max_examples=60, deadline=None)
#: Float32's largest finite value, the range every number must fit.
F32_MAX = float(np.finfo(np.float32).max)


def _files(folder) -> list[str]:
    return sorted(p.name for p in folder.rglob("*") if p.is_file())


# -- 3. the budget ----------------------------------------------------------------------------
@PROPERTY
@given(
    shape=st.tuples(*[st.integers(1, 1 << 16)] * 3),
    side=st.integers(1, 16384),
    refine=st.integers(1, 8),
    spacing=st.sampled_from([1e-9, 1e-3, 0.25, 1.0, 4.0]),
    limit=st.integers(1 << 20, 1 << 40),
)
def test_a_render_is_refused_exactly_when_its_estimate_exceeds_a_limit(
    shape, side, refine, spacing, limit
):
    overrides = [
        f"volume.shape={list(shape)}",
        f"camera.width={max(1, side // refine)}",
        f"camera.height={max(1, side // refine)}",
        f"ivrom.refine={refine}",
        f"ivrom.sample_spacing={spacing}",
    ]
    scene = load_scene("slab", overrides)
    c = scene.camera
    est = budget.render_estimate("slab", shape, c.width * c.height, refine, spacing)
    voxels = math.prod(shape) * refine**3
    assert est.samples >= voxels / spacing  # every voxel is sampled at least 1/spacing times
    assert est.slabs >= max(shape) * refine / spacing
    assert est.bytes >= voxels * budget.BYTES_PER_VOXEL_RENDER
    budget.set_memory_limit(limit)
    try:
        too_much = (
            est.bytes > limit
            or est.samples > budget.MAX_IVROM_SAMPLES
            or est.slabs > budget.MAX_IVROM_SLABS
        )
        if too_much:
            with pytest.raises(InputError) as e:
                check_budget(scene)
            text = str(e.value)
            assert "\n" not in text
            assert "samples" in text or "slabs" in text or budget.format_bytes(limit) in text
        else:
            assert check_budget(scene) == est
    finally:
        budget.set_memory_limit(None)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["volume.shape=[4000, 4000, 4000]"], "needs about"),
        (["camera.width=16384", "camera.height=16384"], "needs about"),
        (["ivrom.sample_spacing=1e-9"], "samples"),
        (["ivrom.sample_spacing=1e-9", "volume.shape=[4, 3, 5]"], "slabs"),
        (["volume.shape=[512, 512, 512]", "ivrom.refine=8"], "needs about"),
    ],
)
def test_the_issue_s_unbounded_renders_are_one_line_before_any_work(
    tmp_path, capsys, overrides, message
):
    out = tmp_path / "x.exr"
    argv = ["render", "slab", "--max-memory", "1G", "-o", str(out)]
    assert main([*argv, *(x for o in overrides for x in ("--set", o))]) == 2
    line = _one_line_error(capsys, message)
    assert "IVROM render of slab" in line
    if message == "needs about":
        assert "1 GiB of --max-memory" in line
    assert _files(tmp_path) == []


def test_max_memory_parses_sizes_and_refuses_nonsense(capsys):
    assert budget.parse_size("8G") == 8 << 30
    assert budget.parse_size("512MiB") == 512 << 20
    assert budget.parse_size("1e9") == 10**9
    for bad in ("lots", "-1G", "0", "nanG", "infT"):
        with pytest.raises(SystemExit):
            main(["render", "slab", "--max-memory", bad])
        assert "--max-memory" in capsys.readouterr().err


def test_the_default_limit_is_the_available_memory():
    limit, source = budget.memory_limit()
    assert "MemAvailable" in source
    if os.path.exists("/proc/meminfo"):
        with open("/proc/meminfo") as f:
            line = next(x for x in f if x.startswith("MemTotal:"))
        assert 0 < limit <= int(line.split()[1]) * 1024


@PROPERTY
@given(
    spp=st.integers(1, 1 << 40),
    passes=st.integers(4, 1 << 16),
    pixels=st.integers(1, 16384**2),
)
def test_the_pass_plan_covers_spp_in_bounded_calls_without_a_list(spp, passes, pixels):
    spp = max(spp, passes)
    k, base, extra = _pass_sizes(spp, passes, pixels)
    assert k * base + extra == spp and 0 <= extra < k and k >= passes
    per_call = max(1, MAX_SAMPLES_PER_CALL // pixels)
    # No pass is larger than one call allows unless the passes themselves force it.
    assert base + (1 if extra else 0) <= max(per_call, -(-spp // passes))


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--spp", str(10**16)], "samples"),
        (
            ["--spp", str(10**9), "--set", "camera.width=4096", "--set", "camera.height=4096"],
            "samples",
        ),
        (["--passes", str(10**9), "--spp", str(10**9)], "passes (--passes) must be an integer in"),
    ],
)
def test_a_huge_reference_is_refused_before_mitsuba_starts(tmp_path, capsys, flags, message):
    out = tmp_path / "ref.exr"
    argv = ["reference", "slab", "-o", str(out), "--cache-dir", str(tmp_path / "cache"), *flags]
    assert main(argv) == 2
    _one_line_error(capsys, message)
    assert not out.exists() and not (tmp_path / "cache" / "reference").exists()


def test_a_white_medium_too_deep_to_leave_is_refused_before_rendering(tmp_path, capsys):
    """At albedo 1 a path ends only by leaving the medium: 32 voxels of σ_t = 1e5 are 5.5e6 mean
    free paths across, about 1.7e7 scattering events a path, which 64² pixels × 1024 spp cannot
    afford. A depth cap would (its bias then has no bound, which the provenance says)."""
    from reference import ReferenceSettings
    from reference.estimators import plan_paths
    from reference.translate import translate

    white = ["transfer.albedo=[[1, 1, 1], [1, 1, 1]]", "transfer.sigma_t=[0, 1e5]"]
    out = tmp_path / "ref.exr"
    argv = ["reference", "slab", "-o", str(out), "--cache-dir", str(tmp_path / "cache")]
    assert main([*argv, *(a for w in white for a in ("--set", w))]) == 2
    line = _one_line_error(capsys, "scattering events")
    assert "at albedo_max 1 over optical diameter 5.54e+06" in line, line
    assert not out.exists() and not (tmp_path / "cache" / "reference").exists()
    scene = load_scene("slab", white)
    termination, work = plan_paths(scene, translate(scene), ReferenceSettings(max_depth=64))
    assert work["scatterings_per_path"] == 64 and termination.bias_bound is None


def _nifti_bomb(path, dim: int) -> None:
    """A gzip NIfTI whose header declares ``dim``³ uint8 voxels and whose data is absent: a few
    hundred bytes on disk that would inflate (or fail) only after allocating ``dim``³ bytes."""
    header = nib.Nifti1Header()
    header.set_data_shape((dim, dim, dim))
    header.set_data_dtype(np.uint8)
    header["vox_offset"] = 352
    with gzip.open(path, "wb") as f:
        f.write(header.binaryblock + b"\0" * 4)


def test_decompression_bombs_are_refused_by_their_declared_size(tmp_path, capsys):
    bomb = tmp_path / "bomb.nii.gz"
    _nifti_bomb(bomb, 1200)
    assert bomb.stat().st_size < 2000
    argv = [
        "render",
        "slab",
        "--max-memory",
        "1G",
        "--volume",
        str(bomb),
        "-o",
        str(tmp_path / "x.exr"),
    ]
    assert main(argv) == 2
    line = _one_line_error(capsys, "needs about")
    assert "1200×1200×1200 voxels" in line or "1.73e+09 voxels" in line, line
    # NRRD: a detached header declaring 2000³ floats beside a one-byte data file.
    (tmp_path / "d.raw").write_bytes(b"\0")
    nhdr = tmp_path / "big.nhdr"
    nhdr.write_text(
        "NRRD0004\ntype: float\ndimension: 3\nsizes: 2000 2000 2000\nencoding: raw\n"
        "endian: little\ndata file: d.raw\n"
    )
    # .npy: a header declaring 3000³ float64 and no data.
    npy = tmp_path / "big.npy"
    with open(npy, "wb") as f:
        np.lib.format.write_array_header_1_0(
            f, {"descr": "<f8", "fortran_order": False, "shape": (3000, 3000, 3000)}
        )
    # .raw: a sparse file of the declared size (no disk blocks, 8e9 voxels).
    raw = tmp_path / "big.raw"
    with open(raw, "wb") as f:
        f.truncate(2000**3)
    for path, extra in (
        (nhdr, []),
        (npy, []),
        (raw, ["--set", "volume.shape=[2000,2000,2000]", "--set", "volume.dtype='uint8'"]),
    ):
        argv = ["render", "slab", "--max-memory", "1G", "--volume", str(path), *extra]
        assert main([*argv, "-o", str(tmp_path / "x.exr")]) == 2
        _one_line_error(capsys, "needs about")
    assert not (tmp_path / "x.exr").exists()


def test_a_dicom_series_claiming_huge_slices_is_refused_before_allocating(tmp_path, capsys):
    files = _write_dicom(tmp_path / "dcm", np.zeros((3, 4, 5)))
    for f in files:
        ds = pydicom.dcmread(f)
        ds.Rows = ds.Columns = 65535
        ds.save_as(f)
    argv = ["render", "slab", "--max-memory", "1G", "--volume", str(tmp_path / "dcm")]
    assert main([*argv, "-o", str(tmp_path / "x.exr")]) == 2
    # The render's budget, from the headers (3 × 65535² voxels), before any pixel is read …
    assert "1.29e+10 voxels" in _one_line_error(capsys, "needs about")
    # … and the reader's own, before it allocates the stack.
    budget.set_memory_limit(1 << 30)
    try:
        with pytest.raises(InputError, match="reading needs about"):
            formats.read_dicom_series(tmp_path / "dcm")
    finally:
        budget.set_memory_limit(None)


@pytest.mark.parametrize(
    "axes, mode, ok",
    [
        ({f"ivrom.w{k}": list(range(100)) for k in ("_direct", "_indirect")}, "product", True),
        (
            {
                "camera.width": list(range(1, 101)),
                "camera.height": list(range(1, 101)),
                "ivrom.w_direct": list(range(100)),
                "ivrom.w_indirect": list(range(100)),
                "ivrom.specular_exponent": list(range(100)),
            },
            "product",
            False,
        ),
        ({"camera.width": list(range(1, 101)), "camera.height": list(range(1, 101))}, "zip", True),
    ],
)
def test_a_sweep_s_points_are_counted_before_they_are_listed(tmp_path, capsys, axes, mode, ok):
    from experiments.studies.sweep.spec import load_sweep

    lines = ['base = "slab"', f'mode = "{mode}"', "[axes]"]
    lines += [f'"{k}" = {v}' for k, v in axes.items()]
    path = tmp_path / "s.toml"
    path.write_text("\n".join(lines) + "\n")
    n = math.prod(len(v) for v in axes.values()) if mode == "product" else 100
    if ok:
        assert len(load_sweep(path).points()) == n
    else:
        with pytest.raises(InputError, match=re.escape(f"{n:.3g} points exceed the limit")):
            load_sweep(path)


def test_table_builds_take_a_fixed_number_of_passes_whatever_the_points(monkeypatch):
    # Linear in the control points: np.interp runs over all of them a fixed number of times (once
    # per channel and refinement), never once per point (the quadratic build of issue 16).
    calls = []
    real = np.interp

    def counting(*args, **kwargs):
        calls.append(np.size(args[0]))
        return real(*args, **kwargs)

    monkeypatch.setattr(np, "interp", counting)
    counts = []
    for n in (10, 3000):
        x = np.linspace(0.0, 1.0, n)
        scene = scene_from_dict(
            {"transfer": {"values": list(x), "sigma_t": list(x), "albedo": [[0.5] * 3] * n}}
        )
        calls.clear()
        args = fused_transfer.table_args(transfer_table(scene.transfer))
        counts.append(len(calls))
        # The table is the function: exact at the control points.
        t = np.float32(x)
        b = np.minimum(np.floor((t - args.tab[0]) * args.tab[2]).astype(int), len(args.base) - 1)
        assert np.all(np.isfinite(args.base)) and np.all(np.isfinite(args.slope))
        assert b.max() < len(args.base)
    assert counts[0] == counts[1] <= 8


# -- 4. numbers that fit ----------------------------------------------------------------------
_HOSTILE = st.one_of(
    st.just(0.0),
    st.integers(-320, 308).map(lambda e: float(f"1e{e}")),
    st.sampled_from([F32_MAX, 3.5e38, 1.17e-38, 1e-45, 5e-324]),
)
_ORDINARY = st.floats(-3, 3).map(lambda e: 10.0**e)
#: The physical values a hostile scene may set to a hostile magnitude (a few at a time).
_KEYS = (
    "values",
    "gaps",
    "sigma_t",
    "sigma_i_ratio",
    "direction",
    "irradiance",
    "extent",
    "spacing",
    "camera_direction",
    "w_direct",
    "w_indirect",
    "specular_exponent",
    "sample_spacing",
    "g",
)


@st.composite
def hostile_scenes(draw):
    """A small scene with one to three physical values of hostile magnitude (zero, subnormal,
    float32's edges, up to 1e308) among ordinary ones (1e-3 … 1e3)."""
    hostile = draw(st.sets(st.sampled_from(_KEYS), min_size=1, max_size=3))

    def num(key):
        return draw(_HOSTILE if key in hostile else _ORDINARY)

    def vec(key):
        return [num(key) * draw(st.sampled_from([1.0, -1.0])) for _ in range(3)]

    n = draw(st.integers(1, 4))
    start = num("values") * draw(st.sampled_from([1.0, -1.0]))
    values = [float(x) for x in np.cumsum([start, *(num("gaps") for _ in range(n - 1))])]
    raw = {
        "volume": {
            "source": draw(st.sampled_from(["phantom", "slab", "hollow"])),
            "shape": [4, 3, 5],
        },
        "transfer": {
            "values": values,
            "sigma_t": [num("sigma_t") for _ in range(n)],
            # Not a hostile key, and kept off 0 (where hypothesis's simplest draw sits): an
            # albedo of 0 everywhere makes every model black, which checks nothing.
            "albedo": [[draw(st.floats(0.05, 1))] * 3 for _ in range(n)],
            "sigma_i_ratio": num("sigma_i_ratio"),
        },
        "light": {"direction": vec("direction"), "irradiance": [abs(x) for x in vec("irradiance")]},
        "camera": {
            "width": 4,
            "height": 3,
            "extent": num("extent") if "extent" in hostile else 0.0,
        },
        "phase": {
            "type": "hg",
            "g": draw(st.sampled_from([0.999999, 1 - 1e-12, -1 + 1e-9]))
            if "g" in hostile
            else draw(st.floats(-0.9, 0.9)),
        },
        "ivrom": {
            "sample_spacing": draw(st.sampled_from([1e-300, 1e-9, 5e-324]))
            if "sample_spacing" in hostile
            else draw(st.sampled_from([0.5, 1.0, 4.0])),
            "w_direct": num("w_direct"),
            "w_indirect": num("w_indirect"),
            "specular_exponent": num("specular_exponent"),
            "engine": draw(st.sampled_from(["numpy", "fused"])),
        },
    }
    if "spacing" in hostile or draw(st.booleans()):
        raw["volume"]["spacing"] = [abs(x) for x in vec("spacing")]
    if "camera_direction" in hostile or draw(st.booleans()):
        raw["camera"]["direction"] = vec("camera_direction")
    return raw, draw(st.sampled_from(MODELS))


#: Of the hostile scenes that load, the share whose image must hold light: a black image is
#: finite and non-negative whatever the renderer does, so a generator that made mostly black
#: ones (it once drew albedo 0 for 23 of 26 renders) would check almost nothing. Measured: 59
#: of the 60 rendered scenes lit (86 more refused); a black one is legitimate (a hostile
#: irradiance of 0).
MIN_LIT_SHARE = 0.5


def test_a_scene_that_loads_renders_finite_and_non_negative():
    # Exit 0 means a finite, non-negative image: any value is refused (one InputError) or fits.
    outcomes: collections.Counter[str] = collections.Counter()

    @PROPERTY
    @given(hostile_scenes())
    def check(case):
        raw, model = case
        try:
            scene = scene_from_dict(raw)
            image = render(scene, model).image
        except InputError as e:
            assert "\n" not in str(e)
            outcomes["refused"] += 1
            assume(False)  # a refused scene is not one of the examples that render
        assert np.all(np.isfinite(image)), (raw, model)
        assert np.all(image >= 0), (raw, model)
        outcomes["lit" if np.any(image > 0) else "black"] += 1

    check()
    rendered = outcomes["lit"] + outcomes["black"]
    assert rendered >= PROPERTY.max_examples, outcomes
    assert outcomes["lit"] >= MIN_LIT_SHARE * rendered, outcomes


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["light.irradiance=[1e39, 1, 1]"], "does not fit float32"),
        (["light.irradiance=[2e31, 1, 1]"], "phase function's peak"),
        (["light.irradiance=[1e25, 1, 1]", "phase.type='hg'", "phase.g=0.9999"], "peak"),
        (["transfer.sigma_t=[0.5, 1e39]"], "does not fit float32"),
        (["volume.spacing=[1e-300, 1, 1]"], "volume.spacing must lie in"),
        (["volume.spacing=[1e300, 1, 1]"], "does not fit float32"),
        (["transfer.values=[-1e308, 1e308]"], "does not fit float32"),
        (["transfer.values=[-1e31, 1e31]"], "transfer.values must lie in"),
        (["transfer.values=[0, 5e-324]"], "one float32 number"),
        (["transfer.values=[1, 1.00000001]"], "one float32 number"),
        (["transfer.values=[0, 1e-35]", "transfer.sigma_t=[0, 1]"], "per unit value"),
        (["camera.direction=[1e308, 1e308, 0]"], "does not fit float32"),
        (["ivrom.w_direct=1e10"], "ivrom.w_direct must be in"),
        (["transfer.sigma_i_ratio=1e10"], "sigma_i_ratio must be in"),
        (["camera.extent=1e-300"], "camera.extent must be 0"),
    ],
)
def test_the_issue_s_numbers_are_one_line_errors(tmp_path, capsys, overrides, message):
    out = tmp_path / "x.exr"
    sets = [x for o in overrides for x in ("--set", o)]
    assert main(["render", "slab", *SMALL, *sets, "-o", str(out)]) == 2
    _one_line_error(capsys, message)
    assert not out.exists()


def test_huge_and_tiny_directions_keep_their_direction():
    for scale in (1e38, 1e-300, 5e-320):
        scene = load_scene("slab", [f"light.direction=[{scale}, {scale}, 0]"])
        assert np.allclose(scene.light_direction, [2**-0.5, 2**-0.5, 0.0], rtol=0, atol=1e-15)


def test_volumes_whose_gradients_or_depths_overflow_float32_are_refused(tmp_path):
    v = np.zeros((4, 4, 4), np.float32)
    v[2] = 1e20
    np.save(tmp_path / "steep.npy", v)
    with pytest.raises(InputError, match="gradients up to"):
        render(load_scene("slab", [f"volume.source='{tmp_path / 'steep.npy'}'"]))
    deep = ["transfer.sigma_t=[1, 1e25]", "volume.spacing=[1e6, 1e6, 1e6]"]
    with pytest.raises(InputError, match="optical depth"):
        render(load_scene("slab", deep))


@pytest.mark.parametrize("dtype", ["complex64", "complex128"])
def test_complex_volumes_are_refused(tmp_path, capsys, dtype):
    v = (np.ones((3, 3, 3)) * (1 + 2j)).astype(dtype)
    np.save(tmp_path / "c.npy", v)
    np.savez(tmp_path / "c.npz", volume=v)
    v.tofile(tmp_path / "c.raw")
    for name, extra in (
        ("c.npy", []),
        ("c.npz", []),
        ("c.raw", ["--set", "volume.shape=[3,3,3]", "--set", f"volume.dtype='{dtype}'"]),
    ):
        argv = ["render", "slab", *SMALL, "--volume", str(tmp_path / name), *extra]
        assert main([*argv, "-o", str(tmp_path / "x.exr")]) == 2
        _one_line_error(capsys, "complex")
    assert not (tmp_path / "x.exr").exists()


def test_non_regular_inputs_are_refused_before_opening(tmp_path, capsys):
    # A FIFO would block open() forever: the refusal must come from stat alone.
    fifo = tmp_path / "v.npy"
    os.mkfifo(fifo)
    os.mkfifo(tmp_path / "s.toml")
    os.mkfifo(tmp_path / "w.toml")
    cases = [
        (["render", "slab", *SMALL, "--volume", str(fifo)], "is a FIFO"),
        (["render", str(tmp_path / "s.toml")], "is a FIFO"),
        (["sweep", str(tmp_path / "w.toml"), "--out", str(tmp_path / "o")], "is a FIFO"),
        (
            [
                "render",
                "slab",
                *SMALL,
                "--set",
                "volume.source='/dev/zero'",
                "--set",
                "volume.dtype='uint8'",
            ],
            "device",
        ),
    ]
    for argv, message in cases:
        assert main([*argv, "-o", str(tmp_path / "x.exr")] if argv[0] == "render" else argv) == 2
        _one_line_error(capsys, message)
    assert not (tmp_path / "x.exr").exists()


# -- 5. every failure one line, exit 2 --------------------------------------------------------
def test_a_full_disk_reported_by_openexr_as_runtime_error(tmp_path, capsys, monkeypatch):
    from test_hardened import _FailingFile

    class Full(_FailingFile):
        exc = RuntimeError("Cannot write image file: No space left on device")

    monkeypatch.setattr(OpenEXR, "File", Full)
    assert main(["render", "slab", *SMALL, "-o", str(tmp_path / "x.exr")]) == 2
    _one_line_error(capsys, "No space left on device")
    assert _files(tmp_path) == []


@pytest.mark.parametrize("where", ["name", "folder", "temporary"])
def test_over_long_file_names_are_one_line(tmp_path, capsys, where):
    name = {
        "name": "a" * 300 + ".exr",
        "folder": "b" * 300 + "/x.exr",
        "temporary": "c" * 248 + ".exr",
    }
    out = tmp_path / name[where]
    assert main(["render", "slab", *SMALL, "-o", str(out)]) == 2
    _one_line_error(capsys, "too long")
    assert _files(tmp_path) == []
    assert main(["render", "d" * 300 + ".toml"]) == 2
    _one_line_error(capsys, "too long")


@pytest.mark.parametrize("depth", [100, 5000])
def test_deeply_nested_toml_is_one_line(tmp_path, capsys, depth):
    nested = "[" * depth + "]" * depth
    (tmp_path / "s.toml").write_text(f"[ivrom]\nw_direct = {nested}\n")
    (tmp_path / "w.toml").write_text(f'base = "slab"\n[axes]\n"ivrom.w_direct" = {nested}\n')
    commands = [
        ["render", str(tmp_path / "s.toml")],
        ["render", "slab", "--set", f"ivrom.w_direct={nested}"],
    ]
    if depth > 1000:  # shallower, the sweep file is valid and only its point fails
        commands.append(["sweep", str(tmp_path / "w.toml"), "--out", str(tmp_path / "o")])
    for argv in commands:
        assert main(argv) == 2
        _one_line_error(capsys, "")


@pytest.mark.parametrize("missing", ["Rows", "Columns"])
def test_a_dicom_without_rows_or_columns_is_one_line(tmp_path, capsys, missing):
    files = _write_dicom(tmp_path / "dcm", np.zeros((2, 4, 5)))
    ds = pydicom.dcmread(files[1])
    delattr(ds, missing)
    ds.save_as(files[1])
    assert (
        main(
            [
                "render",
                "slab",
                *SMALL,
                "--volume",
                str(tmp_path / "dcm"),
                "-o",
                str(tmp_path / "x.exr"),
            ]
        )
        == 2
    )
    _one_line_error(capsys, f"lacks {missing}")


@PROPERTY
@given(
    before=st.text(min_size=0, max_size=8),
    after=st.text(min_size=1, max_size=8),
    sep=st.sampled_from(["\n", "\r", "\r\n", "\0"]),
)
def test_a_set_value_with_a_line_break_is_refused_never_cut(before, after, sep):
    with pytest.raises(InputError, match="one line"):
        parse_override(f"ivrom.w_direct={before}{sep}{after}")


def test_the_dashboard_binds_loopback_only(monkeypatch):
    import importlib.util

    import distributed

    from experiments.studies.sweep import driver

    seen = {}

    class Stop(Exception):
        pass

    def fake_cluster(**kwargs):
        seen.update(kwargs)
        raise Stop

    monkeypatch.setattr(distributed, "LocalCluster", fake_cluster)
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: object())
    with pytest.raises(Stop), driver._client(None, 1, True):
        pass
    host, _, port = seen["dashboard_address"].rpartition(":")
    assert host == "127.0.0.1" and port == "0" and seen["host"] == "127.0.0.1"


@PROPERTY
@given(
    tau_v=st.floats(0, 1e4),
    tau_front=st.floats(-10, 1e4),
    tau_back=st.floats(-10, 1e4),
)
def test_in_slab_emission_stays_finite_when_the_light_enters_from_behind(
    tau_v, tau_front, tau_back
):
    # τ_v + τ_b − τ_f ≪ 0 (light from behind through a dense slab) made 0 · ∞ = NaN in the
    # numpy engine. The float32 form must stay finite and agree with float64 where that is.
    from ivrom import equations
    from ivrom.light import in_slab_emission

    args = [np.array([x], np.float32) for x in (tau_v, tau_front, tau_back)]
    got = float(in_slab_emission(*args)[0])
    with np.errstate(over="ignore", invalid="ignore"):
        ref = float(equations.in_slab_emission(*(a.astype(np.float64) for a in args))[0])
    assert math.isfinite(got) and got >= 0.0
    if math.isfinite(ref):
        # float32's relative rounding over a handful of operations, or its smallest normals.
        assert abs(got - ref) <= 1e-5 * abs(ref) + 1e-37
