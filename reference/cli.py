"""``ivrom reference`` and ``ivrom cache``: the reference's command line.

:func:`add_reference_commands` registers both on the main parser's subparsers; each handler is
``fn(args) -> int`` (``args.func``) and raises :class:`~ivrom.errors.InputError` for bad input,
which the main CLI prints as one line before exiting with status 2.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from ivrom.atomic import atomic_path
from ivrom.cli import add_scene_arguments, scene_from_args
from ivrom.errors import InputError
from ivrom.scene import Scene
from reference.cache import ReferenceCache, reference_cached
from reference.estimators import MIN_PASSES, write_reference_exr
from reference.variant import VARIANTS

__all__ = [
    "add_reference_commands",
    "resolve_reference_flags",
    "run_cache_clear",
    "run_cache_list",
    "run_reference",
]


def _bricks(text: str) -> str | int:
    if text in ("auto", "off"):
        return text
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected auto, off or a brick size, got {text!r}"
        ) from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"brick size must be positive, got {value}")
    return value


def resolve_reference_flags(args: argparse.Namespace, scene: Scene) -> dict[str, int]:
    """``spp``, ``passes``, ``seed`` and ``max_depth``: each flag as given, else the scene's
    ``[reference]`` value.

    The flags' argparse default is ``None`` so that "not given" can be told from "given as the
    default"; an ``args`` without one of the attributes (a command that has no such flag) takes
    the scene's value too.
    """
    out = {}
    for name in ("spp", "passes", "seed", "max_depth"):
        value = getattr(args, name, None)
        out[name] = getattr(scene.reference, name) if value is None else value
    return out


def _add_cache_dir(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        help="reference cache folder (default: $IVROM_CACHE or ~/.cache/ivrom)",
    )


def add_reference_commands(subparsers: Any) -> None:
    """Register ``reference`` and ``cache`` (``cache list``, ``cache clear``) on ``subparsers``
    (from ``ArgumentParser.add_subparsers``); each sets ``func`` to its handler."""
    p = subparsers.add_parser(
        "reference",
        help="render the Mitsuba 3 reference (single and multiple scattering) as an EXR",
        description=(
            "Render single scattering (volpath, max_depth 2), multiple scattering (max_depth -1, "
            "Russian roulette) and their difference with Mitsuba 3, each as a per-pixel mean and "
            "standard error over passes with distinct seeds, into one float32 EXR."
        ),
    )
    add_scene_arguments(p)
    p.add_argument(
        "--spp", type=int, default=None, help="samples per pixel in total (default: reference.spp)"
    )
    p.add_argument(
        "--passes",
        type=int,
        default=None,
        help=f"passes with distinct seeds, at least {MIN_PASSES} (default: reference.passes)",
    )
    p.add_argument("--seed", type=int, default=None, help="base seed (default: reference.seed)")
    p.add_argument(
        "-o", "--output", type=Path, default=None, help="EXR path (default SCENE-reference.exr)"
    )
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.add_argument(
        "--variant", choices=VARIANTS, default=None, help="Mitsuba variant (default: probe)"
    )
    p.add_argument(
        "--threads", type=int, default=None, help="DrJit worker threads (default: all cores)"
    )
    p.add_argument(
        "--max-depth",
        type=int,
        default=None,
        help="path depth of the multiple estimator: -1 unbounded or a cap >= 2 "
        "(default: reference.max_depth)",
    )
    p.add_argument(
        "--rr-depth",
        type=int,
        default=None,
        help="Russian roulette from this depth (default: 5 where every albedo is <= 0.95, "
        "else none, with a depth cap)",
    )
    p.add_argument(
        "--integrator",
        choices=("volpath", "volpathmis"),
        default="volpath",
        help="(default volpath)",
    )
    p.add_argument(
        "--target-rel-stderr",
        type=float,
        default=None,
        metavar="X",
        help="add passes until sqrt(mean(stderr^2))/mean(image) < X for each estimator",
    )
    p.add_argument(
        "--max-seconds",
        type=float,
        default=None,
        help="time budget with --target-rel-stderr (default 600)",
    )
    p.add_argument(
        "--no-crop", dest="crop", action="store_false", help="do not crop the medium's box"
    )
    p.add_argument(
        "--bricks",
        type=_bricks,
        default="auto",
        help="medium bricks: auto (cost model, default), off, or a brick size in voxels",
    )
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bar on stderr (default: if a terminal)",
    )
    _add_cache_dir(p)
    p.add_argument(
        "--no-cache", dest="use_cache", action="store_false", help="render, store nothing"
    )
    p.set_defaults(func=run_reference)

    c = subparsers.add_parser("cache", help="list or clear the reference cache")
    csub = c.add_subparsers(dest="cache_command", metavar="{list,clear}")
    csub.required = True
    cl = csub.add_parser("list", help="list cached references")
    _add_cache_dir(cl)
    cl.add_argument("--json", action="store_true", help="print the entries as JSON")
    cl.set_defaults(func=run_cache_list)
    cc = csub.add_parser("clear", help="delete every cached reference")
    _add_cache_dir(cc)
    cc.set_defaults(func=run_cache_clear)


def run_reference(args: argparse.Namespace) -> int:
    """Handler of ``ivrom reference``."""
    t0 = time.perf_counter()
    scene = scene_from_args(args)
    output = args.output if args.output is not None else Path(f"{scene.name}-reference.exr")
    flags = resolve_reference_flags(args, scene)
    result, key = reference_cached(
        scene,
        cache_dir=args.cache_dir,
        use_cache=args.use_cache,
        variant=args.variant,
        threads=args.threads,
        progress=args.progress,
        spp=flags["spp"],
        passes=flags["passes"],
        seed=flags["seed"],
        max_depth=flags["max_depth"],
        rr_depth=args.rr_depth,
        integrator=args.integrator,
        crop=args.crop,
        bricks=args.bricks,
        target_rel_stderr=args.target_rel_stderr,
        max_seconds=args.max_seconds,
    )
    cached_file = ReferenceCache(args.cache_dir).path(key) if args.use_cache else None
    if cached_file is not None and cached_file.is_file():
        # The stored file, byte for byte: a cache hit and a fresh render give the same output.
        with atomic_path(output) as tmp:
            try:
                shutil.copyfile(cached_file, tmp)
            except OSError as e:
                raise InputError(f"cannot write {output}: {e.strerror or e}") from None
    else:
        write_reference_exr(output, result)
    p = result.provenance
    if args.json:
        summary = {
            "output": str(output),
            "variant": p["variant"],
            "spp": p["spp"],
            "passes": p["passes"],
            "seconds": result.seconds,
            "mean_rgb": {k: result.mean_rgb(k) for k in ("single", "multiple")},
            "cached": result.cached,
            "cache_key": key if args.use_cache else None,
            "elapsed": time.perf_counter() - t0,
        }
        print(json.dumps(summary))
    else:
        how = "cached" if result.cached else f"{result.seconds:.2f} s"
        print(f"{output}: {p['spp']} spp in {p['passes']} passes, {p['variant']}, {how}")
    return 0


def run_cache_list(args: argparse.Namespace) -> int:
    """Handler of ``ivrom cache list``."""
    cache = ReferenceCache(args.cache_dir)
    entries = [e.summary() for e in cache.entries()]
    if args.json:
        print(json.dumps({"cache_dir": str(cache.root), "entries": entries}))
        return 0
    if not entries:
        print(f"no cached references in {cache.root}")
        return 0
    for e in entries:
        print(
            f"{e['key']}  {e['scene'] or '?':<12} {e['spp'] or '?':>6} spp  "
            f"{e['variant'] or '?':<12} {e['size_bytes'] / 1024:8.1f} KiB  {e['created'] or ''}"
        )
    total = sum(e["size_bytes"] for e in entries)
    print(f"{len(entries)} entries, {total / 1024:.1f} KiB in {cache.folder}", file=sys.stderr)
    return 0


def run_cache_clear(args: argparse.Namespace) -> int:
    """Handler of ``ivrom cache clear``."""
    cache = ReferenceCache(args.cache_dir)
    n = cache.clear()
    print(f"removed {n} cached reference{'s' if n != 1 else ''} from {cache.root}")
    return 0
