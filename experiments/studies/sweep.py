"""Sweeps: a grid of scene variants, each compared with its Mitsuba reference, run on Dask.

A sweep file names a base scene and axes of dotted scene keys; every point of the grid is one
:func:`experiments.comparison.compare.compare` (all decomposed rows). Points run as Dask tasks, on
an embedded :class:`~distributed.LocalCluster` by default or on an existing cluster, and each
finished point is appended to ``DIR/results.jsonl`` as one JSON line, so a sweep that is killed
resumes where it stopped.

The sweep file (TOML)::

    base = "phantom"              # a built-in scene name or a scene TOML (relative to this file)
    mode = "product"              # every combination; "zip": the i-th value of every axis
    set = ["camera.width=48"]     # optional: overrides of the base, before the axes
    [axes]                        # dotted scene keys -> lists of values
    "camera.beta_deg" = [0, 30, 60]
    "transfer.sigma_t" = [[0.0, 0.5, 2.0], [0.0, 1.0, 4.0]]
    "reference.spp" = [256]       # the reference's settings live under [reference] in the scene
    [labels]                      # optional: a name and one number per value, for tables, plots
    "transfer.sigma_t" = { name = "density scale", values = [1, 2] }
    [quick]                       # optional: what --quick changes besides the grid
    set = ["reference.spp=32"]

``--quick`` keeps the first and the last value of every axis (``2^k`` points of a product, two
of a zip) and applies ``[quick].set`` to the base.

Point identity: ``id`` is a SHA-256 (16 hex characters) of the base scene's content hash (after
``set``) and the point's parameters as written (canonical JSON), so it survives a restart, and
editing the sweep (adding a value to an axis) keeps the ids of the points it already had.
Results are an append-only log keyed by ``id``; the last record of an id counts. A rerun skips
every id with a record, ``ok`` or ``failed``: a failure from a bad parameter fails again the
same way, so failed points are retried only with ``retry_failed`` (``--retry-failed``); an ``ok``
point whose record lacks one of the sweep's ``rows`` runs again (its reference comes from the
cache). Ids do not depend on the code: after changing the renderer, ``fresh`` (``--fresh``)
starts over.

References: the points that share a reference (the same scene apart from ``[ivrom]``, the same
``[reference]`` settings) are chained: the first one renders it into the shared cache, the
others start once it is there, so no reference is rendered twice (on a cluster of several
machines the cache folder must be shared between them).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib.util
import io
import itertools
import json
import math
import os
import re
import socket
import sys
import time
import tomllib
import traceback
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from experiments.studies.sweep_results import (
    RESULTS_FILE,
    SPEC_FILE,
    ResultsLog,
    lock_sweep_folder,
    read_results,
)
from ivrom.atomic import make_output_folder, write_text_atomic
from ivrom.budget import check_sweep_points
from ivrom.errors import InputError
from ivrom.scene import Scene, builtin_scenes, load_scene, scene_from_dict
from ivrom.volume import check_regular_file

if TYPE_CHECKING:
    from reference.context import ReferenceContext

__all__ = [
    "RESULTS_FILE",
    "SPEC_FILE",
    "Axis",
    "Point",
    "SweepSpec",
    "SweepSummary",
    "default_workers",
    "load_sweep",
    "mean_luminance",
    "pending_points",
    "pixel_statistics",
    "point_scene",
    "read_results",
    "run_point",
    "run_sweep",
]

MODES = ("product", "zip")
_TOP_KEYS = {"base", "mode", "set", "axes", "labels", "quick", "rows"}
# BT.709 luminance weights: the energies recorded per row are mean luminances over the mask.
_LUMINANCE = np.array([0.2126, 0.7152, 0.0722])
_LOG_LINES = 20
_ADDRESS = re.compile(r"(tcp|tls)://(\[[0-9a-fA-F:]+\]|[^\s/:\[\]]+):\d{1,5}")
_CONNECT_S = 10


# -- the sweep file ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Axis:
    """One axis of the grid.

    Attributes
    ----------
    key : str
        A dotted scene key, ``TABLE.KEY``.
    values : tuple
        The values, as TOML gave them (lists stay lists), JSON-ready.
    name : str
        What tables and plots call the axis (default: the key).
    numbers : tuple of float or None
        One number per value for plots: ``[labels]``' values, else the value itself where it is
        a number, else ``None``.
    """

    key: str
    values: tuple[Any, ...]
    name: str
    numbers: tuple[float | None, ...]


@dataclass(frozen=True)
class Point:
    """One point of the grid.

    Attributes
    ----------
    index : int
        Its position in the grid's order.
    id : str
        Stable identity (see the module notes).
    params : dict
        Axis key → value.
    numbers : dict
        Axis key → the value's number for plots (or ``None``).
    """

    index: int
    id: str
    params: dict[str, Any]
    numbers: dict[str, float | None]

    def describe(self) -> str:
        """``key=value, …`` on one line, values in JSON."""
        return ", ".join(f"{k}={json.dumps(v)}" for k, v in self.params.items())


@dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep file.

    Attributes
    ----------
    name : str
        The file's stem.
    base : str
        The base scene as written.
    base_scene : Scene
        The base with the file's ``set`` overrides applied.
    mode : str
        ``product`` or ``zip``.
    axes : tuple of Axis
    overrides : tuple of str
        The ``set`` list.
    quick_overrides : tuple of str
        ``[quick].set``.
    quick : bool
        Whether this is the ``--quick`` version.
    rows : tuple of str
        Opt-in comparison rows (:data:`experiments.comparison.compare.EXTRA_ROWS`) every point runs
        besides the default ones (the file's ``rows = [...]``).
    """

    name: str
    base: str
    base_scene: Scene
    mode: str
    axes: tuple[Axis, ...]
    overrides: tuple[str, ...] = ()
    quick_overrides: tuple[str, ...] = ()
    quick: bool = False
    rows: tuple[str, ...] = ()

    def points(self) -> list[Point]:
        """Every point, in grid order (the last axis varies fastest in a product)."""
        base_hash = self.base_scene.content_hash()
        if not self.axes:
            combos: Iterable[tuple[int, ...]] = [()]
        elif self.mode == "product":
            combos = itertools.product(*(range(len(a.values)) for a in self.axes))
        else:
            combos = ((i,) * len(self.axes) for i in range(len(self.axes[0].values)))
        out = []
        for index, combo in enumerate(combos):
            params = {a.key: a.values[i] for a, i in zip(self.axes, combo, strict=True)}
            numbers = {a.key: a.numbers[i] for a, i in zip(self.axes, combo, strict=True)}
            out.append(Point(index, point_id(base_hash, params), params, numbers))
        return out

    def quick_version(self) -> SweepSpec:
        """The ``--quick`` sweep: each axis cut to its first and last value, ``[quick].set``
        applied to the base."""
        axes = tuple(
            dataclasses.replace(
                a,
                values=(a.values[0], a.values[-1]) if len(a.values) > 1 else a.values,
                numbers=(a.numbers[0], a.numbers[-1]) if len(a.numbers) > 1 else a.numbers,
            )
            for a in self.axes
        )
        base = (
            self.base_scene.with_overrides(self.quick_overrides)
            if self.quick_overrides
            else self.base_scene
        )
        return dataclasses.replace(self, axes=axes, base_scene=base, quick=True)

    def to_json(self) -> dict[str, Any]:
        """``sweep.json``: the spec, the base scene and every point with its id."""
        return {
            "name": self.name,
            "base": self.base,
            "base_hash": self.base_scene.content_hash(),
            "base_toml": self.base_scene.to_toml(),
            # Where the base scene's relative paths (volume.source) resolve: heldout and plot
            # read them from any folder.
            "base_dir": os.path.abspath(self.base_scene.base_dir),
            "mode": self.mode,
            "quick": self.quick,
            "rows": list(self.rows),
            "set": list(self.overrides) + (list(self.quick_overrides) if self.quick else []),
            "axes": [
                {"key": a.key, "name": a.name, "values": list(a.values), "numbers": list(a.numbers)}
                for a in self.axes
            ],
            "points": [
                {"index": p.index, "id": p.id, "params": p.params, "numbers": p.numbers}
                for p in self.points()
            ],
        }


