"""``ivrom bench``: what IVROM's speed buys, measured side by side on this machine.

Sections of ``bench.json`` (docs/design.md §7 for the anchors):

- ``paper_workload``: the seed's Table 1 case, a 512×512×377 12-bit phantom at 512², 12 views
  (α = −90°, β = 0°, 30°, …, 330°): preprocessing, per-frame seconds for ``blinn-phong``,
  ``direct`` and ``ivrom``, their ratio and the peak RSS, in a child process of its own so that
  the RSS is this workload's alone;
- ``time_vs_error``: IVROM at several quality settings and Mitsuba at 1 … N spp, each point
  ``(seconds, relMSE against a converged reference)`` per decomposed row
  (:data:`experiments.comparison.compare.ROWS`), and ``equal_error_ratio``: Mitsuba's seconds to
  reach IVROM's error over IVROM's seconds, per row;
- ``skipping``: each exact shortcut on and off, alternated, with repeats;
- ``scaling``: frame time against voxel and pixel counts, with fitted exponents;
- ``reference_speed``: Mitsuba's paths per second on the phantom, llvm against scalar;
- ``peers``: other volume renderers on the paper workload's volume, image and views, alternated
  with IVROM's ``blinn-phong`` and ``ivrom`` frames (:mod:`experiments.performance.peers`): per peer
  its per-frame seconds, preprocessing, threads, IVROM's frames measured beside it and the ratios
  IVROM / peer, or ``{"skipped": reason}`` where the peer cannot run here;
- ``engine_candidates``: the engines that were candidates for the fast engine
  (:mod:`experiments.performance.engine_candidates`: DrJit's LLVM backend) beside the fused engine
  on the paper workload's volume, alternated: per-frame seconds, the ratio and the largest
  difference between their images, or ``{"skipped": reason}``.

Every ratio is measured in one run with its two sides alternated, repeated (min and median kept):
the machine is shared and noisy. Mitsuba timings exclude JIT compilation (a warm-up render at the
same settings first) and force evaluation before the clock stops (docs/design.md §4).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ivrom import load_scene, prepare, render
from ivrom.render import FastPaths, prepare_view
from ivrom.scene import Scene

if TYPE_CHECKING:
    from reference.context import ReferenceContext

__all__ = [
    "PRESETS",
    "BenchConfig",
    "bench_schema",
    "plot_bench",
    "run_bench",
    "scaling_figure",
    "skipping_figure",
    "time_vs_error_figure",
    "validate_bench_json",
]

#: The seed's Table 1 (Pentium 4, C++, 512×512×377 12-bit CT), seconds.
SEED_TABLE_1 = {
    "ivrom_frame_s": 2.859,
    "ivrom_preprocess_s": 17.267,
    "blinn_phong_frame_s": 1.347,
    "blinn_phong_preprocess_s": 16.974,
    "ratio_ivrom_over_blinn_phong": 2.12,
}
PAPER_MODELS = ("blinn-phong", "direct", "ivrom")
#: IVROM's models timed beside each peer.
PEER_MODELS = ("blinn-phong", "ivrom")


@dataclass(frozen=True)
class BenchConfig:
    """Sizes and repeats of one bench run (see :data:`PRESETS`).

    Shapes are ``[z, y, x]`` voxels, images square with side ``*_px``.
    """

    name: str
    paper_shape: tuple[int, int, int]
    paper_px: int
    paper_views: int
    paper_storage: str
    paper_float32: bool
    paper_engines: int
    tve_shape: tuple[int, int, int]
    tve_px: int
    tve_reference_spp: int
    tve_spp: tuple[int, ...]
    tve_settings: tuple[tuple[float, float, str], ...]
    skip_shape: tuple[int, int, int]
    skip_px: int
    skip_views: int
    reference_skip_spp: int
    scaling_voxels: tuple[int, ...]
    scaling_voxels_px: int
    scaling_pixels: tuple[int, ...]
    scaling_pixels_n: int
    speed_shape: tuple[int, int, int]
    speed_px: int
    speed_spp: dict
    frames_shape: tuple[int, int, int]
    frames_px: int
    frames_views: int
    levels_shape: tuple[int, int, int]
    levels_px: int
    repeats: int


_SETTINGS_FULL = (
    (1.0, 1.0, "float32"),
    (0.5, 1.0, "float32"),
    (2.0, 1.0, "float32"),
    (4.0, 1.0, "float32"),
    (1.0, 0.5, "float32"),
    (1.0, 0.25, "float32"),
    (1.0, 1.0, "float16"),
    (2.0, 0.5, "float32"),
    (4.0, 0.5, "float32"),
    (4.0, 0.25, "float32"),
    (2.0, 0.5, "float16"),
)

#: The bench's sections, in the order they run (``ivrom bench --sections``).
SECTIONS = ("paper", "frames", "tve", "skipping", "scaling", "speed", "peers", "candidates")

PRESETS: dict[str, BenchConfig] = {
    "full": BenchConfig(
        name="full",
        paper_shape=(377, 512, 512),
        paper_px=512,
        paper_views=12,
        paper_storage="float16",
        paper_float32=True,
        paper_engines=2,
        tve_shape=(94, 128, 128),
        tve_px=128,
        tve_reference_spp=8192,
        tve_spp=(1, 2, 4, 8, 16, 32, 64, 128, 256, 512),
        tve_settings=_SETTINGS_FULL,
        skip_shape=(188, 256, 256),
        skip_px=256,
        skip_views=12,
        reference_skip_spp=64,
        scaling_voxels=(64, 128, 256, 512),
        scaling_voxels_px=256,
        scaling_pixels=(64, 128, 256, 512),
        scaling_pixels_n=128,
        speed_shape=(64, 64, 64),
        speed_px=128,
        speed_spp={"llvm_ad_rgb": 64, "scalar_rgb": 4},
        frames_shape=(94, 128, 128),
        frames_px=128,
        frames_views=12,
        levels_shape=(64, 64, 64),
        levels_px=128,
        repeats=3,
    ),
    "quick": BenchConfig(
        name="quick",
        paper_shape=(94, 128, 128),
        paper_px=128,
        paper_views=12,
        paper_storage="float16",
        paper_float32=False,
        paper_engines=1,
        tve_shape=(48, 64, 64),
        tve_px=64,
        tve_reference_spp=2048,
        tve_spp=(1, 4, 16, 64, 256),
        tve_settings=_SETTINGS_FULL[:7],
        skip_shape=(64, 96, 96),
        skip_px=96,
        skip_views=12,
        reference_skip_spp=16,
        scaling_voxels=(32, 48, 64, 96),
        scaling_voxels_px=96,
        scaling_pixels=(32, 64, 128),
        scaling_pixels_n=48,
        speed_shape=(32, 32, 32),
        speed_px=32,
        speed_spp={"llvm_ad_rgb": 16, "scalar_rgb": 2},
        frames_shape=(47, 64, 64),
        frames_px=64,
        frames_views=6,
        levels_shape=(32, 32, 32),
        levels_px=64,
        repeats=2,
    ),
    "tiny": BenchConfig(
        name="tiny",
        paper_shape=(12, 16, 16),
        paper_px=16,
        paper_views=2,
        paper_storage="float16",
        paper_float32=False,
        paper_engines=1,
        tve_shape=(12, 16, 16),
        tve_px=16,
        tve_reference_spp=64,
        tve_spp=(1, 4),
        tve_settings=((1.0, 1.0, "float32"), (2.0, 0.5, "float16")),
        skip_shape=(12, 16, 16),
        skip_px=16,
        skip_views=2,
        reference_skip_spp=4,
        scaling_voxels=(8, 16),
        scaling_voxels_px=16,
        scaling_pixels=(8, 16),
        scaling_pixels_n=12,
        speed_shape=(8, 8, 8),
        speed_px=8,
        speed_spp={"llvm_ad_rgb": 4},
        frames_shape=(12, 16, 16),
        frames_px=16,
        frames_views=2,
        levels_shape=(8, 8, 8),
        levels_px=8,
        repeats=1,
    ),
}


# -- provenance ------------------------------------------------------------------------------
def machine_info() -> dict[str, Any]:
    """CPU model, core count, memory and platform."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gb = None
    try:
        mem_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError, AttributeError):
        pass
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {
        "cpu_model": cpu,
        "cores": os.cpu_count(),
        "memory_gb": None if mem_gb is None else round(mem_gb, 1),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "load_average_at_start": load,
    }


