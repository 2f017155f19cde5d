"""One point of a sweep, as a Dask task runs it on a worker: its scene's comparison with its
Mitsuba reference (:func:`experiments.comparison.compare.compare`, all decomposed rows), reduced
to the record that :mod:`~experiments.studies.sweep.driver` appends to ``DIR/results.jsonl``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import os
import socket
import time
import traceback
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any

import numpy as np

from experiments.studies.sweep.spec import Point, point_scene
from ivrom.scene import Scene

if TYPE_CHECKING:
    from reference.context import ReferenceContext

__all__ = ["mean_luminance", "pixel_statistics", "run_point"]

_LOG_LINES = 20
# BT.709 luminance weights: the energies recorded per row are mean luminances over the mask.
_LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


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
