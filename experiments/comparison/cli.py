"""``ivrom compare`` and ``ivrom metrics``: their registration on the ``ivrom`` parser and
their runs."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ivrom.arguments import add_scene_arguments, input_paths, positive_int, scene_from_args
from ivrom.budget import parse_size
from ivrom.errors import InputError

__all__ = ["REGISTER", "add_compare_command", "add_metrics_command"]


def add_compare_command(sub) -> None:
    """Register ``compare``."""
    from reference.cli import add_reference_flags

    p = sub.add_parser(
        "compare",
        help="the main job: IVROM's decomposed rows against the Mitsuba reference, with a report",
        description=_compare_description(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scene_arguments(p, optional=True)
    p.add_argument("--out", help="output folder (default results/SCENE-HASH)")
    p.add_argument("--rows", help="comma-separated rows (default: all)")
    p.add_argument(
        "--refine",
        type=positive_int,
        metavar="M",
        help="render IVROM at refinement level M (ivrom.refine; cost about M^3; default: the "
        "scene's)",
    )
    add_reference_flags(p, no_cache="render the reference anew")
    p.add_argument("--json", action="store_true", help="print metrics.json on stdout")
    p.set_defaults(func=_cmd_compare)


def _cmd_compare(args: argparse.Namespace) -> int:
    from experiments.comparison.compare import compare, select_rows
    from experiments.comparison.metrics_schema import validate_metrics_json
    from experiments.comparison.report import find_convergence, write_report
    from ivrom.atomic import atomic_folder, check_output_folder, check_outputs, write_text_atomic
    from reference.cli import reference_settings
    from reference.context import ReferenceContext

    scene = scene_from_args(args)
    if args.refine is not None:
        scene = scene.with_overrides([f"ivrom.refine={args.refine}"])
    rows = [r.strip() for r in args.rows.split(",")] if args.rows else None
    select_rows(rows)
    settings = reference_settings(args, scene)
    inputs = input_paths(args, scene)
    out = check_output_folder(args.out or f"results/{scene.name}-{scene.content_hash()}", inputs)
    if out.is_dir():
        check_outputs([out / name for name in _COMPARE_FILES], inputs)
    comparison = compare(
        scene, rows=rows, settings=settings, context=ReferenceContext.from_args(args)
    )
    convergence = find_convergence(comparison, [out.parent, Path("results")])
    data = comparison.to_json()
    validate_metrics_json(data)
    text = json.dumps(data, indent=2)
    # All or nothing: the files are written into a copy of the folder that replaces it at the
    # end, so an error or a signal leaves an existing folder as it was.
    with atomic_folder(out, inputs) as work:
        write_report(comparison, work, convergence=convergence)
        write_text_atomic(work / "metrics.json", text + "\n")
    if args.json:
        print(text)
    else:
        _print_table(comparison)
        print(f"wrote metrics.json, the EXRs and the figures into {out}", file=sys.stderr)
    # Absolute, so that it opens from wherever the line is pasted.
    page = (out / "report.html").resolve().as_uri()
    print(f"report: {page}  (open it in a browser)", file=sys.stderr)
    return 0


#: The files of ``ivrom compare`` with fixed names (besides ``ivrom_ROW.exr`` and the panels).
_COMPARE_FILES = ("metrics.json", "reference.exr", "report.html", "report.md", "panels.png")


def _compare_description() -> str:
    from experiments.comparison.compare import EXTRA_ROWS, ROWS

    lines = [
        "Render each row's IVROM model and score it against the Mitsuba estimator it approximates,",
        "over the pixels that see the medium, each metric beside its noise floor; write "
        "metrics.json,",
        "report.html, report.md, the figures (PNG, SVG) and the EXRs into --out "
        "(docs/comparison.md).",
        "",
        "rows (--rows):",
    ]
    for r in (*ROWS, *EXTRA_ROWS):
        model = r.ivrom_model + (f" ({', '.join(r.overrides)})" if r.overrides else "")
        estimator = r.reference_estimator.replace("multiple_only", "multiple - single")
        extra = "  (only with --rows)" if r in EXTRA_ROWS else ""
        lines.append(f"  {r.name:12s} IVROM {model:30s} against Mitsuba's {estimator}{extra}")
    return "\n".join(lines)


def _print_table(comparison) -> None:
    cols = ("relmse", "relmse_floor", "flip_hdr", "ssim", "delta_e2000_mean", "energy_ratio")
    print(f"{'row':12s} " + " ".join(f"{c:>16s}" for c in cols))
    for r in comparison.rows:
        vals = []
        for c in cols:
            v = r.metrics.get(c)
            vals.append(f"{'–' if v is None else f'{v:.4g}':>16s}")
        print(f"{r.name:12s} " + " ".join(vals))


def _mask_channel(channels: dict, path: Path, shape: tuple[int, ...]) -> Any:
    """The file's mask channel (``mask.Y``) as a boolean (H, W) array, or None without one."""
    import numpy as np

    from experiments.comparison.metrics import MASK_CHANNEL

    if MASK_CHANNEL not in channels:
        return None
    mask = np.asarray(channels[MASK_CHANNEL])
    if mask.shape != shape[:2]:
        raise InputError(f"EXR file {path}: its mask is {mask.shape}, the images {shape[:2]}")
    if not np.isfinite(mask).all():
        raise InputError(f"EXR file {path}: its mask channel has NaN/Inf values")
    return mask != 0


