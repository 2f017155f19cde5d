"""Sweeps on Dask: the sweep format, an embedded LocalCluster, an external scheduler and worker,
resuming after a kill, failed points, the [reference] table and the tracking analysis."""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from experiments.comparison.compare import ROW_NAMES
from experiments.studies.sweep.driver import run_sweep
from experiments.studies.sweep.results import RESULTS_FILE, SPEC_FILE, read_results
from experiments.studies.sweep.spec import load_sweep, point_id
from experiments.studies.tracking import analyse, plot_tracking
from ivrom.cli import main
from ivrom.errors import InputError
from ivrom.exr import read_exr
from ivrom.scene import load_scene
from reference.context import ReferenceContext

BIN = Path(sys.executable).parent

# A tiny phantom: 12³ voxels seen by 12 × 12 pixels at 16 spp; a point takes a fraction of a
# second once its worker has started Mitsuba.
TINY_SET = [
    "volume.shape=[12, 12, 12]",
    "volume.spacing=[5.0, 5.0, 5.0]",
    "camera.width=12",
    "camera.height=12",
    "reference.spp=16",
    "reference.passes=4",
]


def sweep_file(folder: Path, axes: str, *, extra_set=(), mode="product", name="s") -> Path:
    path = folder / f"{name}.toml"
    lines = [
        'base = "phantom"',
        f'mode = "{mode}"',
        "set = " + json.dumps([*TINY_SET, *extra_set]),
        "[axes]",
        axes,
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


def lines_of(out: Path) -> list[dict]:
    return [json.loads(x) for x in (out / RESULTS_FILE).read_text().splitlines()]


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory) -> Path:
    """One reference cache for the module: the variant probe runs once."""
    return tmp_path_factory.mktemp("cache")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=15)


@pytest.fixture(scope="module")
def scheduler(tmp_path_factory):
    """A ``dask scheduler`` and one ``dask worker`` (one thread) on 127.0.0.1, stopped after the
    module's tests."""
    from distributed import Client

    folder = tmp_path_factory.mktemp("dask")
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    commands = [
        [BIN / "dask", "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
        [
            *(BIN / "dask", "worker", address, "--host", "127.0.0.1", "--nthreads", "1"),
            *("--nworkers", "1", "--no-dashboard", "--local-directory", str(folder)),
        ],
    ]
    procs = []
    try:
        for name, command in zip(("scheduler", "worker"), commands, strict=True):
            with open(folder / f"{name}.log", "w") as log:
                procs.append(
                    subprocess.Popen(
                        command, cwd=folder, env=env, stdout=subprocess.DEVNULL, stderr=log
                    )
                )
        deadline = time.monotonic() + 60
        while True:
            try:
                with Client(address, timeout="5s") as c:
                    c.wait_for_workers(1, timeout=60)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.3)
        yield address
    finally:
        for p in reversed(procs):
            _stop(p)


# -- the sweep file -----------------------------------------------------------------------------
def test_product_zip_ids_and_quick(tmp_path):
    axes = '"camera.beta_deg" = [0, 30, 60]\n"ivrom.w_indirect" = [0.5, 1.0, 2.0]'
    spec = load_sweep(sweep_file(tmp_path, axes))
    points = spec.points()
    assert len(points) == 9
    assert points[1].params == {"camera.beta_deg": 0, "ivrom.w_indirect": 1.0}
    assert len({p.id for p in points}) == 9
    # Ids are stable across loads and survive adding a value to an axis.
    grown = load_sweep(
        sweep_file(tmp_path, axes.replace("[0, 30, 60]", "[0, 30, 60, 90]"), name="g")
    )
    assert {p.id for p in points} < {p.id for p in grown.points()}
    assert points[0].id == point_id(spec.base_scene.content_hash(), points[0].params)
    zipped = load_sweep(sweep_file(tmp_path, axes, mode="zip", name="z")).points()
    assert [p.params["ivrom.w_indirect"] for p in zipped] == [0.5, 1.0, 2.0]
    assert [p.params["camera.beta_deg"] for p in zipped] == [0, 30, 60]
    quick = spec.quick_version()
    assert quick.points()[0].params == {"camera.beta_deg": 0, "ivrom.w_indirect": 0.5}
    assert len(quick.points()) == 4
    tracking = load_sweep(Path(__file__).parent.parent / "experiments/sweeps/tracking.toml")
    assert len(tracking.points()) >= 12
    q = tracking.quick_version()
    assert len(q.points()) == 8 and q.base_scene.reference.spp == 32
    assert {a.key for a in tracking.axes} == {
        "transfer.albedo",
        "transfer.sigma_t",
        "light.direction",
    }


