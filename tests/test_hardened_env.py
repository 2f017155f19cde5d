"""The environment and the file system cannot make ivrom lie, lose a file or print a traceback
(issue 28, items 3-7): ``cache clear`` deletes only the cache's own entries, a killed
``compare --out`` never leaves old and new results side by side, baselines that would disable
``regress`` are bad input, file-system errors are one line with exit 2, the compiled-kernel
cache has its own folder and fails soft, thread variables out of range are ignored with one
warning, flags are finite and bounded, names reach matplotlib escaped and non-UTF-8 names
hash."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hardened import fresh as _fresh
from hardened import one_line_error as _one_line_error
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_hardened_cache import EIGHT, TINY, VARIANT, _result

from ivrom.cli import main
from ivrom.environment import MAX_THREADS, check_thread_variables

FAST = settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
RENDERS = settings(
    max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
SMALL = ["--set", "volume.shape=[6, 6, 6]", "--set", "camera.width=8", "--set", "camera.height=8"]


# -- cache clear: only the cache's own entries ------------------------------------------------
@FAST
@given(
    name=st.one_of(
        st.from_regex(r"[0-9a-f]{24}", fullmatch=True),
        st.from_regex(r"[A-Za-z0-9_-]{1,20}", fullmatch=True),
    ),
    marked=st.booleans(),
    where=st.sampled_from(["reference", "."]),
)
def test_cache_clear_deletes_only_entries_named_by_their_own_key(tmp_path, name, marked, where):
    """A user's reference (as `reference -o` writes it: unmarked) or a copy of an entry (marked,
    with another name or place) survives `cache clear` whatever its name; the entry at its own
    key in its own folder goes."""
    from ivrom.scene import load_scene
    from reference.cache import ENTRY_ATTRIBUTE, ReferenceCache, cache_request
    from reference.estimators import write_reference_exr

    root = _fresh(tmp_path)
    cache = ReferenceCache(root)
    request = cache_request(load_scene("slab", TINY), EIGHT, VARIANT)
    entry = cache.put(request, _result(request))
    user = root / where / f"{name}.exr"
    if user == entry:
        return
    user.parent.mkdir(exist_ok=True)
    if marked:
        shutil.copyfile(entry, user)
    else:
        write_reference_exr(user, _result(request))
    before = user.read_bytes()
    assert cache.clear() == 1
    assert not entry.exists()
    assert user.read_bytes() == before
    assert ENTRY_ATTRIBUTE  # the marker the copies carry or not


def test_reference_outputs_carry_no_cache_marker(tmp_path, capsys):
    """Fresh or from the cache, `reference -o` writes the same bytes, none marked."""
    from ivrom.exr import read_exr
    from reference.cache import ENTRY_ATTRIBUTE, ReferenceCache

    argv = ["reference", "slab", *SMALL, "--spp", "8", "--passes", "4", "--variant", VARIANT]
    argv += ["--cache-dir", str(tmp_path / "c")]
    assert main([*argv, "-o", str(tmp_path / "fresh.exr")]) == 0
    assert main([*argv, "-o", str(tmp_path / "hit.exr")]) == 0
    capsys.readouterr()
    assert (tmp_path / "fresh.exr").read_bytes() == (tmp_path / "hit.exr").read_bytes()
    assert ENTRY_ATTRIBUTE not in read_exr(tmp_path / "hit.exr")[1]
    shutil.copyfile(tmp_path / "hit.exr", tmp_path / "c" / "reference" / "mine.exr")
    assert main(["cache", "clear", "--cache-dir", str(tmp_path / "c")]) == 0
    assert (tmp_path / "c" / "reference" / "mine.exr").exists()
    assert ReferenceCache(tmp_path / "c").entries() == []


# -- compare --out killed: never old beside new -----------------------------------------------
_KILLED_WRITER = """
import os, signal, sys
from ivrom.atomic import atomic_folder, write_text_atomic
out, k, names = sys.argv[1], int(sys.argv[2]), sys.argv[3].split(",")
with atomic_folder(out) as work:
    for i, name in enumerate(names):
        if i == k:
            os.kill(os.getpid(), signal.SIGKILL)
        write_text_atomic(os.path.join(work, name), "new " + name)
