"""The sweep's driver: its points run as Dask tasks, on an embedded
:class:`~distributed.LocalCluster` by default or on an existing cluster, each finished point
appended to ``DIR/results.jsonl`` as one JSON line, so a sweep that is killed resumes where it
stopped.

Results are an append-only log keyed by the point's ``id``
(:func:`~experiments.studies.sweep.spec.point_id`); the last record of an id counts. A rerun
skips every id with a record, ``ok`` or ``failed``: a failure from a bad parameter fails again the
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
import importlib.util
import json
import os
import re
import sys
import time
import uuid
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from experiments.studies.sweep.results import (
    RESULTS_FILE,
    SPEC_FILE,
    ResultsLog,
    lock_sweep_folder,
    read_results,
)
from experiments.studies.sweep.spec import Point, SweepSpec, point_scene
from experiments.studies.sweep.worker import _finite, run_point
from ivrom.atomic import make_output_folder, write_text_atomic
from ivrom.errors import InputError
from ivrom.scene import Scene

if TYPE_CHECKING:
    from reference.context import ReferenceContext

__all__ = ["SweepSummary", "default_workers", "pending_points", "run_sweep"]

_ADDRESS = re.compile(r"(tcp|tls)://(\[[0-9a-fA-F:]+\]|[^\s/:\[\]]+):\d{1,5}")
_CONNECT_S = 10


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
        (:func:`experiments.studies.sweep.results.lock_sweep_folder`), or the scheduler cannot be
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
    (:func:`experiments.studies.sweep.results.read_results`)."""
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