def test_an_axis_names_a_model_setting_either_way(tmp_path):
    flat = load_sweep(sweep_file(tmp_path, '"ivrom.kniss_cone_deg" = [10, 20]', name="f"))
    table = load_sweep(sweep_file(tmp_path, '"ivrom.kniss.cone_deg" = [10, 20]', name="t"))
    assert [a.key for a in table.axes] == ["ivrom.kniss_cone_deg"]
    assert table.axes[0].name == "ivrom.kniss.cone_deg"
    assert [p.params for p in table.points()] == [p.params for p in flat.points()]
    assert [p.id for p in table.points()] == [p.id for p in flat.points()]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('base = "phantom"\nfoo = 1', "unknown key 'foo'"),
        ('base = "phantom"\nmode = "grid"', "mode must be one of product, zip"),
        ('base = "nosuch"', "unknown scene 'nosuch'"),
        ('base = "phantom"\n[axes]\n"camera.nosuch" = [1]', "unknown key camera.nosuch"),
        ('base = "phantom"\n[axes]\n"cam.beta_deg" = [1]', "unknown table [cam]"),
        ('base = "phantom"\n[axes]\ncamera.beta_deg = [1]', "quote dotted keys"),
        ('base = "phantom"\n[axes]\n"camera.beta_deg" = []', "non-empty list"),
        (
            'base = "phantom"\nmode = "zip"\n[axes]\n"camera.beta_deg" = [1, 2]\n'
            '"camera.alpha_deg" = [1]',
            "axes of one length",
        ),
        (
            'base = "phantom"\n[axes]\n"camera.beta_deg" = [1, 2]\n'
            '[labels]\n"camera.beta_deg" = { values = [1] }',
            "values must be 2 numbers",
        ),
        ('base = "phantom"\nset = ["camera.width=-1"]', "camera.width must be in"),
        (
            'base = "phantom"\n[axes]\n"ivrom.kniss.cone" = [1]',
            "axis 'ivrom.kniss.cone': unknown key ivrom.kniss.cone (did you mean cone_deg?)",
        ),
        ("base = [", "malformed TOML"),
    ],
)
def test_bad_sweep_files_are_one_line_errors(tmp_path, capsys, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text + "\n")
    with pytest.raises(InputError, match=__import__("re").escape(message)):
        load_sweep(path)
    assert main(["sweep", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not (tmp_path / "o" / RESULTS_FILE).exists()


def test_cluster_options_are_checked(tmp_path, capsys, monkeypatch):
    path = sweep_file(tmp_path, '"camera.beta_deg" = [0]')
    import importlib.util

    find_spec = importlib.util.find_spec
    # Only bokeh is missing: the command line finds its own commands' packages the same way.
    monkeypatch.setattr(
        "importlib.util.find_spec",
        lambda name, *a: None if name == "bokeh" else find_spec(name, *a),
    )
    assert main(["sweep", str(path), "--dashboard", "--out", str(tmp_path / "d")]) == 2
    assert "--dashboard needs the bokeh package" in capsys.readouterr().err
    monkeypatch.undo()
    assert main(["sweep", str(path), "--scheduler", "tcp://127.0.0.1:1", "--workers", "2"]) == 2
    assert "embedded cluster" in capsys.readouterr().err
    assert main(["sweep", str(path), "--scheduler", "localhost", "--out", str(tmp_path / "o")]) == 2
    assert "expected tcp://HOST:PORT" in capsys.readouterr().err


def test_truncated_last_line_is_ignored_and_repaired(tmp_path):
    path = tmp_path / RESULTS_FILE
    whole = json.dumps({"id": "a", "status": "ok"})
    path.write_text(whole + "\n" + '{"id": "b", "sta')
    assert list(read_results(path)) == ["a"]
    assert path.read_text().endswith('"sta')
    assert list(read_results(path, repair=True)) == ["a"]
    assert path.read_text() == whole + "\n"


# -- [reference] --------------------------------------------------------------------------------
def test_reference_table_validates_like_the_reference():
    from reference.estimators import reference_scene as ref_scene
    from reference.settings import MIN_PASSES, ReferenceSettings

    scene = load_scene("phantom", ["reference.spp=64", "reference.passes=4", "reference.seed=3"])
    r = ReferenceSettings.from_scene(scene)
    assert (r.spp, r.passes, r.seed, r.max_depth) == (64, 4, 3, -1)
    for field, bad in (
        ("passes", MIN_PASSES - 1),
        ("spp", 2),
        ("seed", -1),
        ("max_depth", 1),
    ):
        with pytest.raises(InputError, match=f"reference.{field} "):
            load_scene("phantom", [f"reference.{field}={bad}"])
        with pytest.raises(InputError, match=f"reference setting {field} "):
            ReferenceSettings(**{field: bad})
    edge = load_scene("phantom", [f"reference.passes={MIN_PASSES}", "reference.max_depth=2"])
    at_edge = ReferenceSettings.from_scene(edge).replace(spp=MIN_PASSES)
    assert (at_edge.spp, at_edge.passes, at_edge.max_depth) == (MIN_PASSES, MIN_PASSES, 2)
    # The reference scene leaves [reference] out: its settings enter the cache key on their own.
    assert ref_scene(scene).content_hash() == ref_scene(load_scene("phantom")).content_hash()


def test_cache_key_ignores_the_reference_table():
    from reference.cache import cache_key
    from reference.settings import ReferenceSettings

    settings = ReferenceSettings(spp=16, passes=4, seed=0)
    base = load_scene("phantom")
    key = cache_key(base, settings, "scalar_rgb")
    assert cache_key(base.with_overrides(["reference.seed=0"]), settings, "scalar_rgb") == key
    assert cache_key(base.with_overrides(["reference.spp=64"]), settings, "scalar_rgb") == key
    assert cache_key(base, settings.replace(seed=1), "scalar_rgb") != key


def test_reference_and_compare_take_their_defaults_from_the_scene(tmp_path, capsys, cache_dir):
    from reference.cli import reference_settings
    from reference.settings import ReferenceSettings

    scene = load_scene("phantom", ["reference.spp=24", "reference.seed=5"])
    given = argparse.Namespace(spp=None, passes=6, seed=None, max_depth=None)
    assert reference_settings(given, scene) == ReferenceSettings(spp=24, passes=6, seed=5)
    sets = []
    for item in ["camera.width=8", "camera.height=8", "reference.spp=8", "reference.passes=4"]:
        sets += ["--set", item]
    out = tmp_path / "r.exr"
    args = ["reference", "slab", *sets, "-o", str(out), "--cache-dir", str(cache_dir), "--json"]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert (summary["spp"], summary["passes"]) == (8, 4)
    assert main([*args, "--spp", "12"]) == 0
    assert json.loads(capsys.readouterr().out)["spp"] == 12
    folder = tmp_path / "cmp"
    cmp = ["compare", "slab", *sets, "--rows", "shadow", "--out", str(folder)]
    assert main([*cmp, "--cache-dir", str(cache_dir), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert (data["reference"]["spp"], data["reference"]["passes"]) == (8, 4)
    capped = [*cmp, "--set", "reference.max_depth=5", "--cache-dir", str(cache_dir), "--json"]
    assert main(capped) == 0
    capsys.readouterr()
    _, header = read_exr(folder / "reference.exr")
    assert header["reference"]["max_depth"] == {"single": 2, "multiple": 5}


# -- running sweeps -----------------------------------------------------------------------------
def test_four_points_on_the_embedded_local_cluster(tmp_path, capsys, cache_dir):
    """The CLI's default: an embedded LocalCluster of processes. Points that differ only in
    [ivrom] share a reference: it is rendered once, the other point reads it from the cache."""
    path = sweep_file(
        tmp_path,
        '"camera.beta_deg" = [0, 30]\n"ivrom.w_indirect" = [0.5, 2.0]',
        extra_set=["reference.seed=21"],  # references of its own, whatever ran before
    )
    out = tmp_path / "out"
    code = main(
        ["sweep", str(path), "--out", str(out), "--cache-dir", str(cache_dir), "--json", "--plot"]
    )
    summary = json.loads(capsys.readouterr().out)
    assert code == 0, summary
    assert (summary["total"], summary["ran"], summary["ok"], summary["failed"]) == (4, 4, 4, 0)
    assert summary["workers"] == min(2, os.cpu_count())
    assert summary["scheduler"].startswith("tcp://127.0.0.1:")
    records = lines_of(out)
    assert len(records) == 4 and {r["status"] for r in records} == {"ok"}
    assert {r["index"] for r in records} == {0, 1, 2, 3}
    for r in records:
        assert r["worker"].startswith("tcp://127.0.0.1:")
        assert r["threads"] >= 1 and r["seconds"] > 0
        assert set(r["rows"]) == set(ROW_NAMES)
        for row in r["rows"].values():
            assert row["metrics"]["relmse"] > 0
            assert row["energy"]["reference"] > 0 and row["energy"]["ivrom"] >= 0
    by_beta: dict[float, list[dict]] = {}
    for r in records:
        by_beta.setdefault(r["params"]["camera.beta_deg"], []).append(r)
    for group in by_beta.values():
        assert len({r["reference"]["key"] for r in group}) == 1
        assert sorted(r["reference"]["cached"] for r in group) == [False, True]
    # IVROM's indirect weight moves the indirect row only: its energy doubles with w_indirect
    # (up to the clipping of w_I at 1), the shadow row does not move.
    low, high = sorted(by_beta[0], key=lambda r: r["params"]["ivrom.w_indirect"])
    assert low["rows"]["shadow"]["energy"] == high["rows"]["shadow"]["energy"]
    assert high["rows"]["indirect"]["energy"]["ivrom"] > low["rows"]["indirect"]["energy"]["ivrom"]
    spec = json.loads((out / SPEC_FILE).read_text())
    assert [p["id"] for p in spec["points"]] == [p.id for p in load_sweep(path).points()]
    assert (out / "tracking.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert set(summary["tracking"]["parts"]) == {"shadow", "direct", "indirect", "ivrom"}
    # A rerun finds everything done and starts no cluster.
    assert main(["sweep", str(path), "--out", str(out), "--cache-dir", str(cache_dir)]) == 0
    assert "4 already done, 0 run now" in capsys.readouterr().out
    assert len(lines_of(out)) == 4


def test_a_bad_point_fails_alone_and_is_retried_on_request(tmp_path, scheduler, cache_dir):
    path = sweep_file(tmp_path, '"camera.width" = [12, -3, 10]', extra_set=["reference.seed=22"])
    spec = load_sweep(path)
    out = tmp_path / "out"
    s = run_sweep(
        spec, out, scheduler=scheduler, context=ReferenceContext(cache_dir, progress=False)
    )
    assert (s.total, s.ok, s.failed, s.workers) == (3, 2, 1, 1)
    records = {r["params"]["camera.width"]: r for r in lines_of(out)}
    assert records[-3]["status"] == "failed"
    assert "camera.width must be in" in records[-3]["error"]
    assert records[-3]["worker"].startswith("tcp://127.0.0.1:")
    assert records[12]["status"] == records[10]["status"] == "ok"
    again = run_sweep(
        spec, out, scheduler=scheduler, context=ReferenceContext(cache_dir, progress=False)
    )
    assert (again.skipped, again.ran) == (3, 0)
    retried = run_sweep(
        spec,
        out,
        scheduler=scheduler,
        context=ReferenceContext(cache_dir, progress=False),
        retry_failed=True,
    )
    assert (retried.skipped, retried.ran, retried.failed) == (2, 1, 1)
    assert len(lines_of(out)) == 4
    fresh = run_sweep(
        spec,
        out,
        scheduler=scheduler,
        context=ReferenceContext(cache_dir, progress=False),
        fresh=True,
    )
    assert (fresh.skipped, fresh.ran, fresh.failed) == (0, 3, 1)
    assert len(lines_of(out)) == 3


def test_a_killed_sweep_resumes_without_recomputing_finished_points(tmp_path, scheduler, cache_dir):
    """The CLI against the external scheduler, killed (SIGKILL) once two points are written;
    the rerun runs only the rest, and a line cut off mid-write is dropped first."""
    axes = '"camera.beta_deg" = [0, 10, 20, 30, 40, 50, 60, 70]'
    path = sweep_file(tmp_path, axes, extra_set=["reference.spp=96", "reference.seed=11"])
    out = tmp_path / "out"
    cmd = [BIN / "ivrom", "sweep", str(path), "--scheduler", scheduler, "--out", str(out)]
    proc = subprocess.Popen(
        [*cmd, "--cache-dir", str(cache_dir), "--no-progress"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    results = out / RESULTS_FILE
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if results.is_file() and results.read_text().count("\n") >= 2:
                break
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        _stop(proc)
    assert proc.returncode == -signal.SIGKILL
    before = lines_of(out)
    assert 2 <= len(before) < 8, "the sweep was not killed midway"
    with open(results, "a") as f:
        f.write('{"id": "cut-off')
    spec = load_sweep(path)
    s = run_sweep(
        spec, out, scheduler=scheduler, context=ReferenceContext(cache_dir, progress=False)
    )
    assert (s.total, s.skipped, s.ran, s.failed) == (8, len(before), 8 - len(before), 0)
    after = lines_of(out)
    assert after[: len(before)] == before
    assert len(after) == 8 and len({r["id"] for r in after}) == 8
    assert {r["run"] for r in after[len(before) :]} != {r["run"] for r in before}


# -- the tracking analysis ----------------------------------------------------------------------
def _record(i, albedo, e_ref, e_iv):
    rows = {
        part: {
            "metrics": {"relmse": 0.1},
            "energy": {"ivrom": e_iv[part], "reference": e_ref, "reference_stderr": 1e-4},
        }
        for part in ("shadow", "direct", "indirect", "ivrom")
    }
    return {"id": str(i), "status": "ok", "numbers": {"a": albedo}, "rows": rows}


def test_tracking_numbers_on_known_energies(tmp_path):
    albedo = np.array([0.1, 0.4, 0.7, 0.9, 0.99])
    e_ref = 0.02 * albedo / (1 - 0.8 * albedo)
    records = [
        _record(
            i,
            float(a),
            float(e),
            {
                "shadow": 0.5 * float(e),  # biased but tracking perfectly
                "direct": 0.01,  # not tracking at all
                "indirect": float(e) ** 0.5,  # half the relative change
                "ivrom": float(e) * (1 + float(a)),  # error growing with albedo
            },
        )
        for i, (a, e) in enumerate(zip(albedo, e_ref, strict=True))
    ]
    spec = {
        "name": "t",
        "axes": [{"key": "a", "name": "albedo", "numbers": albedo.tolist()}],
        "points": [{"id": str(i)} for i in range(5)],
    }
    result = analyse(spec, records)
    shadow, direct, indirect, ivrom = (result["parts"][k] for k in result["parts"])
    assert shadow["log_slope"] == pytest.approx(1.0)
    assert shadow["log_r"] == pytest.approx(1.0)
    assert shadow["ratio"]["median"] == pytest.approx(0.5)
    assert shadow["axes"]["a"]["r"] is None  # the ratio does not move
    assert direct["log_slope"] == pytest.approx(0.0, abs=1e-12)
    assert indirect["log_slope"] == pytest.approx(0.5)
    assert ivrom["axes"]["a"]["r"] > 0.95
    assert ivrom["axes"]["a"]["median_ratio"]["0.99"] == pytest.approx(1.99)
    folder = tmp_path / "sweep"
    folder.mkdir()
    (folder / SPEC_FILE).write_text(json.dumps(spec))
    (folder / RESULTS_FILE).write_text("".join(json.dumps(r) + "\n" for r in records))
    png, js, _ = plot_tracking(folder)
    assert png.read_bytes()[:4] == b"\x89PNG" and json.loads(js.read_text())["ok"] == 5
    assert "<svg" in png.with_suffix(".svg").read_text()
    assert main(["plot", str(tmp_path)]) == 2