def versions() -> dict[str, Any]:
    """Package versions and the git commit of this tree (``dirty`` if it has changes)."""
    import numba
    import scipy

    from ivrom import __version__

    out: dict[str, Any] = {
        "ivrom": __version__,
        "numpy": np.__version__,
        "numba": numba.__version__,
        "scipy": scipy.__version__,
    }
    try:
        import drjit
        import mitsuba

        out["mitsuba"], out["drjit"] = mitsuba.__version__, drjit.__version__
    except ImportError:  # pragma: no cover - both are dependencies
        pass
    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        out["commit"] = commit + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        out["commit"] = None
    return out


# -- helpers ---------------------------------------------------------------------------------
def _phantom(shape, px: int, *extra: str) -> Scene:
    return load_scene(
        "phantom",
        [
            f"volume.shape=[{shape[0]}, {shape[1]}, {shape[2]}]",
            f"camera.width={px}",
            f"camera.height={px}",
            *extra,
        ],
    )


def _stats(xs: list[float]) -> dict[str, float]:
    return {"min": min(xs), "median": statistics.median(xs), "max": max(xs)}


def _side_by_side(on, off, repeats: int) -> dict[str, Any]:
    """Time ``on()`` and ``off()`` alternately ``repeats`` times (each returns its seconds and
    an image); min and median of each, their ratio and the images' largest difference."""
    t_on, t_off = [], []
    img_on = img_off = None
    for _ in range(repeats):
        s, img_on = on()
        t_on.append(s)
        s, img_off = off()
        t_off.append(s)
    out = {
        "on_s": min(t_on),
        "off_s": min(t_off),
        "on_median_s": statistics.median(t_on),
        "off_median_s": statistics.median(t_off),
        "speedup": min(t_off) / min(t_on) if min(t_on) > 0 else None,
        "repeats": repeats,
    }
    if img_on is not None and img_off is not None:
        scale = float(np.abs(img_off).max()) or 1.0
        out["max_abs_diff_over_max"] = float(np.abs(img_on - img_off).max() / scale)
    return out


def _loglog_fit(x: list[float], y: list[float]) -> float | None:
    """Slope of ``log y`` against ``log x`` (least squares)."""
    if len(x) < 2:
        return None
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


# -- a: the paper workload -------------------------------------------------------------------
def paper_views(n: int) -> list[float]:
    """β of the seed's views: 0°, 30°, … (n of them, 360° / 12 apart)."""
    return [30.0 * i for i in range(n)]


def _paper_child(params: dict[str, Any]) -> dict[str, Any]:
    """The paper workload in this process (run as a child: its peak RSS is the workload's)."""
    from ivrom.shearwarp import factorize
    from ivrom.volume import load_volume

    shape, px, storage = params["shape"], params["px"], params["storage"]
    base = _phantom(shape, px, f"ivrom.storage='{storage}'", "camera.alpha_deg=-90")
    warmup_s = _warm_up(storage)
    t0 = time.perf_counter()
    load_volume(base)
    volume_s = time.perf_counter() - t0
    load_before = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    prepared = prepare(base)
    geometry = prepared.geometry
    axes = set()
    for beta in paper_views(params["views"]):
        scene = base.with_overrides([f"camera.beta_deg={beta}"])
        axes.add(factorize(geometry, scene.view_direction).axis)
        for model in PAPER_MODELS:
            prepare_view(scene, model, prepared=prepared)
    preprocess_s = time.perf_counter() - t0
    preprocess_cpu_s = time.process_time() - c0
    frames: dict[str, list[float]] = {m: [] for m in PAPER_MODELS}
    cpu: dict[str, list[float]] = {m: [] for m in PAPER_MODELS}
    directions = []
    means = {}
    for beta in paper_views(params["views"]):
        scene = base.with_overrides([f"camera.beta_deg={beta}"])
        directions.append([round(float(c), 12) for c in scene.view_direction])
        for model in PAPER_MODELS:
            c0 = time.process_time()
            r = render(scene, model, prepared=prepared)
            cpu[model].append(time.process_time() - c0)
            frames[model].append(r.render_s)
            means[model] = float(r.image.mean())
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    frame_s = {m: _stats(ts) for m, ts in frames.items()}
    distinct = len({tuple(d) for d in directions})
    return {
        "shape_zyx": list(shape),
        "image": [px, px],
        "views": params["views"],
        "storage": storage,
        "volume_s": volume_s,
        "preprocess_s": preprocess_s,
        "preprocess_note": (
            "per principal axis: the fused engine's layout of the volume (and its occupancy), "
            "the gradient peak and light volumes (prepare_view for every view); the phantom's "
            "generation is volume_s"
        ),
        "engine": base.ivrom.engine,
        "warmup_s": warmup_s,
        "warmup_note": (
            "compiled loops loaded (or compiled) on a tiny volume first, so no frame pays for it"
        ),
        "principal_axes": sorted(int(a) for a in axes),
        "frame_s": frame_s,
        "frame_s_all": frames,
        "preprocess_cpu_s": preprocess_cpu_s,
        "frame_cpu_s": {m: _stats(ts) for m, ts in cpu.items()},
        "cpu_note": (
            "process CPU seconds (all threads): on a machine shared with other jobs they show "
            "the work done, which wall seconds do not"
        ),
        "load_average": [load_before, os.getloadavg()[0]],
        "ratio_ivrom_over_blinn_phong": frame_s["ivrom"]["median"]
        / frame_s["blinn-phong"]["median"],
        "peak_rss_mb": rss_mb,
        "view_directions": directions,
        "distinct_view_directions": distinct,
        "mean_radiance": means,
        "threads": int(os.cpu_count() or 1),
    }


def _warm_up(storage: str) -> float:
    """Load (or compile) the fused engine's loops on a tiny volume: every paper model, views
    along both of the paper's principal axes (interleaved light and light volume)."""
    t0 = time.perf_counter()
    tiny = _phantom((12, 16, 16), 16, f"ivrom.storage='{storage}'", "camera.alpha_deg=-90")
    prepared = prepare(tiny)
    for beta in (0.0, 90.0):
        scene = tiny.with_overrides([f"camera.beta_deg={beta}"])
        for model in PAPER_MODELS:
            render(scene, model, prepared=prepared)
    return time.perf_counter() - t0


def _engines_child(params: dict[str, Any]) -> dict[str, Any]:
    """The two engines side by side on the paper workload's volume: per-axis preparation and
    frames of one view along each of its principal axes (β = 0°: y, β = 90°: x), alternated."""
    shape, px, storage = params["shape"], params["px"], params["storage"]
    base = _phantom(shape, px, f"ivrom.storage='{storage}'", "camera.alpha_deg=-90")
    _warm_up(storage)
    out: dict[str, Any] = {"repeats": params["repeats"], "views_beta_deg": [0.0, 90.0]}
    prepared = {e: prepare(base) for e in ("numpy", "fused")}
    scenes = {
        (e, beta): base.with_overrides([f"ivrom.engine={e}", f"camera.beta_deg={beta}"])
        for e in ("numpy", "fused")
        for beta in (0.0, 90.0)
    }
    prep = {e: 0.0 for e in ("numpy", "fused")}
    for (e, _beta), scene in scenes.items():
        t0 = time.perf_counter()
        for model in PAPER_MODELS:
            prepare_view(scene, model, prepared=prepared[e])
        prep[e] += time.perf_counter() - t0
    frames: dict[str, dict[str, list[float]]] = {
        e: {m: [] for m in PAPER_MODELS} for e in ("numpy", "fused")
    }
    for _ in range(params["repeats"]):
        for e in ("numpy", "fused"):
            for beta in (0.0, 90.0):
                for model in PAPER_MODELS:
                    r = render(scenes[(e, beta)], model, prepared=prepared[e])
                    frames[e][model].append(r.render_s)
    out["preprocess_s"] = prep
    out["frame_s_median"] = {
        e: {m: statistics.median(ts) for m, ts in fm.items()} for e, fm in frames.items()
    }
    out["speedup_fused_over_numpy"] = {
        m: out["frame_s_median"]["numpy"][m] / out["frame_s_median"]["fused"][m]
        for m in PAPER_MODELS
    }
    out["preprocess_speedup"] = prep["numpy"] / prep["fused"] if prep["fused"] > 0 else None
    return out