def point_id(base_hash: str, params: dict[str, Any]) -> str:
    """The stable identity of a point: SHA-256 (hex, 16 chars) of the base hash and the params."""
    text = json.dumps({"base": base_hash, "params": params}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _scene_keys() -> dict[str, set[str]]:
    scene = Scene()
    return {
        f.name: {g.name for g in dataclasses.fields(getattr(scene, f.name))}
        for f in dataclasses.fields(Scene)
        if dataclasses.is_dataclass(getattr(scene, f.name))
    }


def _check_key(key: str, where: str) -> tuple[str, str]:
    parts = key.split(".")
    known = _scene_keys()
    if len(parts) != 2 or not all(parts):
        raise InputError(f"{where}: axis {key!r} must be a dotted scene key TABLE.KEY")
    table, name = parts
    if table not in known:
        raise InputError(f"{where}: axis {key!r}: unknown table [{table}]")
    if name not in known[table]:
        raise InputError(f"{where}: axis {key!r}: unknown key {key}")
    return table, name


def _json_ready(value: Any, where: str) -> Any:
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError):
        raise InputError(f"{where}: values must be numbers, strings, booleans or lists") from None
    return value


def _string_list(raw: Any, where: str) -> tuple[str, ...]:
    if not isinstance(raw, list) or not all(isinstance(x, str) for x in raw):
        raise InputError(f'{where} must be a list of "TABLE.KEY=VALUE" strings')
    return tuple(raw)