def _metrics_mask(args, ref_ch, test_ch, reference, test) -> tuple[Any, str]:
    """The pixels ``ivrom metrics`` scores and a phrase saying where they came from."""
    import numpy as np

    from experiments.comparison.metrics import MASK_CHANNEL, medium_mask
    from ivrom.exr import read_exr

    if args.mask == "none":
        return None, "none: every pixel"
    if args.mask != "auto":
        channels, _ = read_exr(args.mask)
        if MASK_CHANNEL not in channels and len(channels) != 1:
            raise InputError(
                f"EXR file {args.mask}: no {MASK_CHANNEL!r} channel (and more than one channel)"
            )
        one = (
            channels if MASK_CHANNEL in channels else {MASK_CHANNEL: next(iter(channels.values()))}
        )
        return _mask_channel(one, Path(args.mask), reference.shape), f"from {args.mask}"
    in_ref = _mask_channel(ref_ch, Path(args.reference), reference.shape)
    in_test = _mask_channel(test_ch, Path(args.test), reference.shape)
    if in_ref is not None and in_test is not None and (in_ref != in_test).any():
        raise InputError(
            f"{args.reference} and {args.test} carry different mask channels; pass --mask FILE "
            "or --mask none"
        )
    if in_ref is not None or in_test is not None:
        return (
            in_ref if in_ref is not None else in_test
        ), "auto: the files' mask channel, compare's"
    # compare's mask is IVROM's absorption image or the reference's multiple scattering being
    # non-zero; without a mask channel the test image stands in for the absorption image.
    rgb = np.stack([ref_ch[c] for c in "RGB"], axis=-1) if "R" in ref_ch else reference
    return medium_mask(rgb, test), "auto: where the reference's R,G,B or the test is non-zero"


def _metrics_budget(args: argparse.Namespace) -> None:
    """Refuse before reading a pixel where the files' headers declare more than the metrics fit
    in memory (each file read, then :data:`ivrom.budget.BYTES_PER_PIXEL_METRICS` a pixel)."""
    from ivrom.budget import BYTES_PER_PIXEL_METRICS, Estimate, check, set_memory_limit
    from ivrom.exr import BYTES_PER_VALUE_READ, exr_size

    set_memory_limit(args.max_memory)
    files = [args.reference, args.test] + ([args.mask] if args.mask not in ("auto", "none") else [])
    sizes = [exr_size(f) for f in files]
    pixels = max(h * w for h, w, _ in sizes)
    read = sum(h * w * c for h, w, c in sizes) * BYTES_PER_VALUE_READ
    check(
        Estimate(
            what=f"metrics of {args.reference} and {args.test}",
            bytes=read + BYTES_PER_PIXEL_METRICS * pixels,
            detail=f"{pixels} pixels",
        )
    )


