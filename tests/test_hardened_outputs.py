"""Outputs that destroy nothing (issue 16, item 2): an output that is not a regular file, that is
an input or another output is refused before any work (one line, exit 2); an error or a
catchable signal leaves no temporary file; ``compare --out`` completes or leaves the folder as it
was; two sweeps never share an ``--out``."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenEXR
import pytest
from hardened import one_line_error as _one_line_error
from test_sweep import sweep_file

from experiments.studies.sweep.results import LOCK_FILE, lock_sweep_folder
from ivrom.cli import main

VARIANT = "llvm_ad_rgb"
SMALL = ["--set", "volume.shape=[6, 6, 6]", "--set", "camera.width=6", "--set", "camera.height=6"]
REF = ["--spp", "8", "--passes", "4", "--variant", VARIANT]
COMPARE = [
    "slab",
    "--rows",
    "shadow",
    "--set",
    "volume.shape=[8, 8, 8]",
    "--set",
    "camera.width=12",
    "--set",
    "camera.height=12",
    *REF,
]


def _snapshot(folder: Path) -> dict[str, tuple]:
    """Every entry under ``folder``: its kind, bytes (files) or target (links), and inode."""
    out = {}
    for p in sorted(folder.rglob("*")):
        st = os.lstat(p)
        if p.is_symlink():
            what = ("link", os.readlink(p))
        elif p.is_fifo():
            what = ("fifo",)
        elif p.is_dir():
            what = ("dir",)
        else:
            what = ("file", p.read_bytes())
        out[str(p.relative_to(folder))] = (*what, st.st_ino)
    return out


def _scene_file(folder: Path, name: str = "scene.toml") -> Path:
    path = folder / name
    path.write_text(
        '[volume]\nsource = "slab"\nshape = [6, 6, 6]\n[camera]\nwidth = 6\nheight = 6\n'
    )
    return path


# -- outputs that are not regular files --------------------------------------------------------
def _make(kind: str, path: Path) -> None:
    target = path.parent / "target.txt"
    target.write_text("the link's target")
    if kind == "symlink":
        path.symlink_to(target)
    elif kind == "dangling-symlink":
        path.symlink_to(path.parent / "nowhere")
    elif kind == "fifo":
        os.mkfifo(path)
    elif kind == "directory":
        path.mkdir()
        (path / "inside.txt").write_text("kept")


KINDS = ["symlink", "dangling-symlink", "fifo", "directory"]
COMMANDS = {
    "render -o": lambda out: ["render", "slab", *SMALL, "-o", str(out)],
    "render --png": lambda out: ["render", "slab", *SMALL, "-o", str(out.parent / "a.exr"),
                                 "--png", str(out)],
    "reference -o": lambda out: ["reference", "slab", *SMALL, *REF, "-o", str(out),
                                 "--cache-dir", str(out.parent / "cache")],
    "calibrate --out": lambda out: ["calibrate", "slab", *SMALL, *REF, "--out", str(out),
                                    "--cache-dir", str(out.parent / "cache")],
}  # fmt: skip


@pytest.mark.parametrize("command", sorted(COMMANDS))
@pytest.mark.parametrize("kind", KINDS)
def test_an_existing_output_that_is_not_a_regular_file_is_refused(tmp_path, capsys, kind, command):
    out = tmp_path / "out.exr"
    _make(kind, out)
    before = _snapshot(tmp_path)
    assert main(COMMANDS[command](out)) == 2
    _one_line_error(capsys, f"output {out} is a")
    assert _snapshot(tmp_path) == before


def test_a_device_is_never_replaced(tmp_path, capsys):
    before = os.stat("/dev/null")
    assert main(["render", "slab", *SMALL, "-o", "/dev/null"]) == 2
    _one_line_error(capsys, "/dev/null")
    after = os.stat("/dev/null")
    assert os.path.exists("/dev/null") and (after.st_ino, after.st_rdev) == (
        before.st_ino,
        before.st_rdev,
    )


@pytest.mark.parametrize(
    "outputs", [["-o", "/proc/x.exr"], ["-o", "/proc/x.exr", "--png", "/proc/x.png"]]
)
def test_a_write_that_fails_names_the_output_not_its_temporary(capsys, outputs):
    # /proc accepts no new file (ENOENT at open), after every check that can run beforehand.
    assert main(["render", "slab", *SMALL, *outputs]) == 2
    line = _one_line_error(capsys, "cannot write /proc/x")
    assert ".tmp-" not in line, line


def test_a_compare_folder_that_is_a_file_or_fifo_is_refused(tmp_path, capsys):
    for name, make in (("file", lambda p: p.write_text("x")), ("fifo", os.mkfifo)):
        out = tmp_path / name
        make(out)
        assert main(["compare", *COMPARE, "--out", str(out), "--cache-dir", str(tmp_path)]) == 2
        _one_line_error(capsys, "is not a folder")
        assert out.exists() and not out.is_dir()


# -- outputs that are inputs or each other -----------------------------------------------------
def _alias(path: Path, how: str, tmp_path: Path) -> Path:
    """Another spelling of ``path``: the same string, through ``./..``, through a symlinked
    folder, or a hard link (a different name for the same inode)."""
    if how == "same":
        return path
    if how == "dotted":
        return path.parent / "." / ".." / path.parent.name / path.name
    if how == "symlinked-folder":
        link = tmp_path / "alias"
        if not link.exists():
            link.symlink_to(path.parent, target_is_directory=True)
        return link / path.name
    if how == "hardlink":
        other = path.parent / f"hard-{path.name}"
        os.link(path, other)
        return other
    raise AssertionError(how)


def _inputs(tmp_path: Path) -> dict[str, tuple[list[str], Path]]:
    """Commands and the input file each reads (arguments before the output flag)."""
    import nrrd

    data = tmp_path / "data"
    data.mkdir()
    scene = _scene_file(data)
    np.save(data / "v.npy", np.ones((6, 6, 6), dtype=np.float32))
    nrrd.write(
        str(data / "v.nhdr"),
        np.ones((6, 6, 6), dtype=np.float32),
        {"encoding": "raw"},
        detached_header=True,
        index_order="C",
    )
    return {
        "scene": (["render", str(scene)], scene),
        "volume": (["render", "slab", *SMALL, "--volume", str(data / "v.npy")], data / "v.npy"),
        "nhdr-data": (["render", "slab", *SMALL, "--volume", str(data / "v.nhdr")], data / "v.raw"),
        "reference-scene": (["reference", str(scene), *REF], scene),
        "calibrate-scene": (["calibrate", str(scene), *REF], scene),
    }


FLAG = {"render": "-o", "reference": "-o", "calibrate": "--out"}


@pytest.mark.parametrize("how", ["same", "dotted", "symlinked-folder", "hardlink"])
@pytest.mark.parametrize(
    "case", ["scene", "volume", "nhdr-data", "reference-scene", "calibrate-scene"]
)
def test_an_output_that_is_an_input_is_refused(tmp_path, capsys, case, how):
    argv, source = _inputs(tmp_path)[case]
    out = _alias(source, how, tmp_path)
    before = _snapshot(tmp_path)
    cache = [] if argv[0] == "render" else ["--cache-dir", str(tmp_path / "cache")]
    assert main([*argv, FLAG[argv[0]], str(out), *cache]) == 2
    _one_line_error(capsys, "refusing to overwrite it")
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("how", ["same", "dotted", "symlinked-folder", "hardlink"])
def test_two_outputs_of_one_command_that_are_one_file_are_refused(tmp_path, capsys, how):
    exr = tmp_path / "a.exr"
    exr.write_bytes(b"an old result")
    png = _alias(exr, how, tmp_path)
    before = _snapshot(tmp_path)
    assert main(["render", "slab", *SMALL, "-o", str(exr), "--png", str(png)]) == 2
    _one_line_error(capsys, "are the same file")
    assert _snapshot(tmp_path) == before


def test_a_compare_folder_that_is_an_input_or_holds_one_it_would_replace(tmp_path, capsys):
    cache = ["--cache-dir", str(tmp_path / "cache")]
    # The folder is the --volume (a DICOM folder would be): refused.
    vol = tmp_path / "vol.npy"
    np.save(vol, np.ones((6, 6, 6), dtype=np.float32))
    assert main(["compare", *COMPARE, "--volume", str(vol), "--out", str(vol), *cache]) == 2
    _one_line_error(capsys, "not a folder")
    # A scene inside the folder under a name compare writes: refused before any work.
    out = tmp_path / "out"
    out.mkdir()
    scene = _scene_file(out, "metrics.json")
    before = _snapshot(out)
    assert main(["compare", str(scene), "--rows", "shadow", *REF, "--out", str(out), *cache]) == 2
    _one_line_error(capsys, "refusing to overwrite it")
    assert _snapshot(out) == before
    # Under a row's name, found once the outputs are written: refused, the folder as it was.
    scene.rename(out / "ivrom_shadow.exr")
    before = _snapshot(out)
    scene = out / "ivrom_shadow.exr"
    assert main(["compare", str(scene), "--rows", "shadow", *REF, "--out", str(out), *cache]) == 2
    _one_line_error(capsys, "would replace the input")
    assert _snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir() if ".tmp-" in p.name) == []


# -- no temporary file after an error or a signal ----------------------------------------------
class _SignalledFile:
    """Stands in for ``OpenEXR.File``: writes half a file, then receives ``signum``."""

    signum = signal.SIGTERM

    def __init__(self, *args, **kwargs):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def write(self, out):
        # ivrom writes EXRs through a Python file object (ivrom.exr.write_exr).
        out.write(b"\x76\x2f\x31\x01" + b"\0" * 512)
        out.flush()
        os.kill(os.getpid(), self.signum)
        out.write(b"\0" * 512)


def _leftovers(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if ".tmp-" in p.name)


@pytest.mark.parametrize(
    ("signum", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 128 + signal.SIGTERM)]
)
@pytest.mark.parametrize("command", ["render", "reference"])
def test_a_signal_mid_write_leaves_no_temporary_file(
    tmp_path, capsys, monkeypatch, command, signum, status
):
    class Signalled(_SignalledFile):
        pass

    Signalled.signum = signum
    out = tmp_path / "out.exr"
    argv = {
        "render": ["render", "slab", *SMALL, "-o", str(out)],
        "reference": ["reference", "slab", *SMALL, *REF, "-o", str(out),
                      "--cache-dir", str(tmp_path / "cache")],
    }[command]  # fmt: skip
    with monkeypatch.context() as m:
        m.setattr(OpenEXR, "File", Signalled)
        assert main(argv) == status
    capsys.readouterr()
    assert not out.exists()
    assert _leftovers(tmp_path) == []
    # The handlers are the defaults again once the command is over.
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


# -- compare --out: all or nothing -------------------------------------------------------------
@pytest.fixture(scope="module")
def compare_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("compare-cache")


def _old_results(folder: Path) -> None:
    folder.mkdir()
    (folder / "metrics.json").write_text('{"old": true}\n')
    (folder / "ivrom_shadow.exr").write_bytes(b"old image")
    (folder / "notes.txt").write_text("the user's notes")
    (folder / "sub").mkdir()
    (folder / "sub" / "deep.txt").write_text("deeper")


@pytest.mark.parametrize("how", ["interrupt", "sigterm", "error"])
def test_a_compare_that_fails_leaves_its_existing_folder_as_it_was(
    tmp_path, capsys, monkeypatch, compare_cache, how
):
    import experiments.comparison.report

    out = tmp_path / "out"
    _old_results(out)
    before = _snapshot(out)
    real = experiments.comparison.report.write_report

    def fails_midway(comparison, folder, **kw):
        real(comparison, folder, **kw)  # every EXR, panel and report written, then:
        if how == "interrupt":
            raise KeyboardInterrupt
        if how == "sigterm":
            os.kill(os.getpid(), signal.SIGTERM)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(experiments.comparison.report, "write_report", fails_midway)
    argv = ["compare", *COMPARE, "--out", str(out), "--cache-dir", str(compare_cache)]
    # A full disk is the file system's refusal: one line, exit 2 (issue 28).
    expected = {"interrupt": 130, "sigterm": 128 + signal.SIGTERM, "error": 2}
    assert main(argv) == expected[how]
    capsys.readouterr()
    assert _snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_compare_that_completes_replaces_its_files_and_keeps_the_others(
    tmp_path, capsys, compare_cache
):
    import json

    out = tmp_path / "out"
    _old_results(out)
    argv = ["compare", *COMPARE, "--out", str(out), "--cache-dir", str(compare_cache)]
    assert main(argv) == 0
    capsys.readouterr()
    assert json.loads((out / "metrics.json").read_text())["rows"]
    assert (out / "ivrom_shadow.exr").read_bytes() != b"old image"
    assert (out / "notes.txt").read_text() == "the user's notes"
    assert (out / "sub" / "deep.txt").read_text() == "deeper"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    # The cached reference is untouched by a second run (a hit, not a rewrite).
    entries = sorted((compare_cache / "reference").glob("*.exr"))
    stamps = [os.stat(p).st_mtime_ns for p in entries]
    assert main(argv) == 0
    capsys.readouterr()
    assert [os.stat(p).st_mtime_ns for p in entries] == stamps


# -- sweep --out: one sweep at a time ----------------------------------------------------------
def test_a_second_sweep_on_one_folder_is_refused_naming_the_holder(tmp_path, capsys):
    spec = sweep_file(tmp_path, '"camera.beta_deg" = [0, 30]')
    out = tmp_path / "out"
    out.mkdir()
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from experiments.studies.sweep.results import lock_sweep_folder\n"
            f"with lock_sweep_folder({str(out)!r}):\n"
            "    print('locked', flush=True); sys.stdin.read()",
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert main(["sweep", str(spec), "--out", str(out)]) == 2
        _one_line_error(capsys, f"in use by another sweep (pid {holder.pid} on")
        assert not (out / "results.jsonl").exists()
    finally:
        holder.kill()  # SIGKILL: no clean-up in the holder; the kernel drops its lock
        holder.wait()
    # A killed holder leaves its lock file but not its lock: the folder is free again.
    assert (out / LOCK_FILE).exists()
    with lock_sweep_folder(out):
        with pytest.raises(Exception, match=f"pid {os.getpid()} on"):
            with lock_sweep_folder(out):
                pass
    assert not (out / LOCK_FILE).exists()