def _run_child(kind: str, params: dict[str, Any], timeout: float = 3600) -> dict[str, Any]:
    """Run ``python -m experiments.performance.bench --child KIND PARAMS`` and parse its JSON
    line."""
    cmd = [
        sys.executable,
        "-m",
        "experiments.performance.bench",
        "--child",
        kind,
        json.dumps(params),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"bench child {kind} failed: {proc.stderr.strip()[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def paper_workload(cfg: BenchConfig) -> dict[str, Any]:
    """Section a (in a child process)."""
    params = {
        "shape": list(cfg.paper_shape),
        "px": cfg.paper_px,
        "views": cfg.paper_views,
        "storage": cfg.paper_storage,
    }
    out = _run_child("paper", params)
    if cfg.paper_engines:
        out["engines"] = _run_child("engines", {**params, "repeats": cfg.paper_engines})
    out["seed_table_1"] = SEED_TABLE_1
    out["targets"] = {
        "ivrom_frame_s": 0.5,
        "preprocess_s": 5.0,
        "ratio_ivrom_over_blinn_phong": 1.5,
        "peak_rss_mb": 2048.0,
    }
    return out


# -- frames: the small frame and what refinement costs ---------------------------------------
def _frames_child(params: dict[str, Any]) -> dict[str, Any]:
    """The small workload's frames (the paper models, every view, repeated; the preparation done
    first) and the refinement levels' cost (:func:`_level_costs`), in this process."""
    shape, px = params["shape"], params["px"]
    _warm_up("float16")
    base = _phantom(shape, px, "camera.alpha_deg=-90")
    scenes = [base.with_overrides([f"camera.beta_deg={b}"]) for b in paper_views(params["views"])]
    prepared = prepare(base)
    for scene in scenes:
        for model in PAPER_MODELS:
            prepare_view(scene, model, prepared=prepared)
    frames: dict[str, list[float]] = {m: [] for m in PAPER_MODELS}
    cpu: dict[str, list[float]] = {m: [] for m in PAPER_MODELS}
    for _ in range(params["repeats"]):
        for scene in scenes:
            for model in PAPER_MODELS:
                c0 = time.process_time()
                frames[model].append(render(scene, model, prepared=prepared).render_s)
                cpu[model].append(time.process_time() - c0)
    return {
        "shape_zyx": list(shape),
        "image": [px, px],
        "views": len(scenes),
        "repeats": params["repeats"],
        "frame_s": {m: _stats(ts) for m, ts in frames.items()},
        "frame_cpu_s": {m: _stats(ts) for m, ts in cpu.items()},
        "numpy_only_frame_s": _numpy_only_frames(scenes, prepared),
        "levels": _level_costs(params),
    }


def _numpy_only_frames(scenes: list[Scene], prepared) -> dict[str, Any]:
    """The models the fused engine does not render (``Model.fused`` False), each on the NumPy
    engine over the same views, its light pass or field prepared first: what carrying one into
    the fused kernels could buy, against the fused models' frames beside them."""
    from ivrom.models import REGISTRY

    out = {}
    for name, model in REGISTRY.items():
        if model.fused:
            continue
        for scene in scenes:
            prepare_view(scene, name, prepared=prepared)
        out[name] = _stats([render(s, name, prepared=prepared).render_s for s in scenes])
    return out


def _level_costs(params: dict[str, Any]) -> dict[str, Any]:
    """``ivrom converge``'s phantom, the ``ivrom`` row at refinement levels 1, 2 and 4: per level
    the seconds of its first render, preparation included (what ``converge`` spends on it), and
    the median frame of ``repeats`` more, the preparation kept; level 1 on both engines (the
    refined levels render on the NumPy engine, which prepares and keeps their volume itself)."""
    shape, px = params["levels_shape"], params["levels_px"]
    scene = _phantom(shape, px)
    out: dict[str, Any] = {"shape_zyx": list(shape), "image": [px, px], "model": "ivrom"}
    for m, engine in ((1, "fused"), (1, "numpy"), (2, "numpy"), (4, "numpy")):
        s = scene.with_overrides([f"ivrom.refine={m}", f"ivrom.engine='{engine}'"])
        t0 = time.perf_counter()
        prepared = prepare(s) if m == 1 else None
        render(s, "ivrom", prepared=prepared)
        total = time.perf_counter() - t0
        frame = [render(s, "ivrom", prepared=prepared).render_s for _ in range(params["repeats"])]
        out[f"{m}-{engine}"] = {"total_s": total, "frame_s": statistics.median(frame)}
    return out


def frames(cfg: BenchConfig) -> dict[str, Any]:
    """Section ``frames`` (in a child process)."""
    params = {
        "shape": list(cfg.frames_shape),
        "px": cfg.frames_px,
        "views": cfg.frames_views,
        "repeats": cfg.repeats,
        "levels_shape": list(cfg.levels_shape),
        "levels_px": cfg.levels_px,
    }
    return _run_child("frames", params)


# -- targets: the fast engine's, met or missed ------------------------------------------------
#: The fast engine's targets (docs/performance.md, "The fast engine's targets"), for the full
#: preset on the machine they were set on: key, what is measured, the bound, and the section
#: that measures it. Every value must stay at or below its bound.
TARGETS = (
    ("blinn_phong_over_vtk", "blinn-phong frame / VTK's shaded fixed-point frame", 1.0, "peers"),
    ("ivrom_over_vtk", "ivrom frame / VTK's shaded fixed-point frame", 3.3, "peers"),
    ("preprocess_s", "preprocessing, paper workload (s)", 3.0, "paper"),
    ("peak_rss_mb", "peak RSS, paper workload (MB)", 2048.0, "paper"),
    ("frame_small_ms", "small-workload frame, slowest paper model (ms)", 5.0, "frames"),
    ("refine2_over_refine1", "ivrom frame at refine 2 / at refine 1", 10.0, "frames"),
)


def _target_values(data: dict[str, Any]) -> dict[str, float | None]:
    """Each target's measured value (medians), None where its section did not run."""
    out: dict[str, float | None] = dict.fromkeys(t[0] for t in TARGETS)
    vtk = (data.get("peers") or {}).get("vtk") or {}
    ratios = vtk.get("ratio_ivrom_over_peer") or {}
    out["blinn_phong_over_vtk"] = ratios.get("blinn-phong")
    out["ivrom_over_vtk"] = ratios.get("ivrom")
    pw = data.get("paper_workload")
    if pw:
        out["preprocess_s"] = pw["preprocess_s"]
        out["peak_rss_mb"] = pw["peak_rss_mb"]
    fr = data.get("frames")
    if fr:
        out["frame_small_ms"] = 1000.0 * max(s["median"] for s in fr["frame_s"].values())
        levels = fr["levels"]
        out["refine2_over_refine1"] = levels["2-numpy"]["frame_s"] / levels["1-fused"]["frame_s"]
    return out


def targets(data: dict[str, Any], preset: str) -> list[dict[str, Any]]:
    """:data:`TARGETS`, each with its value and ``met`` (None where not measured: its section
    did not run, its peer was skipped, or the preset is not ``full``, the sizes they are set
    for)."""
    values = _target_values(data)
    out = []
    for key, title, bound, section in TARGETS:
        value = values[key]
        met = None if value is None or preset != "full" else bool(value <= bound)
        entry = {"key": key, "title": title, "target": bound, "value": value, "met": met}
        if value is None:
            entry["why_not_measured"] = f"section {section!r} not run (or its peer skipped)"
        elif preset != "full":
            entry["why_not_judged"] = f"the {preset} preset's sizes are not the target's"
        out.append(entry)
    return out


# -- b: time against error -------------------------------------------------------------------
class _Mitsuba:
    """Timed Mitsuba renders of one scene: single and multiple scattering, any spp."""

    def __init__(self, scene: Scene, variant: str | None = None):
        from reference import activate, choose_variant, reference_scene, translate
        from reference.translate import integrator_dict

        self.variant = choose_variant(variant)
        self.mi = activate(self.variant)
        tr = translate(reference_scene(scene))
        self.scene = self.mi.load_dict(tr.scene_dict)
        self.integrators = {
            "single": self.mi.load_dict(integrator_dict("volpath", 2)),
            "multiple": self.scene.integrator(),
        }
        self._warm: set[tuple[str, int]] = set()

    def _once(self, which: str, spp: int, seed: int) -> tuple[np.ndarray, float]:
        t0 = time.perf_counter()
        img = np.array(
            self.mi.render(self.scene, integrator=self.integrators[which], spp=spp, seed=seed),
            dtype=np.float64,
        )
        return img, time.perf_counter() - t0

    def render(self, estimator: str, spp: int, seed: int) -> tuple[np.ndarray, float]:
        """The estimator's image at ``spp`` and its wall seconds (JIT warm-up excluded)."""
        needed = ("single", "multiple") if estimator == "multiple_only" else (estimator,)
        for which in needed:
            if (which, spp) not in self._warm:
                self._once(which, spp, seed + 7919)
                self._warm.add((which, spp))
        images, seconds = {}, 0.0
        for which in needed:
            images[which], s = self._once(which, spp, seed)
            seconds += s
        if estimator == "multiple_only":
            return (images["multiple"] - images["single"]).astype(np.float32), seconds
        return images[estimator].astype(np.float32), seconds


def _pareto(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points no other point beats in both time and error."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], math.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def equal_error_time(curve: list[tuple[float, float]], error: float) -> tuple[float, str]:
    """Where a ``(x, error)`` curve reaches ``error`` (``x`` seconds or samples): log-log
    interpolation between the bracketing points, or extrapolation with error ∝ 1/x (Monte
    Carlo's rate) beyond them; the second value says which."""
    pts = sorted(curve)
    if not pts:
        return math.nan, "none"
    for (t0, e0), (t1, e1) in itertools.pairwise(pts):
        if (e0 - error) * (e1 - error) <= 0 and e0 != e1:
            f = (math.log(error) - math.log(e0)) / (math.log(e1) - math.log(e0))
            return math.exp(math.log(t0) + f * (math.log(t1) - math.log(t0))), "interpolated"
    if error >= pts[0][1]:
        t, e = pts[0]
        return t * e / error, "extrapolated below the first point (error ∝ 1/samples)"
    t, e = pts[-1]
    return t * e / error, "extrapolated beyond the last point (error ∝ 1/samples)"


def mitsuba_time_at(points: list[dict[str, Any]], error: float) -> tuple:
    """Mitsuba's seconds to reach ``error``.

    The spp at which its error curve reaches ``error`` (:func:`equal_error_time` over
    ``(spp, relmse_excess)``), timed by the monotone envelope of its timings: ``n`` spp take at
    most the fastest measured render with at least ``n`` spp (a noisy machine's single timings
    are not monotone), log-log interpolated between measured spp. Below one sample per pixel
    (one spp is already more accurate) the one-spp time is returned, an upper bound.

    Returns
    -------
    (seconds, spp, envelope ``[[spp, seconds], ...]``, how)
    """
    pts = sorted((p["spp"], p["seconds"]) for p in points)
    spp = np.array([q[0] for q in pts], dtype=float)
    env = np.minimum.accumulate(np.array([q[1] for q in pts], dtype=float)[::-1])[::-1]
    spp_at, how = equal_error_time([(p["spp"], p["relmse_excess"]) for p in points], error)
    if spp_at <= spp[0]:
        t = float(env[0])
        if spp_at < spp[0]:
            how = "upper bound: one spp is already more accurate"
    elif spp_at >= spp[-1]:
        t = float(env[-1] * spp_at / spp[-1])
    else:
        t = float(np.exp(np.interp(np.log(spp_at), np.log(spp), np.log(env))))
    return t, spp_at, [[float(a), float(b)] for a, b in zip(spp, env, strict=True)], how


def time_vs_error(cfg: BenchConfig, context: ReferenceContext | None) -> dict[str, Any]:
    """Section b, its reference through ``context``'s cache."""
    from experiments.comparison.compare import medium_mask
    from reference import ReferenceSettings, reference_cached

    scene = _phantom(cfg.tve_shape, cfg.tve_px)
    ref, key = reference_cached(
        scene, ReferenceSettings(spp=cfg.tve_reference_spp, passes=8, seed=20260101), context
    )
    prepared = prepare(scene)
    absorption = render(scene, "absorption", prepared=prepared).image
    mask = medium_mask(absorption, ref.mean["multiple"])
    points = _ivrom_points(cfg, scene, prepared, ref, mask)
    mitsuba = _Mitsuba(scene)
    points += _mitsuba_points(cfg, mitsuba, ref, mask)
    ratios, details = _equal_error(points, ref, mask)
    return {
        "scene": {"shape_zyx": list(cfg.tve_shape), "image": [cfg.tve_px, cfg.tve_px]},
        "reference": {
            "spp": int(ref.provenance.get("spp", 0)),
            "passes": int(ref.provenance.get("passes", 0)),
            "variant": ref.provenance.get("variant"),
            "cache_key": key,
            "seconds": float(ref.seconds),
        },
        "mitsuba_variant": mitsuba.variant,
        "points": points,
        "equal_error_ratio": ratios,
        "equal_error_details": details,
        "metric": (
            "relmse (x − r)²/(r² + 0.01) over the medium's pixels against the converged "
            "reference; equal-error ratios use relmse_excess = relmse − the reference's noise "
            "floor"
        ),
    }


def _tve_rows():
    """The rows time against error measures: every row, the opt-in indirect models' too
    (:data:`experiments.comparison.compare.EXTRA_ROWS`), so that a registered model has its
    entry."""
    from experiments.comparison.compare import EXTRA_ROWS, ROWS

    return ROWS + EXTRA_ROWS


def _ivrom_points(cfg: BenchConfig, scene, prepared, ref, mask) -> list[dict[str, Any]]:
    """Each row's IVROM frame time and relMSE at each of ``cfg.tve_settings`` (every row,
    the opt-in indirect models' included)."""
    from experiments.comparison.metrics import relmse

    points: list[dict[str, Any]] = []
    for spacing, scale, storage in cfg.tve_settings:
        for row in _tve_rows():
            over = [
                *row.overrides,
                f"ivrom.sample_spacing={spacing}",
                f"ivrom.intermediate_scale={scale}",
                f"ivrom.storage='{storage}'",
            ]
            s = scene.with_overrides(over)
            render(s, row.ivrom_model, prepared=prepared)  # layouts built outside the clock
            times, img = [], None
            for _ in range(cfg.repeats):
                r = render(s, row.ivrom_model, prepared=prepared)
                times.append(r.render_s)
                img = r.image
            target = ref.mean[row.reference_estimator]
            points.append(
                {
                    "row": row.name,
                    "renderer": "ivrom",
                    "sample_spacing": spacing,
                    "intermediate_scale": scale,
                    "storage": storage,
                    "seconds": min(times),
                    "seconds_median": statistics.median(times),
                    "relmse": relmse(target, img, mask=mask),
                }
            )
    return points


def _mitsuba_points(cfg: BenchConfig, mitsuba, ref, mask) -> list[dict[str, Any]]:
    """Each row's estimator rendered by Mitsuba at each of ``cfg.tve_spp``: time and relMSE
    (rows of one estimator share its renders)."""
    from experiments.comparison.metrics import relmse

    points: list[dict[str, Any]] = []
    done: dict[tuple[str, int], tuple[list[float], list[float]]] = {}
    for spp in cfg.tve_spp:
        for row in _tve_rows():
            est = row.reference_estimator
            if (est, spp) not in done:
                times, errs = [], []
                for rep in range(cfg.repeats):
                    img, secs = mitsuba.render(est, spp, seed=1000 + 17 * rep)
                    times.append(secs)
                    errs.append(relmse(ref.mean[est], img, mask=mask))
                done[est, spp] = (times, errs)
            times, errs = done[est, spp]
            points.append(
                {
                    "row": row.name,
                    "renderer": "mitsuba",
                    "estimator": row.reference_estimator,
                    "spp": spp,
                    "seconds": min(times),
                    "seconds_median": statistics.median(times),
                    "relmse": float(np.mean(errs)),
                }
            )
    return points


def _equal_error(points: list[dict[str, Any]], ref, mask) -> tuple[dict, dict]:
    """Per row: Mitsuba's time at the error of IVROM's default frame over that frame's time
    (the equal-error ratio), and how it was found; marks ``relmse_excess`` and the Pareto front
    on ``points``."""
    from experiments.comparison.metrics import compute_floors

    floors = {}
    ratios: dict[str, Any] = {}
    details: dict[str, Any] = {}
    for row in _tve_rows():
        est = row.reference_estimator
        floors[row.name] = compute_floors(
            ref.mean[est], reference_stderr=ref.stderr[est], mask=mask
        ).get("relmse_floor")
        iv = [p for p in points if p["row"] == row.name and p["renderer"] == "ivrom"]
        default = next(
            p
            for p in iv
            if (p["sample_spacing"], p["intermediate_scale"], p["storage"]) == (1.0, 1.0, "float32")
        )
        # relMSE against a finite reference includes the reference's own noise (its floor):
        # compare the excess over it, which is what each renderer's error adds.
        floor = floors[row.name] or 0.0
        for p in points:
            if p["row"] == row.name:
                p["relmse_excess"] = max(p["relmse"] - floor, 1e-12)
        mi = [p for p in points if p["row"] == row.name and p["renderer"] == "mitsuba"]
        t_mi, spp_at, envelope, how = mitsuba_time_at(mi, default["relmse_excess"])
        ratios[row.name] = t_mi / default["seconds"] if default["seconds"] > 0 else None
        front = _pareto([(p["seconds"], p["relmse"]) for p in iv])
        for i in front:
            iv[i]["pareto"] = True
        details[row.name] = {
            "ivrom_seconds": default["seconds"],
            "ivrom_relmse": default["relmse"],
            "ivrom_relmse_excess": default["relmse_excess"],
            "mitsuba_seconds_at_that_error": t_mi,
            "mitsuba_spp_at_that_error": spp_at,
            "mitsuba_time_envelope": envelope,
            "how": how,
            "reference_relmse_floor": floors[row.name],
        }
    return ratios, details


# -- c: what skipping buys -------------------------------------------------------------------
def skipping(cfg: BenchConfig, context: ReferenceContext | None) -> dict[str, Any]:
    """Section c: each exact shortcut against the same code with it off (the cache's own in a
    temporary folder, ``context``'s other settings kept)."""
    from reference import ReferenceContext, ReferenceSettings, reference_cached, render_reference

    base = _phantom(cfg.skip_shape, cfg.skip_px)
    prepared = prepare(base)
    reps = cfg.repeats

    def timed(scene, model="ivrom", fast=None):
        def run():
            r = render(scene, model, prepared=prepared, fast=fast)
            return r.render_s, r.image

        run()
        return run

    out: dict[str, Any] = {}
    out["transparent_voxels"] = _side_by_side(
        timed(base), timed(base, fast=FastPaths(empty_space=False)), reps
    )
    no_et = base.with_overrides(["ivrom.early_termination=0"])
    out["early_ray_termination"] = _side_by_side(timed(base), timed(no_et), reps)
    zero_i = base.with_overrides(["ivrom.w_indirect=0"])
    out["zero_w_indirect"] = _side_by_side(
        timed(zero_i), timed(zero_i, fast=FastPaths(zero_weight=False)), reps
    )
    zero_d = base.with_overrides(["ivrom.w_direct=0"])
    out["zero_w_direct"] = _side_by_side(
        timed(zero_d, "direct"), timed(zero_d, "direct", FastPaths(zero_weight=False)), reps
    )
    # Light volumes: a light across the view's slices (light_mode = volume), 12 views.
    lv_scene = base.with_overrides(["ivrom.light_mode='volume'"])
    betas = paper_views(cfg.skip_views)

    def views(fast):
        def run():
            t0 = time.perf_counter()
            img = None
            for beta in betas:
                s = lv_scene.with_overrides([f"camera.beta_deg={beta}", "camera.alpha_deg=0"])
                img = render(s, "ivrom", prepared=prepared, fast=fast).image
            return time.perf_counter() - t0, img

        return run

    views(FastPaths())()  # layouts of the views' axes and the light volume, outside the clock
    out["light_volume_reuse"] = _side_by_side(
        views(FastPaths()), views(FastPaths(reuse_light_volume=False)), reps
    )
    out["light_volume_reuse"]["views"] = len(betas)
    # The reference: box crop, the majorant's bricks, the cache.
    ref_scene = base

    def ref_run(**kw):
        def run():
            settings = ReferenceSettings(spp=cfg.reference_skip_spp, passes=4, seed=3, **kw)
            r = render_reference(ref_scene, settings)
            return r.seconds, r.multiple

        run()
        return run

    out["reference_crop"] = _side_by_side(ref_run(crop=True), ref_run(crop=False), reps)
    out["reference_bricks"] = _side_by_side(ref_run(bricks="auto"), ref_run(bricks="off"), reps)
    out["reference_bricks"]["note"] = "'auto' chooses bricks (per-brick majorants) by a cost model"
    cached = ReferenceSettings(spp=cfg.reference_skip_spp, passes=4, seed=5)
    with tempfile.TemporaryDirectory() as tmp:
        stored = (context or ReferenceContext()).replace(cache_dir=Path(tmp), use_cache=True)
        reference_cached(ref_scene, cached, stored)

        def hit():
            t0 = time.perf_counter()
            r, _ = reference_cached(ref_scene, cached, stored)
            return time.perf_counter() - t0, r.multiple

        def miss():
            t0 = time.perf_counter()
            r, _ = reference_cached(ref_scene, cached, stored.replace(use_cache=False))
            return time.perf_counter() - t0, r.multiple

        out["reference_cache"] = _side_by_side(hit, miss, reps)
    out["scene"] = {"shape_zyx": list(cfg.skip_shape), "image": [cfg.skip_px, cfg.skip_px]}
    return out


# -- d: scaling ------------------------------------------------------------------------------
def scaling(cfg: BenchConfig) -> dict[str, Any]:
    """Section d: ivrom frame seconds against voxels (fixed image) and pixels (fixed volume)."""
    from ivrom.volume import _cached

    def frame(scene) -> float:
        p = prepare(scene)
        render(scene, "ivrom", prepared=p)
        return min(render(scene, "ivrom", prepared=p).render_s for _ in range(cfg.repeats))

    vox = []
    for n in cfg.scaling_voxels:
        scene = _phantom((n, n, n), cfg.scaling_voxels_px, "ivrom.storage='float16'")
        vox.append({"n": n, "voxels": n**3, "seconds": frame(scene)})
        _cached.cache_clear()
    pix = []
    n = cfg.scaling_pixels_n
    for px in cfg.scaling_pixels:
        scene = _phantom((n, n, n), px, "ivrom.storage='float16'")
        pix.append({"px": px, "pixels": px * px, "seconds": frame(scene)})
    return {
        "model": "ivrom",
        "storage": "float16",
        "voxels": vox,
        "voxel_exponent": _loglog_fit([p["voxels"] for p in vox], [p["seconds"] for p in vox]),
        "voxels_image": [cfg.scaling_voxels_px, cfg.scaling_voxels_px],
        "pixels": pix,
        "pixel_exponent": _loglog_fit([p["pixels"] for p in pix], [p["seconds"] for p in pix]),
        "pixels_volume": [n, n, n],
    }


# -- 3: reference speed ----------------------------------------------------------------------
def _speed_child(params: dict[str, Any]) -> dict[str, Any]:
    variant = params["variant"]
    scene = _phantom(params["shape"], params["px"])
    m = _Mitsuba(scene, variant)
    spp = params["spp"]
    out = {"variant": variant, "spp": spp, "image": [params["px"]] * 2}
    for est in ("single", "multiple"):
        _, secs = m.render(est, spp, seed=11)
        paths = params["px"] ** 2 * spp
        out[est] = {"seconds": secs, "paths_per_s": paths / secs if secs > 0 else None}
    return out


def reference_speed(cfg: BenchConfig) -> dict[str, Any]:
    """Section 3: paths per second per Mitsuba variant, each in its own process."""
    out: dict[str, Any] = {
        "cuda_ad_rgb": {
            "skipped": True,
            "reason": "no GPU on this machine, and none lent to the session that ran the bench",
        }
    }
    for variant, spp in cfg.speed_spp.items():
        params = {"variant": variant, "shape": list(cfg.speed_shape), "px": cfg.speed_px}
        try:
            out[variant] = _run_child("speed", {**params, "spp": spp})
        except (RuntimeError, subprocess.TimeoutExpired) as e:
            out[variant] = {"skipped": True, "reason": str(e)[-500:]}
    llvm, scalar = out.get("llvm_ad_rgb", {}), out.get("scalar_rgb", {})
    if "single" in llvm and "single" in scalar:
        out["llvm_over_scalar"] = {
            est: llvm[est]["paths_per_s"] / scalar[est]["paths_per_s"]
            for est in ("single", "multiple")
        }
    out["scene"] = {"shape_zyx": list(cfg.speed_shape), "image": [cfg.speed_px] * 2}
    return out


# -- the peers child: IVROM here, the peer in its worker (experiments.performance.peers) -----
def _footprint(image: np.ndarray) -> np.ndarray:
    """Pixels that show the medium: more than 1 % of the image's brightest."""
    lum = np.asarray(image, dtype=np.float64)[..., :3].sum(axis=-1)
    peak = float(lum.max())
    return lum > 0.01 * peak if peak > 0 else np.zeros(lum.shape, dtype=bool)


#: What each of the peer section's timings measures, written beside them in ``bench.json``.
_PEER_NOTES = {
    "preprocess_note": (
        "VTK's first render (view 0): gradients and their encoding, the min-max "
        "space-leaping volume, the shading tables and one frame"
    ),
    "setup_note": "loading the uint16 volume into vtkImageData and building the pipeline",
    "convert_note": "IVROM's volume as uint16, written for the worker, and the request",
    "footprint_note": (
        "pixels above 1 % of the brightest in IVROM's blinn-phong and VTK's image of "
        "view 0, intersection over union: the same camera sees the same medium"
    ),
    "ivrom_preprocess_note": (
        "prepare and prepare_view of both models for every view, as in paper_workload"
    ),
    "ratio_note": "IVROM's per-frame seconds over VTK's (medians; _min: minima)",
}


def _peers_child(params: dict[str, Any]) -> dict[str, Any]:
    """The peer comparison in this process: IVROM here, VTK in its worker, alternated.

    ``params``: ``shape`` ``[z, y, x]``, ``px``, ``views``, ``storage``, ``repeats``.
    """
    from experiments.performance.peers import PeerFailed, VtkPeer, _peak_rss_mb, one_line, vtk_setup
    from ivrom import prepare, render
    from ivrom.compositing import resolve_threads
    from ivrom.render import prepare_view
    from ivrom.volume import load_volume

    shape, px, storage = params["shape"], params["px"], params["storage"]
    base = _phantom(shape, px, f"ivrom.storage='{storage}'", "camera.alpha_deg=-90")
    scenes = [base.with_overrides([f"camera.beta_deg={b}"]) for b in paper_views(params["views"])]
    models = PEER_MODELS
    _warm_up(storage)
    volume = load_volume(base)
    workload = {
        "shape_zyx": list(shape),
        "image": [px, px],
        "views": len(scenes),
        "view_directions": [[round(float(c), 12) for c in s.view_direction] for s in scenes],
        "storage": storage,
        "repeats": params["repeats"],
    }
    t0 = time.perf_counter()
    prepared = prepare(base)
    for scene in scenes:
        for model in models:
            prepare_view(scene, model, prepared=prepared)
    ivrom_pre = time.perf_counter() - t0
    peer = None
    try:
        with tempfile.TemporaryDirectory(prefix="ivrom-peers-") as tmp:
            t0 = time.perf_counter()
            setup = vtk_setup(scenes, volume, Path(tmp))
            convert_s = time.perf_counter() - t0
            peer = VtkPeer()
            info = peer.request(setup)
            pre = peer.request({"cmd": "frame", "view": 0})
            frames: dict[str, list[float]] = {m: [] for m in (*models, "vtk")}
            for _ in range(params["repeats"]):
                for i, scene in enumerate(scenes):
                    for model in models:
                        frames[model].append(render(scene, model, prepared=prepared).render_s)
                    frames["vtk"].append(peer.request({"cmd": "frame", "view": i})["seconds"])
            shot = Path(tmp) / "vtk0.npy"
            peer.request({"cmd": "frame", "view": 0, "save": str(shot)})
            vtk_image = np.load(shot)
            if not vtk_image.any():
                raise PeerFailed("VTK's image is black: its OpenGL context draws nothing")
            ivrom_image = render(scenes[0], "blinn-phong", prepared=prepared).image
            final = peer.close()
    except (PeerFailed, OSError, ValueError) as e:
        if peer is not None:
            peer.kill()
        return {"vtk": {"skipped": one_line(str(e))}}
    a, b = _footprint(ivrom_image), _footprint(vtk_image)
    union = int((a | b).sum())
    vtk_s = _stats(frames["vtk"])
    ivrom_s = {m: _stats(frames[m]) for m in models}
    return {
        "vtk": {
            "renderer": "vtkFixedPointVolumeRayCastMapper",
            "version": info["version"],
            "render_window": info["render_window"],
            "frame_s": vtk_s,
            "frame_s_all": frames["vtk"],
            "preprocess_s": pre["seconds"],
            "setup_s": info["seconds"],
            "convert_s": convert_s,
            "threads": info["threads"],
            "peak_rss_mb": final["peak_rss_mb"],
            "volume_dtype": "uint16",
            "value_map": setup["value_map"],
            "shading": setup["shading"],
            "sample_distance": setup["sample_distance"],
            "opacity_unit_distance": setup["opacity_unit_distance"],
            "footprint_iou_view0": float((a & b).sum() / union) if union else None,
            "ivrom_frame_s": ivrom_s,
            "ivrom_frame_s_all": {m: frames[m] for m in models},
            "ivrom_preprocess_s": ivrom_pre,
            "ivrom_threads": resolve_threads(base.ivrom.threads),
            "ivrom_peak_rss_mb": _peak_rss_mb(),
            "ratio_ivrom_over_peer": {
                m: ivrom_s[m]["median"] / vtk_s["median"] for m in models if vtk_s["median"] > 0
            },
            "ratio_ivrom_over_peer_min": {
                m: ivrom_s[m]["min"] / vtk_s["min"] for m in models if vtk_s["min"] > 0
            },
            **_PEER_NOTES,
            "workload": workload,
        }
    }


# -- 4: peers --------------------------------------------------------------------------------
def peers(cfg: BenchConfig) -> dict[str, Any]:
    """Section 4: VTK's fixed-point ray caster beside IVROM on the paper workload's sizes (in a
    child process; VTK in a worker of its own). A peer that cannot run is skipped with its
    reason, never an error."""
    from experiments.performance.peers import one_line, vtk_missing

    reason = vtk_missing()
    if reason is not None:
        return {"vtk": {"skipped": reason}}
    params = {
        "shape": list(cfg.paper_shape),
        "px": cfg.paper_px,
        "views": cfg.paper_views,
        "storage": cfg.paper_storage,
        "repeats": cfg.repeats,
    }
    try:
        return _run_child("peers", params)
    except (RuntimeError, subprocess.TimeoutExpired, ValueError) as e:
        return {"vtk": {"skipped": one_line(str(e))}}


def _candidates_child(params: dict[str, Any]) -> dict[str, Any]:
    """The engine candidates beside the fused engine on the paper workload's volume: the
    Blinn–Phong frame along the y axis (β = 0°), obliquely (30°) and along x (90°), alternated
    view by view (:func:`experiments.performance.engine_candidates.compare_engines`)."""
    from experiments.performance.engine_candidates import compare_engines
    from ivrom.compositing import resolve_threads

    shape, px, storage = params["shape"], params["px"], params["storage"]
    base = _phantom(shape, px, f"ivrom.storage='{storage}'", "camera.alpha_deg=-90")
    _warm_up(storage)
    prepared = prepare(base)
    scenes = [base.with_overrides([f"camera.beta_deg={b}"]) for b in (0.0, 30.0, 90.0)]
    result = compare_engines(scenes, prepared, "blinn-phong", params["repeats"])
    result["fused_threads"] = resolve_threads(base.ivrom.threads)
    return {"drjit": result}


def candidates(cfg: BenchConfig) -> dict[str, Any]:
    """Section 5: the engine candidates (DrJit's LLVM backend) beside the fused engine on the
    paper workload, in a child process; a candidate that cannot run is skipped with its reason."""
    from experiments.performance.engine_candidates import drjit_available
    from experiments.performance.peers import one_line

    # The chosen engine (numba) runs on the CPU only; the candidate's code would run on CUDA
    # unchanged, which is recorded where a GPU is present to try it.
    cuda = {"skipped": "the chosen engine (numba, CPU) has no CUDA path"}
    reason = drjit_available()
    if reason is not None:
        return {"drjit": {"skipped": reason}, "cuda": cuda}
    params = {
        "shape": list(cfg.paper_shape),
        "px": cfg.paper_px,
        "storage": cfg.paper_storage,
        "repeats": cfg.repeats,
    }
    try:
        out = _run_child("candidates", params)
    except (RuntimeError, subprocess.TimeoutExpired, ValueError) as e:
        out = {"drjit": {"skipped": one_line(str(e))}}
    return {**out, "cuda": cuda}


# -- plots and the whole run -----------------------------------------------------------------
#: IVROM's settings in the time-against-error panels: marker by intermediate-image scale,
#: colour by sample spacing, hollow for float16 storage.
_SCALE_MARKERS = {1.0: "s", 0.5: "^", 0.25: "v"}
_SPACING_COLOURS = {0.5: "C2", 1.0: "C1", 2.0: "C4", 4.0: "C5"}


def time_vs_error_figure(data: dict[str, Any]):
    """Time against error per row from ``bench.json``'s data, a Figure at print size.

    Mitsuba's points are labelled with their spp; IVROM's settings are encoded in the markers
    (shape: intermediate-image scale, colour: sample spacing, hollow: float16 storage) and named
    in the figure's legend.
    """
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    from experiments.figures import PAGE_WIDTH_IN, figure_style

    points = data["time_vs_error"]
    ratios = data["equal_error_ratio"]
    details = data["time_vs_error_info"]["equal_error_details"]
    rows = list(ratios)
    cols = 2
    n_rows = math.ceil(len(rows) / cols)
    err = "relmse_excess"
    with figure_style():
        fig = Figure(figsize=(PAGE_WIDTH_IN, 2.6 * n_rows + 0.9), layout="constrained")
        axes = np.ravel(fig.subplots(n_rows, cols, squeeze=False))
        for ax, row in zip(axes, rows, strict=False):
            iv = [p for p in points if p["row"] == row and p["renderer"] == "ivrom"]
            mi = sorted(
                (p for p in points if p["row"] == row and p["renderer"] == "mitsuba"),
                key=lambda p: p["spp"],
            )
            ax.loglog([p["seconds"] for p in mi], [p[err] for p in mi], "o-", color="C0", ms=3)
            for p in mi:
                ax.annotate(
                    str(p["spp"]),
                    (p["seconds"], p[err]),
                    xytext=(-2, 3),
                    textcoords="offset points",
                    ha="right",
                    va="bottom",
                    color="C0",
                )
            for p in iv:
                colour = _SPACING_COLOURS.get(p["sample_spacing"], "0.3")
                hollow = p["storage"] == "float16"
                ax.plot(
                    [p["seconds"]],
                    [p[err]],
                    _SCALE_MARKERS.get(p["intermediate_scale"], "o"),
                    ms=5,
                    mec=colour,
                    mfc="none" if hollow else colour,
                    alpha=0.85,
                )
            front = sorted((p for p in iv if p.get("pareto")), key=lambda p: p["seconds"])
            ax.plot([p["seconds"] for p in front], [p[err] for p in front], "k--", lw=0.8)
            d = details[row]
            ax.plot([d["ivrom_seconds"]], [d["ivrom_relmse_excess"]], "r*", ms=8)
            # Room for the spp labels left of and above each point.
            xs = [p["seconds"] for p in points if p["row"] == row]
            ys = [p[err] for p in points if p["row"] == row]
            ax.set_xlim(min(xs) / 2.5, max(xs) * 1.6)
            ax.set_ylim(min(ys) / 1.6, max(ys) * 2.5)
            ax.set_title(f"{row}: equal-error ratio {ratios[row]:.3g}")
            ax.set_xlabel("seconds per frame")
            ax.set_ylabel("relMSE − reference floor")
        for ax in axes[len(rows) :]:
            ax.axis("off")
        handles = [
            Line2D([], [], color="C0", marker="o", ms=3, label="Mitsuba (label: spp)"),
            Line2D([], [], color="k", ls="--", lw=0.8, label="IVROM Pareto front"),
            Line2D([], [], color="r", marker="*", ls="none", ms=8, label="IVROM default"),
        ]
        handles += [
            Line2D(
                [], [], color="0.3", marker=m, ls="none", mfc="0.3", label=f"intermediate ×{k:g}"
            )
            for k, m in _SCALE_MARKERS.items()
        ]
        handles += [
            Line2D([], [], color=c, marker="o", ls="none", label=f"sample spacing {k:g}")
            for k, c in _SPACING_COLOURS.items()
        ]
        handles.append(
            Line2D([], [], color="0.3", marker="o", ls="none", mfc="none", label="float16 storage")
        )
        fig.legend(handles=handles, loc="outside lower center", ncols=4, frameon=False)
    return fig


def scaling_figure(data: dict[str, Any]):
    """Seconds per frame against voxels and against pixels, a Figure at print size."""
    from matplotlib.figure import Figure

    from experiments.figures import PAGE_WIDTH_IN, figure_style

    sc = data["scaling"]
    with figure_style():
        fig = Figure(figsize=(PAGE_WIDTH_IN, 3.0), layout="constrained")
        a1, a2 = fig.subplots(1, 2)
        a1.loglog([p["voxels"] for p in sc["voxels"]], [p["seconds"] for p in sc["voxels"]], "o-")
        a1.set_title(f"voxels (exponent {sc['voxel_exponent']:.2f})")
        a1.set_xlabel("voxels")
        a1.set_ylabel("seconds per frame")
        a2.loglog([p["pixels"] for p in sc["pixels"]], [p["seconds"] for p in sc["pixels"]], "o-")
        a2.set_title(f"pixels (exponent {sc['pixel_exponent']:.2f})")
        a2.set_xlabel("pixels")
    return fig


def skipping_figure(data: dict[str, Any]):
    """The speed-up of each skipping fast path, a Figure at print size."""
    from matplotlib.figure import Figure

    from experiments.figures import figure_style

    sk = {k: v for k, v in data["skipping"].items() if isinstance(v, dict) and "speedup" in v}
    with figure_style():
        fig = Figure(figsize=(5.0, 0.6 + 0.3 * max(len(sk), 1)), layout="constrained")
        ax = fig.subplots()
        names = list(sk)
        ax.barh(names, [sk[n]["speedup"] or 0 for n in names])
        ax.axvline(1.0, color="k", lw=0.5)
        ax.set_xscale("log")
        ax.set_xlabel("speed-up (off / on, min of repeats)")
    return fig


def plot_bench(data: dict[str, Any], out: str | Path) -> list[str]:
    """Write ``time_vs_error``, ``scaling`` and ``skipping`` as PNG and SVG into ``out`` from
    ``bench.json``'s data (no timing: a stored ``bench.json`` can be plotted again).

    Returns
    -------
    list of str
        The file names written.
    """
    from experiments.figures import save_figure

    out = Path(out)
    written = []
    for name, draw in (
        ("time_vs_error", time_vs_error_figure),
        ("scaling", scaling_figure),
        ("skipping", skipping_figure),
    ):
        written += [p.name for p in save_figure(draw(data), out / f"{name}.png")]
    return written


def bench_schema() -> dict[str, Any]:
    """The JSON Schema of ``bench.json`` (``experiments/schemas/bench.schema.json``)."""
    from importlib import resources

    text = (resources.files("experiments") / "schemas" / "bench.schema.json").read_text()
    return json.loads(text)


#: The top-level keys each section writes that the schema requires.
_SECTION_KEYS = {
    "paper": ("paper_workload",),
    "tve": ("time_vs_error", "equal_error_ratio"),
    "skipping": ("skipping",),
    "scaling": ("scaling",),
}


def validate_bench_json(data: dict[str, Any], sections: tuple[str, ...] = SECTIONS) -> None:
    """Raise ``ValueError`` naming the first place where ``data`` breaks ``bench.json``'s schema
    (:func:`bench_schema`); a run of some ``sections`` only need not hold the others' keys."""
    import jsonschema

    schema = bench_schema()
    skipped = {k for sec, keys in _SECTION_KEYS.items() if sec not in sections for k in keys}
    schema["required"] = [k for k in schema["required"] if k not in skipped]
    validator = jsonschema.Draft202012Validator(schema)
    error = jsonschema.exceptions.best_match(validator.iter_errors(data))
    if error is not None:
        where = ".".join(str(p) for p in error.absolute_path) or "top level"
        raise ValueError(f"bench.json: {where}: {error.message}")


def run_bench(
    cfg: BenchConfig,
    out: Path,
    *,
    context: ReferenceContext | None = None,
    sections: tuple[str, ...] = SECTIONS,
    log=None,
) -> dict[str, Any]:
    """Run the bench, write ``bench.json`` and the PNG plots into ``out``, return the data;
    ``context`` holds the reference cache (the sections that compare against a reference)."""
    from ivrom.atomic import write_text_atomic

    out.mkdir(parents=True, exist_ok=True)
    say = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    t_all = time.perf_counter()
    data: dict[str, Any] = {
        "config": {k: v for k, v in asdict(cfg).items() if k != "speed_spp"}
        | {"speed_spp": cfg.speed_spp},
        "machine": machine_info(),
        "versions": versions(),
    }
    steps = [
        ("paper", "paper_workload", lambda: paper_workload(cfg)),
        ("frames", "frames", lambda: frames(cfg)),
        ("tve", "time_vs_error_full", lambda: time_vs_error(cfg, context)),
        ("skipping", "skipping", lambda: skipping(cfg, context)),
        ("scaling", "scaling", lambda: scaling(cfg)),
        ("speed", "reference_speed", lambda: reference_speed(cfg)),
        ("peers", "peers", lambda: peers(cfg)),
        ("candidates", "engine_candidates", lambda: candidates(cfg)),
    ]
    for short, key, fn in steps:
        if short not in sections:
            continue
        say(f"bench: {key} …")
        t0 = time.perf_counter()
        data[key] = fn()
        say(f"bench: {key} done in {time.perf_counter() - t0:.1f} s")
    if "paper" in sections and cfg.paper_float32:
        say("bench: paper_workload_float32 …")
        alt = replace(cfg, paper_storage="float32")
        data["paper_workload_float32"] = paper_workload(alt)
    tve = data.pop("time_vs_error_full", None)
    if tve is not None:
        data["time_vs_error"] = tve.pop("points")
        data["equal_error_ratio"] = tve.pop("equal_error_ratio")
        data["time_vs_error_info"] = tve
    data["targets"] = targets(data, cfg.name)
    data["seconds"] = time.perf_counter() - t_all
    validate_bench_json(data, tuple(sections))
    if set(sections) >= {"paper", "tve", "skipping", "scaling"}:
        data["plots"] = plot_bench(data, out)
    write_text_atomic(out / "bench.json", json.dumps(data, indent=2) + "\n")
    return data


def summary_lines(data: dict[str, Any]) -> list[str]:
    """A short human-readable table of the headline numbers."""
    lines = []
    pw = data.get("paper_workload")
    if pw:
        shape = "×".join(str(n) for n in pw["shape_zyx"][::-1])
        lines.append(
            f"paper workload {shape} at {pw['image'][0]}², {pw['views']} views, {pw['storage']}:"
        )
        lines.append(f"  volume {pw['volume_s']:.2f} s  preprocess {pw['preprocess_s']:.2f} s")
        for m, s in pw["frame_s"].items():
            lines.append(
                f"  {m:12s} min {s['min']:.3f}  median {s['median']:.3f}  max {s['max']:.3f} s"
            )
        lines.append(
            f"  ivrom / blinn-phong {pw['ratio_ivrom_over_blinn_phong']:.2f}   "
            f"peak RSS {pw['peak_rss_mb']:.0f} MB"
        )
    for row, r in (data.get("equal_error_ratio") or {}).items():
        lines.append(f"equal-error ratio {row:12s} {r:.3g}")
    for name, s in (data.get("skipping") or {}).items():
        if isinstance(s, dict) and "speedup" in s:
            lines.append(
                f"skipping {name:22s} on {s['on_s']:.3f} s  off {s['off_s']:.3f} s  "
                f"×{s['speedup']:.2f}"
            )
    sc = data.get("scaling")
    if sc:
        v_exp, p_exp = sc["voxel_exponent"], sc["pixel_exponent"]
        lines.append(f"scaling exponents: voxels {v_exp:.2f}  pixels {p_exp:.2f}")
    for name, peer in (data.get("peers") or {}).items():
        lines.extend(_peer_lines(name, peer))
    for name, cand in (data.get("engine_candidates") or {}).items():
        if "skipped" in cand:
            lines.append(f"engine candidate {name} skipped: {cand['skipped']}")
            continue
        f, d = cand["frame_s"]["fused"], cand["frame_s"][name]
        lines.append(
            f"engine candidate {name} ({cand['model']}, {cand['views']} views × "
            f"{cand['repeats']}): median {d['median']:.3f} s vs fused {f['median']:.3f} s, "
            f"{name} / fused {cand['ratio_median']:.2f}, images within "
            f"{cand['max_abs_diff_rel']:.1e} of the peak"
        )
    lines.extend(_frames_lines(data.get("frames")))
    lines.extend(_target_lines(data.get("targets") or []))
    return lines


def _frames_lines(fr: dict[str, Any] | None) -> list[str]:
    """The summary's small-workload frames and refinement levels."""
    if not fr:
        return []
    shape = "×".join(str(n) for n in fr["shape_zyx"][::-1])
    cells = [f"{m} {1000 * s['median']:.1f}" for m, s in fr["frame_s"].items()]
    cells += [f"{m} {1000 * s['median']:.1f}" for m, s in fr["numpy_only_frame_s"].items()]
    lv = fr["levels"]
    levels = ", ".join(
        f"{k} {1000 * lv[k]['frame_s']:.1f} ms ({lv[k]['total_s']:.2f} s first)"
        for k in ("1-fused", "1-numpy", "2-numpy", "4-numpy")
    )
    return [
        f"frames {shape} at {fr['image'][0]}², median ms: " + ", ".join(cells),
        f"refinement, ivrom on {'×'.join(str(n) for n in lv['shape_zyx'][::-1])}: {levels}",
    ]


def _target_lines(entries: list[dict[str, Any]]) -> list[str]:
    """The summary's targets: each value against its bound, met, missed or not measured."""
    lines = ["targets (the full preset on the machine they were set on):"] if entries else []
    for t in entries:
        if t["value"] is None:
            verdict = "not measured"
        else:
            verdict = {True: "met", False: "missed", None: "not judged"}[t["met"]]
        value = "–" if t["value"] is None else f"{t['value']:.3g}"
        lines.append(f"  {t['title']:52s} {value:>8s} ≤ {t['target']:g}  {verdict}")
    return lines


def _peer_lines(name: str, peer: dict[str, Any]) -> list[str]:
    """The summary's lines for one peer: its frames and IVROM's beside them, or its skip."""
    if "skipped" in peer:
        return [f"peer {name} skipped: {peer['skipped']}"]
    w = peer.get("workload", {})
    shape = "×".join(str(n) for n in w.get("shape_zyx", [])[::-1])
    px = w.get("image", ["?"])[0]
    f = peer["frame_s"]
    lines = [
        f"peer {name} ({peer.get('renderer', name)} {peer.get('version', '')}, "
        f"{peer['threads']} threads) on {shape} at {px}², {w.get('views')} views × "
        f"{w.get('repeats')}:",
        f"  {name:18s} min {f['min']:.3f}  median {f['median']:.3f} s   "
        f"preprocess {peer['preprocess_s']:.2f} s",
    ]
    for model, s in peer["ivrom_frame_s"].items():
        ratio = peer["ratio_ivrom_over_peer"].get(model)
        lines.append(
            f"  ivrom {model:12s} min {s['min']:.3f}  median {s['median']:.3f} s   "
            f"ivrom / {name} {ratio:.2f}"
        )
    return lines


def _child_main(kind: str, params_json: str) -> int:
    params = json.loads(params_json)

    children = {
        "paper": _paper_child,
        "frames": _frames_child,
        "speed": _speed_child,
        "engines": _engines_child,
        "peers": _peers_child,
        "candidates": _candidates_child,
    }
    result = children[kind](params)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":  # pragma: no cover - the bench's child processes
    if len(sys.argv) == 4 and sys.argv[1] == "--child":
        sys.exit(_child_main(sys.argv[2], sys.argv[3]))
    sys.exit(
        "usage: python -m experiments.performance.bench --child KIND PARAMS (use `ivrom bench`)"
    )