def _parse_axes(raw: Any, labels: Any, where: str) -> tuple[Axis, ...]:
    if not isinstance(raw, dict):
        raise InputError(f"{where}: [axes] must be a table of dotted keys")
    if not isinstance(labels, dict):
        raise InputError(f"{where}: [labels] must be a table")
    extra = sorted(set(labels) - set(raw))
    if extra:
        raise InputError(f"{where}: [labels] names {extra[0]!r}, which is not an axis")
    axes = []
    for key, values in raw.items():
        if isinstance(values, dict):
            raise InputError(
                f'{where}: axis {key!r} is a table; quote dotted keys: "{key}.KEY" = [...]'
            )
        _check_key(key, where)
        if not isinstance(values, list) or not values:
            raise InputError(f"{where}: axis {key!r} must be a non-empty list of values")
        _json_ready(values, f"{where}: axis {key!r}")
        label = labels.get(key, {})
        if not isinstance(label, dict) or set(label) - {"name", "values"}:
            raise InputError(f"{where}: labels of {key!r} must be {{ name = ..., values = [...] }}")
        name = label.get("name", key)
        if not isinstance(name, str):
            raise InputError(f"{where}: labels of {key!r}: name must be a string")
        if "values" in label:
            numbers = label["values"]
            if (
                not isinstance(numbers, list)
                or len(numbers) != len(values)
                or not all(_is_number(x) for x in numbers)
            ):
                raise InputError(
                    f"{where}: labels of {key!r}: values must be {len(values)} numbers, one per "
                    "axis value"
                )
            numbers = [float(x) for x in numbers]
        else:
            numbers = [float(v) if _is_number(v) else None for v in values]
        axes.append(Axis(key, tuple(values), name, tuple(numbers)))
    return tuple(axes)


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and check a sweep file.

    Raises
    ------
    InputError
        Unreadable or malformed TOML, an unknown top-level key, mode or scene key, axes of
        different lengths in ``zip`` mode, bad labels, or a base scene that does not load.
        (A *value* that makes a point's scene invalid is not an error here: that point fails
        alone when it runs.)
    """
    path = Path(path)
    where = f"sweep file {path}"
    try:
        check_regular_file(path, where)
        raw = tomllib.loads(path.read_text())
    except RecursionError:
        raise InputError(f"{where}: malformed TOML: nested too deeply") from None
    except FileNotFoundError:
        raise InputError(f"{where}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{where}: is a directory") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{where}: {getattr(e, 'strerror', None) or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{where}: malformed TOML: {e}") from None
    unknown = sorted(set(raw) - _TOP_KEYS)
    if unknown:
        raise InputError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(_TOP_KEYS)})")
    base = raw.get("base")
    if not isinstance(base, str) or not base:
        raise InputError(f"{where}: base must be a scene name or a scene TOML path")
    mode = raw.get("mode", "product")
    if mode not in MODES:
        raise InputError(f"{where}: mode must be one of {', '.join(MODES)}, got {mode!r}")
    overrides = _string_list(raw.get("set", []), f"{where}: set")
    quick = raw.get("quick", {})
    if not isinstance(quick, dict) or set(quick) - {"set"}:
        raise InputError(f"{where}: [quick] may hold only set = [...]")
    quick_overrides = _string_list(quick.get("set", []), f"{where}: [quick] set")
    axes = _parse_axes(raw.get("axes", {}), raw.get("labels", {}), where)
    rows = _extra_rows(raw.get("rows", []), where)
    if mode == "zip" and len({len(a.values) for a in axes}) > 1:
        lengths = ", ".join(f"{a.key}: {len(a.values)}" for a in axes)
        raise InputError(f"{where}: mode zip needs axes of one length ({lengths})")
    # Counted from the axes' lengths, before any point is listed.
    lengths = [len(a.values) for a in axes]
    n_points = math.prod(lengths) if mode == "product" else max(lengths, default=1)
    check_sweep_points(where, n_points)
    located = base
    if base not in builtin_scenes() and not Path(base).is_absolute():
        beside = path.parent / base
        located = str(beside) if beside.exists() else base
    try:
        scene = load_scene(located, overrides)
        if quick_overrides:
            scene.with_overrides(quick_overrides)
    except InputError as e:
        raise InputError(f"{where}: base: {e}") from None
    return SweepSpec(
        name=path.stem,
        base=base,
        base_scene=scene,
        mode=mode,
        axes=axes,
        overrides=overrides,
        quick_overrides=quick_overrides,
        rows=rows,
    )


def _extra_rows(raw: Any, where: str) -> tuple[str, ...]:
    """The file's ``rows``: names of opt-in comparison rows, each known and not a default."""
    from experiments.comparison.compare import EXTRA_ROWS

    names = _string_list(raw, f"{where}: rows")
    known = {r.name for r in EXTRA_ROWS}
    for n in names:
        if n not in known:
            raise InputError(
                f"{where}: rows: {n!r} is not an opt-in row (choose from "
                f"{', '.join(sorted(known))}; the default rows always run)"
            )
    return tuple(dict.fromkeys(names))