"""


@settings(
    max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    old=st.lists(st.sampled_from(["metrics.json", "a.exr", "b.png", "notes.txt"]), unique=True),
    new=st.lists(st.sampled_from(["metrics.json", "a.exr", "b.png", "c.exr"]), unique=True,
                 min_size=1),
    k=st.integers(0, 4),
)  # fmt: skip
def test_a_killed_folder_write_never_leaves_old_results_beside_new(tmp_path, old, new, k):
    """SIGKILL (which nothing can catch) at any write: the folder is as it was, what is left
    beside it holds new files only, and the next run removes that and completes."""
    from ivrom.atomic import atomic_folder, write_text_atomic

    root = _fresh(tmp_path)
    out = root / "out"
    out.mkdir()
    for name in old:
        (out / name).write_text("old " + name)
    before = {p.name: p.read_text() for p in out.iterdir()}
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    run = subprocess.run(
        [sys.executable, "-c", _KILLED_WRITER, str(out), str(k), ",".join(new)], env=env
    )
    if k < len(new):
        assert run.returncode == -signal.SIGKILL
        assert {p.name: p.read_text() for p in out.iterdir()} == before
        for left in (p for p in root.iterdir() if p.name != "out"):
            assert all(f.read_text().startswith("new ") for f in left.rglob("*") if f.is_file())
    with atomic_folder(out) as work:
        for name in new:
            write_text_atomic(Path(work) / name, "new " + name)
    assert sorted(p.name for p in root.iterdir()) == ["out"]
    after = {p.name: p.read_text() for p in out.iterdir()}
    assert after == {**before, **{n: "new " + n for n in new}}


def test_an_undeletable_old_folder_is_said_once(tmp_path, monkeypatch, capsys):
    """An immutable file in the old folder cannot be deleted after the swap: the new folder is
    in place (exit 0 for the command) and one warning names what is left."""
    import ivrom.atomic as atomic

    out = tmp_path / "out"
    out.mkdir()
    (out / "locked.txt").write_text("immutable")
    real = os.unlink

    def refuse(path, *a, **kw):
        # shutil.rmtree unlinks by name relative to the folder's descriptor (dir_fd).
        in_old = ".tmp-" in str(path) or kw.get("dir_fd") is not None
        if os.path.basename(path) == "locked.txt" and in_old:
            raise PermissionError(errno.EPERM, "Operation not permitted", str(path))
        return real(path, *a, **kw)

    monkeypatch.setattr(atomic.os, "unlink", refuse)
    with atomic.atomic_folder(out) as work:
        atomic.write_text_atomic(Path(work) / "metrics.json", "{}")
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ivrom: warning: could not delete"), err
    assert (out / "metrics.json").exists() and (out / "locked.txt").exists()


# -- regress: baselines that would disable it -------------------------------------------------
BAD_NUMBERS = st.sampled_from(
    [float("inf"), float("-inf"), float("nan"), -1e-9, -1.0, "0.1", True, [0.1]]
)


@FAST
@given(
    row=st.sampled_from(["shadow", "ivrom", "absorption"]),
    metric=st.sampled_from(["relmse", "flip_hdr", "energy_ratio", "ssim", "relmse_corrected"]),
    field=st.sampled_from(["value", "sigma"]),
    bad=BAD_NUMBERS,
)
def test_a_baseline_that_would_disable_regress_is_bad_input(tmp_path, row, metric, field, bad):
    from experiments.checks.regress import SIGNED_METRICS, read_baseline
    from ivrom.errors import InputError

    source = Path(__file__).parent.parent / "experiments" / "baselines" / "default" / "slab.json"
    data = json.loads(source.read_text())
    entry = data["rows"][row]["metrics"].setdefault(metric, {"value": 0.5, "sigma": 0.01})
    entry[field] = bad
    path = _fresh(tmp_path) / "slab.json"
    path.write_text(json.dumps(data))
    signed_ok = (
        field == "value"
        and metric in SIGNED_METRICS
        and isinstance(bad, float)
        and np.isfinite(bad)
    )
    if signed_ok:
        assert read_baseline(path)["rows"][row]["metrics"][metric]["value"] == bad
    else:
        with pytest.raises(InputError, match=f"baseline {path}"):
            read_baseline(path)


def test_regress_on_a_baseline_with_infinite_sigma_exits_2_before_any_work(tmp_path, capsys):
    suite = tmp_path / "b" / "default"
    shutil.copytree(Path(__file__).parent.parent / "experiments" / "baselines" / "default", suite)
    data = json.loads((suite / "slab.json").read_text())
    data["rows"]["shadow"]["metrics"]["relmse"]["sigma"] = float("inf")
    (suite / "slab.json").write_text(json.dumps(data))
    assert main(["regress", "--baselines", str(tmp_path / "b"), "--case", "slab"]) == 2
    _one_line_error(capsys, "Infinity is not a number a baseline may hold")


# -- file-system errors: one line, exit 2, no output ------------------------------------------
FS_ERRORS = [errno.ENOSPC, errno.EROFS, errno.EBUSY, errno.ENOTDIR, errno.EDQUOT, errno.EIO]


@RENDERS
@given(err=st.sampled_from(FS_ERRORS), at=st.sampled_from(["png", "exr", "rename"]))
def test_a_filesystem_error_while_writing_is_one_line_and_leaves_no_output(
    tmp_path, capsys, monkeypatch, err, at
):
    import ivrom.atomic
    import ivrom.preview

    folder = _fresh(tmp_path)
    (folder / "o.exr").write_bytes(b"the old EXR")
    failure = OSError(err, os.strerror(err))
    if at == "png":
        monkeypatch.setattr(
            "matplotlib.image.imsave", lambda *a, **k: (_ for _ in ()).throw(failure)
        )
    elif at == "exr":
        monkeypatch.setattr(
            "ivrom.exr.OpenEXR.File", lambda *a, **k: (_ for _ in ()).throw(failure)
        )
    else:
        real = os.replace

        def replace(a, b, *x, **kw):
            if str(b).endswith(".png"):
                raise failure
            return real(a, b, *x, **kw)

        monkeypatch.setattr(ivrom.atomic.os, "replace", replace)
    argv = ["render", "slab", *SMALL, "-o", str(folder / "o.exr"), "--png", str(folder / "o.png")]
    assert main(argv) == 2
    _one_line_error(capsys, "cannot write")
    monkeypatch.undo()
    # The old EXR is as it was (put back where the PNG's rename failed after the EXR's); no
    # PNG, no temporary file.
    assert sorted(p.name for p in folder.iterdir()) == ["o.exr"]
    assert (folder / "o.exr").read_bytes() == b"the old EXR"
    assert ivrom.preview.write_png


def test_an_oserror_of_the_file_system_anywhere_is_one_line(tmp_path, capsys, monkeypatch):
    import experiments.comparison.report

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "x.png"))

    monkeypatch.setattr(experiments.comparison.report, "write_report", full)
    argv = ["compare", "slab", "--rows", "shadow", *SMALL, "--spp", "8", "--passes", "4"]
    argv += ["--variant", VARIANT, "--cache-dir", str(tmp_path / "c"), "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    _one_line_error(capsys, "No space left on device")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c"]


def test_a_mount_point_is_refused_as_an_output_folder_before_work(tmp_path, capsys, monkeypatch):
    import ivrom.atomic

    out = tmp_path / "mnt"
    out.mkdir()
    real = os.path.ismount
    monkeypatch.setattr(ivrom.atomic.os.path, "ismount", lambda p: p == str(out) or real(p))
    assert main(["compare", "slab", *SMALL, "--out", str(out)]) == 2
    _one_line_error(capsys, "is a mount point")


# -- flags finite and bounded -----------------------------------------------------------------
@FAST
@given(
    stops=st.one_of(
        st.sampled_from(["nan", "inf", "-inf", "1e308", "-1e308", "NaN", "65", "abc"]),
        st.floats(min_value=64.0001, max_value=1e300).map(repr),
    )
)
def test_stops_must_be_finite_and_bounded_and_nothing_is_written(tmp_path, capsys, stops):
    folder = _fresh(tmp_path)
    argv = ["render", "slab", *SMALL, "-o", str(folder / "o.exr"), "--png", str(folder / "o.png")]
    with pytest.raises(SystemExit) as e:
        main([*argv, f"--stops={stops}"])
    assert e.value.code == 2
    assert "--stops" in capsys.readouterr().err
    assert list(folder.iterdir()) == []


# -- the compiled-kernel cache: its own place, fail soft --------------------------------------
@FAST
@given(
    value=st.one_of(st.just("/dev/null"), st.from_regex(r"[A-Za-z0-9/._~-]{1,20}", fullmatch=True))
)
def test_the_kernel_folder_does_not_follow_the_reference_cache(monkeypatch, value):
    from ivrom.fused import kernel_cache

    monkeypatch.delenv("IVROM_KERNEL_CACHE", raising=False)
    before = kernel_cache.kernel_cache_dir()
    monkeypatch.setenv("IVROM_CACHE", value)
    assert kernel_cache.kernel_cache_dir() == before == Path.home() / ".cache" / "ivrom" / "numba"


@pytest.mark.skipif(
    bool(__import__("numba").core.config.CACHE_DIR),
    reason="NUMBA_CACHE_DIR chooses numba's locator",
)
@pytest.mark.parametrize("kind", ["file", "dev-null", "under-a-file"])
def test_an_unusable_kernel_folder_leaves_numba_s_locators_with_one_warning(
    tmp_path, monkeypatch, capsys, kind
):
    from ivrom.fused import kernel_cache
    from ivrom.fused.warp import warp_fused

    (tmp_path / "f").write_text("a file")
    where = {
        "file": tmp_path / "f",
        "dev-null": Path("/dev/null"),
        "under-a-file": tmp_path / "f" / "k",
    }
    monkeypatch.setenv("IVROM_KERNEL_CACHE", str(where[kind]))
    monkeypatch.setattr(kernel_cache, "_warned", set())
    kernel_cache.version_dir.cache_clear()
    try:
        fn = next(d for d in vars(sys.modules[warp_fused.__module__]).values()
                  if hasattr(d, "py_func"))  # fmt: skip
        for _ in range(2):
            assert (
                kernel_cache.KernelCacheLocator.from_function(
                    fn.py_func, fn.py_func.__code__.co_filename
                )
                is None
            )
    finally:
        kernel_cache.version_dir.cache_clear()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "compiled-kernel cache" in err[0] and "unusable" in err[0], err


@FAST
@given(
    # \xff is no pickle opcode: never a valid pickle by chance.
    damage=st.one_of(
        st.binary(max_size=64).map(lambda b: b"\xff" + b), st.just(b""), st.just(b"dir")
    ),
    part=st.sampled_from(["index", "data"]),
)
def test_a_damaged_kernel_file_is_removed_and_compiled_again_with_one_warning(
    tmp_path, monkeypatch, capsys, damage, part
):
    from numba.core import caching

    from ivrom.fused import kernel_cache

    folder = _fresh(tmp_path)
    monkeypatch.setenv("IVROM_KERNEL_CACHE", str(folder))
    monkeypatch.setattr(kernel_cache, "_warned", set())
    cache_file = caching.IndexDataCacheFile(str(folder / "k"), "f", "stamp")
    os.makedirs(folder / "k")
    target = Path(cache_file._index_path if part == "index" else cache_file._data_path("f-1"))
    if damage == b"dir":
        target.mkdir()
    else:
        target.write_bytes(damage)
    if part == "index":
        assert cache_file._load_index() == {}
    else:
        with pytest.raises(OSError):
            cache_file._load_data("f-1")
    assert not target.exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is damaged" in err[0], err


@pytest.mark.slow
def test_a_render_over_damaged_kernel_files_works_and_recovers(tmp_path):
    from ivrom.fused import kernel_cache

    source = kernel_cache.kernel_cache_dir()
    kernels = tmp_path / "numba"
    shutil.copytree(source, kernels)
    index = sorted(kernels.rglob("*warp*.nbi"))
    assert index
    for f in index:
        f.write_bytes(b"\x80\x04not a pickle")
    env = {
        **os.environ,
        "IVROM_KERNEL_CACHE": str(kernels),
        "PYTHONPATH": os.pathsep.join(sys.path),
    }
    argv = [
        sys.executable,
        "-m",
        "ivrom.cli",
        "render",
        "slab",
        *SMALL,
        "-o",
        str(tmp_path / "o.exr"),
    ]
    first = subprocess.run(argv, env=env, capture_output=True, text=True)
    assert first.returncode == 0, first.stderr
    assert first.stderr.count("ivrom: warning:") == 1 and "is damaged" in first.stderr
    second = subprocess.run(argv, env=env, capture_output=True, text=True)
    assert second.returncode == 0 and "warning" not in second.stderr, second.stderr


# -- thread variables -------------------------------------------------------------------------
@FAST
@given(
    name=st.sampled_from(["NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"]),
    value=st.one_of(
        st.integers(-(10**6), 10**7).map(str), st.text(max_size=6), st.sampled_from(["", " 4 "])
    ),
)
def test_a_thread_variable_out_of_range_is_ignored_with_one_warning(capsys, name, value):
    env = {name: value, "UNRELATED": "0"}
    removed = check_thread_variables(env)
    try:
        ok = 1 <= int(value.strip()) <= MAX_THREADS
    except ValueError:
        ok = False
    err = capsys.readouterr().err.strip().splitlines()
    if ok:
        assert env[name] == value and removed == [] and err == []
    else:
        assert name not in env and removed == [name] and len(err) == 1 and name in err[0]
    assert env["UNRELATED"] == "0"


def test_numba_num_threads_zero_costs_one_warning_not_a_traceback():
    env = {**os.environ, "NUMBA_NUM_THREADS": "0", "PYTHONPATH": os.pathsep.join(sys.path)}
    run = subprocess.run(
        [sys.executable, "-c", "import ivrom, numba; print(numba.config.NUMBA_NUM_THREADS)"],
        env=env,
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    assert run.stderr.count("ivrom: warning: NUMBA_NUM_THREADS='0'") == 1
    assert "Traceback" not in run.stderr and int(run.stdout) >= 1


# -- names: matplotlib and non-UTF-8 ----------------------------------------------------------
@FAST
@given(text=st.text(alphabet="ab $\\^_{}%#&", max_size=24))
def test_any_name_reaches_matplotlib_as_plain_text(text):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.figures import plain_text

    fig = plt.figure(figsize=(2, 1))
    try:
        t = fig.suptitle(plain_text(text))
        fig.canvas.draw()  # a mathtext parse error would raise here
        assert t.get_text().replace("\\$", "$") == text
    finally:
        plt.close(fig)


def test_a_non_utf8_volume_name_hashes_and_renders(tmp_path, capsys):
    from ivrom.scene import load_scene

    name = os.fsdecode(b"vol\xff\xfe.npy")
    np.save(tmp_path / "v.npy", np.ones((4, 5, 6), np.float32))
    os.rename(tmp_path / "v.npy", tmp_path / name)
    scene = load_scene("slab", [f"volume.source='{tmp_path / name}'", *TINY])
    assert len(scene.content_hash()) == 16
    argv = ["render", "slab", "--volume", str(tmp_path / name), "--set", "camera.width=8"]
    assert main([*argv, "--set", "camera.height=8", "-o", str(tmp_path / "o.exr")]) == 0
    capsys.readouterr()


# -- heldout and the sweep's base folder ------------------------------------------------------
def test_heldout_resolves_a_sweep_s_relative_volume_where_its_base_scene_was(tmp_path, monkeypatch):
    from experiments.studies.heldout import sweep_base_scene
    from experiments.studies.sweep.spec import load_sweep

    (tmp_path / "data").mkdir()
    np.save(tmp_path / "data" / "v.npy", np.ones((4, 5, 6), np.float32))
    (tmp_path / "data" / "scene.toml").write_text('[volume]\nsource = "v.npy"\n')
    spec_file = tmp_path / "data" / "s.toml"
    spec_file.write_text(
        f'base = "{tmp_path / "data" / "scene.toml"}"\n[axes]\n"camera.beta_deg" = [0, 30]\n'
    )
    spec = json.loads(json.dumps(load_sweep(spec_file).to_json()))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert sweep_base_scene(spec).volume_path().resolve() == (tmp_path / "data" / "v.npy")


def test_a_closing_cluster_is_quiet_and_the_levels_come_back():
    import logging

    from experiments.studies.sweep.driver import _SHUTDOWN_LOGGERS, _quiet_shutdown

    class NoWorkers:
        def run(self, fn):
            raise OSError("no workers")

    before = {n: logging.getLogger(n).level for n in _SHUTDOWN_LOGGERS}
    with _quiet_shutdown(NoWorkers()):
        assert all(logging.getLogger(n).level == logging.CRITICAL for n in _SHUTDOWN_LOGGERS)
    assert {n: logging.getLogger(n).level for n in _SHUTDOWN_LOGGERS} == before


@pytest.mark.parametrize(
    "argv",
    [
        ["render", "slab", "--stops", "nan"],
        ["render", "slab", "--stops", "1e308"],
        ["reference", "slab", "--spp", "nan", "-o", "x.exr"],
        ["reference", "slab", "--max-memory", "1e400", "-o", "x.exr"],
        ["compare", "--refine", "nan"],
        ["no-such-command"],
    ],
)
def test_a_bad_flag_is_one_line_and_exit_2(argv, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error:" in err[0] and "--help" in err[0], err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("where", ["inside a file", "on /proc"])
def test_a_cache_or_output_folder_that_cannot_be_made_is_refused_before_any_work(
    where, capsys, tmp_path, monkeypatch
):
    # Both were refused only after the reference had been rendered (hostile rerun of issue 28).
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("")
    bad = tmp_path / "afile" / "sub" if where == "inside a file" else Path("/proc/ivrom-test")
    tiny = ["--set", "camera.width=8", "--set", "camera.height=8", "--spp", "8", "--passes", "4"]
    monkeypatch.setenv("IVROM_CACHE", str(bad))
    assert main(["reference", "slab", *tiny, "-o", "r.exr"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"cache dir {bad}" in err[0], err
    monkeypatch.setenv("IVROM_CACHE", str(tmp_path / "cache"))
    assert main(["compare", "slab", "--rows", "shadow", *tiny, "--out", str(bad / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "output folder" in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]