def _cmd_metrics(args: argparse.Namespace) -> int:
    from experiments.comparison.metric_registry import metric
    from experiments.comparison.metrics import compute_floors, compute_metrics
    from ivrom.exr import read_exr, read_rgb

    _metrics_budget(args)
    ref_ch, _ = read_exr(args.reference)
    test_ch, _ = read_exr(args.test)
    prefix = "" if args.estimator == "rgb" else f"{args.estimator}."
    stderr_prefix = "multiple_stderr." if args.estimator == "rgb" else f"{args.estimator}_stderr."
    reference = read_rgb(ref_ch, prefix, where=f"EXR file {args.reference}")
    test = read_rgb(test_ch, args.test_prefix, where=f"EXR file {args.test}")
    if reference.shape != test.shape:
        raise InputError(
            f"images differ in shape: {args.reference} is {reference.shape[1]}×"
            f"{reference.shape[0]}, {args.test} is {test.shape[1]}×{test.shape[0]}"
        )
    stderr = None
    if all(f"{stderr_prefix}{c}" in ref_ch for c in "RGB"):
        stderr = read_rgb(ref_ch, stderr_prefix)
    mask, mask_source = _metrics_mask(args, ref_ch, test_ch, reference, test)
    values = compute_metrics(reference, test, reference_stderr=stderr, mask=mask)
    floors = {}
    if stderr is not None:
        floors = compute_floors(reference, reference_stderr=stderr, mask=mask)
    pixels = reference.shape[0] * reference.shape[1] if mask is None else int(mask.sum())
    result = {
        "reference": str(args.reference),
        "test": str(args.test),
        "mask": mask_source,
        "mask_pixels": pixels,
        "metrics": values,
        "floors": floors or None,
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for key, value in values.items():
            floor = floors.get(f"{key}_floor")
            shown = "unknown (no stderr channels)" if value is None else f"{value:.6g}"
            # A higher-is-better metric's floor is a ceiling: the best a perfect image reaches.
            extra = f"   {metric(key).floor_word} {floor:.4g}" if floor is not None else ""
            print(f"{key:20s} {shown}{extra}")
        print(f"{'mask':20s} {pixels} pixels ({mask_source})")
        if stderr is None:
            print("noise floors: unknown (the reference has no stderr channels)", file=sys.stderr)
    return 0


def add_metrics_command(sub) -> None:
    """Register ``metrics``."""
    p = sub.add_parser(
        "metrics",
        help="every metric between two EXR files (reference first)",
        description="Every metric of ivrom compare (relMSE, SMAPE, SSIM, HDR- and LDR-FLIP, "
        "CIEDE2000, energy) between a reference EXR and a test EXR, with noise floors where the "
        "reference has *_stderr channels (docs/comparison.md).",
    )
    p.add_argument("reference", help="reference EXR (with *_stderr channels for noise floors)")
    p.add_argument("test", help="test EXR")
    p.add_argument(
        "--estimator",
        choices=("rgb", "single", "multiple", "multiple_only"),
        default="rgb",
        help="reference channels: R,G,B (default) or an estimator's",
    )
    p.add_argument("--test-prefix", default="", help="test channel prefix, e.g. direct.")
    p.add_argument(
        "--mask",
        default="auto",
        metavar="auto|none|FILE",
        help="pixels scored: auto (default) compare's medium mask, from the files' mask.Y "
        "channel (compare writes it) or else where the reference's R,G,B or the test is "
        "non-zero; none: every pixel; FILE: an EXR's mask.Y (or only) channel, non-zero = scored",
    )
    p.add_argument(
        "--max-memory",
        type=parse_size,
        metavar="SIZE",
        help="refuse files whose metrics need more than SIZE (default: the available memory)",
    )
    p.add_argument("--json", action="store_true", help="print JSON on stdout")
    p.set_defaults(func=_cmd_metrics)


#: Each command of the group and the function that registers it.
REGISTER = {
    "compare": add_compare_command,
    "metrics": add_metrics_command,
}