def point_scene(base: Scene, params: dict[str, Any]) -> Scene:
    """The base scene with a point's values set (validated like a scene file).

    Raises
    ------
    InputError
        A value the scene format refuses.
    """
    raw = base.to_dict()
    for key, value in params.items():
        table, name = _check_key(key, "sweep")
        raw.setdefault(table, {})[name] = value
    return scene_from_dict(raw, name=base.name, base_dir=base.base_dir)


# -- one point (runs on a Dask worker) ------------------------------------------------------------
def _finite(x: Any) -> Any:
    """JSON-ready: non-finite floats become ``None`` (strict JSON has no NaN or infinity)."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def mean_luminance(image: np.ndarray, mask: np.ndarray, stderr: np.ndarray | None = None):
    """Mean luminance over the mask (radiance units), and its standard error.

    The standard error of the mean of ``n`` independent pixels is ``√(Σ s²) / n``; a pixel's
    luminance error is bounded by ``Σ_c w_c s_c`` (the channels share their paths, so they are
    correlated: the bound assumes they are fully so).
    """
    lum = image[mask].astype(np.float64) @ _LUMINANCE
    n = max(int(mask.sum()), 1)
    mean = float(lum.sum() / n)
    if stderr is None:
        return mean, None
    s = stderr[mask].astype(np.float64) @ _LUMINANCE
    return mean, float(np.sqrt(np.sum(s * s)) / n)


def pixel_statistics(
    image: np.ndarray, target: np.ndarray, mask: np.ndarray, stderr: np.ndarray | None = None
) -> dict[str, Any]:
    """How a row's image matches its estimator pixel by pixel, in numbers a scale can be applied
    to later (``ivrom study``'s held-out scale).

    Parameters
    ----------
    image, target : ndarray, shape (H, W, 3)
        The row's IVROM radiance and the reference estimator's (radiance units).
    mask : ndarray of bool, shape (H, W)
        The medium's pixels.
    stderr : ndarray, shape (H, W, 3), optional
        The target's per-pixel standard error.

    Returns
    -------
    dict
        ``r``: the Pearson correlation of the two luminances over the mask (``None`` where
        either is constant); ``r_ceiling``: what ``r`` reads for a noise-free exact image
        against this noisy target, ``√(1 − mean(s²) / var(t))`` over the mask, ``s`` the
        luminance's standard error (a bound, as :func:`mean_luminance`'s), ``t`` its luminance
        (``None`` without ``stderr``; 0 where the noise outweighs the image's variation);
        ``relmse_terms``: ``[A, B, C]``, the means over the mask's pixels
        and channels of ``x²/w``, ``x t/w`` and ``t²/w`` with ``x``, ``t`` the two images
        divided by the target's mean and ``w = t² + ε``, so that the relMSE of the image scaled
        by ``s`` is ``s² A − 2 s B + C`` (:func:`experiments.comparison.metrics.relmse` at ``s =
        1``).
    """
    from experiments.comparison.metrics import RELMSE_EPSILON

    x = image[mask].astype(np.float64)
    t = target[mask].astype(np.float64)
    lx, lt = x @ _LUMINANCE, t @ _LUMINANCE
    r = ceiling = None
    if lx.size > 1 and np.ptp(lx) > 0 and np.ptp(lt) > 0:
        r = float(np.corrcoef(lx, lt)[0, 1])
    if stderr is not None and lt.size > 1 and np.var(lt) > 0:
        # Spearman 1904's attenuation of a correlation by measurement error: the noise's share
        # of the target's variance caps any image's correlation with it.
        s = stderr[mask].astype(np.float64) @ _LUMINANCE
        ceiling = float(np.sqrt(max(0.0, 1.0 - np.mean(s * s) / np.var(lt))))
    scale = float(t.mean()) if t.size else 0.0
    terms = None
    if scale > 0:
        # Rousselle et al. 2011's relMSE, expanded in the scale
        # (experiments.comparison.metrics.relmse).
        xn, tn = x / scale, t / scale
        w = tn**2 + RELMSE_EPSILON
        terms = [float(np.mean(xn**2 / w)), float(np.mean(xn * tn / w)), float(np.mean(tn**2 / w))]
    return {"r": r, "r_ceiling": ceiling, "relmse_terms": terms}


def _worker_identity() -> tuple[str, int]:
    """The Dask worker's address (or ``local``) and its thread count."""
    try:
        from distributed import get_worker

        w = get_worker()
        return str(w.address), int(w.state.nthreads)
    except (ImportError, ValueError):
        return "local", 1


def run_point(
    base: Scene,
    point: Point,
    *,
    run: str,
    context: ReferenceContext,
    threads_by_worker: dict[str, int] | None = None,
    rows: Sequence[str] = (),
) -> dict[str, Any]:
    """Compare one point's scene with its reference and return its ``results.jsonl`` record.

    Runs on a Dask worker. Every exception is caught and returned as a ``failed`` record, so one
    bad point cannot stop the sweep.

    Parameters
    ----------
    base : Scene
    point : Point
    run : str
        The id of the sweep run that submitted it (recorded).
    context : ReferenceContext
        The shared reference cache (its folder absolute: workers may run elsewhere), the Mitsuba
        variant (None: the best the worker has) and the DrJit and IVROM threads (None:
        ``threads_by_worker`` for this worker, else this machine's cores divided by the
        worker's Dask threads); its progress is never shown (many points).
    threads_by_worker : dict, optional
        Worker address → threads, computed by the driver so that workers sharing a machine share
        its cores.
    rows : sequence of str
        Opt-in rows to run besides the default ones (:attr:`SweepSpec.rows`).

    Returns
    -------
    dict
        ``{"id", "index", "status": "ok" | "failed", "params", "numbers", "seconds", "worker",
        "host", "pid", "threads", "run", "finished"}`` plus, when ``ok``, ``scene_hash``,
        ``reference``, ``mask_pixels`` and ``rows`` (per row: ``metrics``, ``floors``,
        ``energy`` = ``{"ivrom", "reference", "reference_stderr"}`` in radiance units,
        ``pixels`` (:func:`pixel_statistics`), ``ivrom_seconds``), or, when ``failed``,
        ``error`` and ``traceback``; ``log`` holds the point's diagnostic lines.
    """
    t0 = time.perf_counter()
    worker, nthreads = _worker_identity()
    threads = context.threads
    if threads is None:
        threads = (threads_by_worker or {}).get(worker) or max(
            1, (os.cpu_count() or 1) // max(nthreads, 1)
        )
    context = context.replace(threads=threads, progress=False)
    record: dict[str, Any] = {
        "id": point.id,
        "index": point.index,
        "params": point.params,
        "numbers": point.numbers,
    }
    log = io.StringIO()
    try:
        with contextlib.redirect_stderr(log):
            record.update(_compare_point(base, point, context, rows))
        record["status"] = "ok"
    except Exception as e:
        record["status"] = "failed"
        record["error"] = f"{type(e).__name__}: {e}"
        record["traceback"] = traceback.format_exc(limit=-6).splitlines()[-12:]
    record.update(
        {
            "seconds": time.perf_counter() - t0,
            "worker": worker,
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "threads": int(threads),
            "run": run,
            "finished": datetime.now(UTC).isoformat(timespec="seconds"),
            "log": log.getvalue().splitlines()[-_LOG_LINES:],
        }
    )
    return _finite(record)


def _compare_point(
    base: Scene, point: Point, context: ReferenceContext, rows: Sequence[str] = ()
) -> dict[str, Any]:
    from experiments.comparison.compare import ROW_NAMES, compare
    from reference.settings import ReferenceSettings

    scene = point_scene(base, point.params)
    # Points vary the reference as reference.spp and so on: the point scene's own table.
    settings = ReferenceSettings.from_scene(scene)
    scene_hash = scene.content_hash()
    if scene.ivrom.threads == 0:
        # IVROM's default is one thread per CPU: on a worker that shares the machine that would
        # oversubscribe it; the image does not depend on the thread count.
        scene = scene.replace(ivrom=dataclasses.replace(scene.ivrom, threads=context.threads))
    c = compare(
        scene, rows=(*ROW_NAMES, *rows) if rows else None, settings=settings, context=context
    )
    prov = c.reference.provenance
    rows = {}
    for r in c.rows:
        est = r.row.reference_estimator
        ivrom_e, _ = mean_luminance(r.image, c.mask)
        ref_e, ref_s = mean_luminance(c.reference.mean[est], c.mask, c.reference.stderr[est])
        rows[r.name] = {
            "pixels": pixel_statistics(
                r.image, c.reference.mean[est], c.mask, c.reference.stderr[est]
            ),
            "ivrom_model": r.row.ivrom_model,
            "reference_estimator": est,
            "overrides": list(r.row.overrides),
            "metrics": r.metrics,
            "floors": r.floors,
            "energy": {"ivrom": ivrom_e, "reference": ref_e, "reference_stderr": ref_s},
            "ivrom_seconds": r.ivrom_seconds,
        }
    return {
        "scene_hash": scene_hash,
        "reference": {
            "key": c.reference_key,
            "cached": bool(c.reference.cached),
            "seconds": float(c.reference.seconds),
            "spp": int(prov.get("spp", 0)),
            "passes": int(prov.get("passes", 0)),
            "seed": settings.seed,
            "variant": str(prov.get("variant", "")),
        },
        "mask_pixels": int(c.mask.sum()),
        "rows": rows,
    }


# -- the driver ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class SweepSummary:
    """What a sweep run did.

    Attributes
    ----------
    out : Path
        The output folder.
    total : int
        Points in the sweep.
    skipped : int
        Points already finished by an earlier run (not run again).
    ran, ok, failed : int
        Points run now, and how they ended.
    seconds : float
        Wall seconds of this run.
    scheduler : str
        The scheduler's address.
    workers : int
        Workers the cluster had when the sweep started.
    failed_points : tuple of (str, str)
        ``(params, error)`` of the points that failed in this run.
    """

    out: Path
    total: int
    skipped: int
    ran: int
    ok: int
    failed: int
    seconds: float
    scheduler: str
    workers: int
    failed_points: tuple[tuple[str, str], ...] = field(default=())

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["out"] = str(self.out)
        d["failed_points"] = [list(x) for x in self.failed_points]
        return d


def default_workers() -> int:
    """Workers of the embedded cluster: ``min(2, cores)``; each gets ``cores // workers``
    DrJit threads."""
    return max(1, min(2, os.cpu_count() or 1))


def _reference_group(base: Scene, point: Point) -> str | None:
    """What decides a point's reference (its scene without ``[ivrom]`` and its ``[reference]``
    settings), or ``None`` if its scene does not build (it then runs, and fails, alone)."""
    from reference.estimators import reference_hash

    try:
        scene = point_scene(base, point.params)
    except InputError:
        return None
    r = scene.reference
    return f"{reference_hash(scene)}:{r.spp}:{r.passes}:{r.seed}:{r.max_depth}"


#: distributed's loggers that report a closing cluster's goodbyes (a worker's heartbeat to a
#: scheduler already gone, with a traceback; a nanny killing a slow worker).
_SHUTDOWN_LOGGERS = ("distributed", "distributed.worker", "distributed.nanny", "distributed.core")


def _quiet_loggers() -> dict[str, int]:
    import logging

    levels = {}
    for name in _SHUTDOWN_LOGGERS:
        logger = logging.getLogger(name)
        levels[name] = logger.level
        logger.setLevel(logging.CRITICAL)
    return levels


@contextlib.contextmanager
def _quiet_shutdown(client):
    """While an embedded cluster closes after its work is done, its workers (each its own
    process) and this process's scheduler and nannies log nothing below CRITICAL: a successful
    sweep ends on its summary, not on a heartbeat's traceback."""
    import logging

    with contextlib.suppress(Exception):  # workers already gone: nothing to quiet
        client.run(_quiet_loggers)
    levels = _quiet_loggers()
    try:
        yield
    finally:
        for name, level in levels.items():
            logging.getLogger(name).setLevel(level)


@contextlib.contextmanager
def _client(scheduler: str | None, workers: int | None, dashboard: bool):
    from distributed import Client, LocalCluster

    if scheduler is not None:
        if not _ADDRESS.fullmatch(scheduler):
            raise InputError(f"--scheduler {scheduler!r}: expected tcp://HOST:PORT")
        try:
            client = Client(scheduler, timeout=f"{_CONNECT_S}s")
        except (OSError, TimeoutError, ValueError) as e:
            raise InputError(f"--scheduler {scheduler}: cannot connect ({e})") from None
        try:
            yield client
        finally:
            client.close()
        return
    if dashboard and importlib.util.find_spec("bokeh") is None:
        # Without bokeh Dask starts no dashboard and says so only in a debug log.
        raise InputError("--dashboard needs the bokeh package, which is not installed")
    n = workers if workers is not None else default_workers()
    cluster = LocalCluster(
        n_workers=n,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        # The dashboard on loopback only, like the scheduler (Dask's ":0" means every interface);
        # a free port either way, so another cluster holding 8787 costs no warning.
        dashboard_address="127.0.0.1:0",
    )
    client = None
    try:
        client = Client(cluster)
        if dashboard:
            print(f"sweep: dashboard at {client.dashboard_link}", file=sys.stderr)
        yield client
    finally:
        with _quiet_shutdown(client) if client is not None else contextlib.nullcontext():
            if client is not None:
                client.close()
            cluster.close()


def _threads_by_worker(client) -> dict[str, int]:
    """Worker address → DrJit/IVROM threads: the machine's cores shared by all Dask threads of
    the workers on that machine (Dask sets OMP/MKL threads to 1 in its workers; DrJit ignores
    that, so it is told explicitly)."""
    info = client.scheduler_info(n_workers=-1)["workers"]
    cpus = client.run(os.cpu_count)
    per_host: dict[str, int] = {}
    for w in info.values():
        per_host[w["host"]] = per_host.get(w["host"], 0) + int(w["nthreads"])
    return {
        addr: max(1, int(cpus.get(addr) or 1) // max(per_host[w["host"]], 1))
        for addr, w in info.items()
    }


def _progress(total: int, enabled: bool | None):
    from tqdm import tqdm

    disable = not sys.stderr.isatty() if enabled is None else not enabled
    return tqdm(total=total, unit="point", desc="sweep", file=sys.stderr, disable=disable)


def run_sweep(
    spec: SweepSpec,
    out: str | Path,
    *,
    client=None,
    scheduler: str | None = None,
    workers: int | None = None,
    dashboard: bool = False,
    context: ReferenceContext | None = None,
    retry_failed: bool = False,
    fresh: bool = False,
    on_record: Callable[[dict[str, Any]], None] | None = None,
) -> SweepSummary:
    """Run every unfinished point of a sweep on Dask, appending each result as it finishes.

    Parameters
    ----------
    spec : SweepSpec
    out : str or Path
        Output folder: ``sweep.json`` (the spec and its points) and ``results.jsonl``.
    client : distributed.Client, optional
        Use this client (and its cluster) as it is.
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running scheduler; default: an embedded ``LocalCluster``.
    workers : int, optional
        Workers of the embedded cluster (default :func:`default_workers`), one thread each.
    dashboard : bool
        Serve the embedded cluster's dashboard (on a free port; its link is printed).
    context : ReferenceContext, optional
        The reference cache (default ``$IVROM_CACHE`` or ``~/.cache/ivrom``; workers must see
        it), the Mitsuba variant of every point (default: each worker's best), the DrJit and
        IVROM threads per point (default: the worker's share of its machine's cores) and the
        sweep's progress bar on stderr (default: when stderr is a terminal).
    retry_failed : bool
        Run points again whose last record is ``failed``.
    fresh : bool
        Start over: delete ``results.jsonl`` first. Ids do not change with the code, so after a
        change of the renderer or the reference a resumed sweep would keep the old results.
    on_record : callable, optional
        Called with each record after it is written.

    Returns
    -------
    SweepSummary

    Raises
    ------
    InputError
        The output folder cannot be written, another sweep holds it
        (:func:`experiments.studies.sweep_results.lock_sweep_folder`), or the scheduler cannot be
        reached.
    """
    from reference.cache import default_cache_dir
    from reference.context import ReferenceContext

    context = context if context is not None else ReferenceContext()
    t0 = time.perf_counter()
    out = Path(out)
    make_output_folder(out)
    # One sweep per folder at a time: a second would run every unfinished point again.
    with lock_sweep_folder(out):
        points = _unique(spec.points())
        todo = _unfinished(spec, out, points, retry_failed=retry_failed, fresh=fresh)
        # Absolute: the workers may run elsewhere.
        cache = Path(context.cache_dir or default_cache_dir()).resolve()
        ran = _Ran()
        if todo:
            cluster = _Cluster(client, scheduler, workers, dashboard)
            ran = _run_points(spec, out, todo, context.replace(cache_dir=cache), cluster, on_record)
        return SweepSummary(
            out=out,
            total=len(points),
            skipped=len(points) - len(todo),
            ran=ran.ok + ran.failed,
            ok=ran.ok,
            failed=ran.failed,
            seconds=time.perf_counter() - t0,
            scheduler=ran.address,
            workers=ran.workers,
            failed_points=tuple(ran.failures),
        )


def _unfinished(
    spec: SweepSpec, out: Path, points: list[Point], *, retry_failed: bool, fresh: bool
) -> list[Point]:
    """Write ``sweep.json`` and return the points ``results.jsonl`` does not hold finished
    (``fresh``: after deleting it; ``retry_failed``: failed ones too; an ``ok`` point without a
    row of ``spec.rows``: again)."""
    write_text_atomic(out / SPEC_FILE, json.dumps(spec.to_json(), indent=1) + "\n")
    if fresh:
        with contextlib.suppress(FileNotFoundError):
            (out / RESULTS_FILE).unlink()
    return pending_points(spec, out, points, retry_failed=retry_failed, repair=True)


def pending_points(
    spec: SweepSpec,
    out: str | Path,
    points: Sequence[Point] | None = None,
    *,
    retry_failed: bool = False,
    repair: bool = False,
) -> list[Point]:
    """The points of ``spec`` (or ``points``) that ``out/results.jsonl`` does not hold finished:
    no record, a ``failed`` one with ``retry_failed``, or an ``ok`` one without a row of
    ``spec.rows``; ``repair``: cut a truncated last line off the file
    (:func:`experiments.studies.sweep_results.read_results`)."""
    done = read_results(Path(out) / RESULTS_FILE, repair=repair)
    finished = {"ok"} | (set() if retry_failed else {"failed"})

    def unfinished(p: Point) -> bool:
        record = done.get(p.id, {})
        if record.get("status") == "ok":
            # Rows the sweep asks for now and the record lacks (a row added to the file, a model
            # added to ivrom.render.INDIRECT_MODELS since): run again, its reference cached.
            return any(name not in record.get("rows", {}) for name in spec.rows)
        return record.get("status") not in finished

    return [p for p in (spec.points() if points is None else points) if unfinished(p)]


@dataclass(frozen=True)
class _Cluster:
    """Where the points run: a given client, a scheduler's address, or an embedded cluster of
    ``workers`` (its dashboard served or not)."""

    client: Any
    scheduler: str | None
    workers: int | None
    dashboard: bool


@dataclass
class _Ran:
    """What :func:`_run_points` did: the points ok and failed (with why), and on what."""

    ok: int = 0
    failed: int = 0
    failures: list[tuple[str, str]] = field(default_factory=list)
    address: str = ""
    workers: int = 0


def _run_points(
    spec: SweepSpec,
    out: Path,
    todo: list[Point],
    context: ReferenceContext,
    cluster: _Cluster,
    on_record: Callable[[dict[str, Any]], None] | None,
) -> _Ran:
    """Run ``todo`` on the cluster, the points that share a reference one after the other's
    first (:func:`_drive`), each record appended to ``results.jsonl`` as it finishes."""
    base = spec.base_scene
    groups: dict[str, deque[Point]] = {}
    order: list[deque[Point]] = []
    for p in todo:
        g = _reference_group(base, p) or f"alone:{p.id}"
        if g not in groups:
            groups[g] = deque()
            order.append(groups[g])
        groups[g].append(p)
    ran = _Ran()
    with contextlib.ExitStack() as stack:
        active = cluster.client or stack.enter_context(
            _client(cluster.scheduler, cluster.workers, cluster.dashboard)
        )
        log = ResultsLog(out / RESULTS_FILE)
        stack.callback(log.close)
        if cluster.scheduler is not None:
            try:
                active.wait_for_workers(1, timeout=60)
            except TimeoutError:
                raise InputError(
                    f"--scheduler {cluster.scheduler}: no workers within 60 s"
                ) from None
        ran.address = str(active.scheduler.address)
        ran.workers = len(active.scheduler_info(n_workers=-1)["workers"])
        kwargs = {
            "run": uuid.uuid4().hex[:12],
            "context": context,
            "threads_by_worker": _threads_by_worker(active),
            "rows": spec.rows,
        }
        ran.ok, ran.failed = _drive(
            active, order, base, log, context.progress, ran.failures, on_record, kwargs
        )
    return ran


def _unique(points: Sequence[Point]) -> list[Point]:
    """Points with distinct ids (an axis listing a value twice gives the same point twice)."""
    seen: set[str] = set()
    out = []
    for p in points:
        if p.id not in seen:
            seen.add(p.id)
            out.append(p)
    return out


def _drive(client, order, base, log, progress, failures, on_record, kwargs) -> tuple[int, int]:
    """Submit each reference group's first point, then its others once the reference is in the
    cache; write records as they finish."""
    from distributed import as_completed

    pending: dict[str, tuple[Point, deque[Point]]] = {}

    def submit(p: Point, queue: deque[Point]):
        f = client.submit(run_point, base, p, key=f"ivrom-point-{p.id}-{kwargs['run']}", **kwargs)
        pending[f.key] = (p, queue)
        return f

    first = [submit(q.popleft(), q) for q in order]
    ok = failed = 0
    total = sum(len(q) for q in order) + len(first)
    with _progress(total, progress) as bar:
        stream = as_completed(first)
        for future in stream:
            point, queue = pending.pop(future.key)
            try:
                record = future.result()
            except Exception as e:  # the task itself died (a killed worker, a lost connection)
                record = _finite(
                    {
                        "id": point.id,
                        "index": point.index,
                        "params": point.params,
                        "numbers": point.numbers,
                        "status": "failed",
                        "error": f"{type(e).__name__}: {e}",
                        "worker": None,
                        "run": kwargs["run"],
                        "finished": datetime.now(UTC).isoformat(timespec="seconds"),
                    }
                )
            future.release()
            log.append(record)
            if record["status"] == "ok":
                ok += 1
                # The reference is in the cache now: the rest of the group can run in parallel.
                while queue:
                    stream.add(submit(queue.popleft(), queue))
            else:
                failed += 1
                failures.append((point.describe(), str(record.get("error"))))
                if queue:
                    stream.add(submit(queue.popleft(), queue))
            if on_record is not None:
                on_record(record)
            bar.set_postfix(failed=failed, refresh=False)
            bar.update(1)
    return ok, failed
