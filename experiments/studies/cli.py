"""``ivrom calibrate``, ``sweep``, ``plot``, ``heldout`` and ``study``: their registration on the
``ivrom`` parser and their runs."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ivrom.arguments import add_scene_arguments, input_paths, positive_int, scene_from_args
from ivrom.errors import InputError

__all__ = [
    "REGISTER",
    "add_calibrate_command",
    "add_heldout_command",
    "add_study_command",
    "add_sweep_commands",
]


def add_calibrate_command(sub) -> None:
    """Register ``calibrate`` (its work lives in :mod:`experiments.studies.calibrate`)."""
    from reference.cli import add_reference_flags

    p = sub.add_parser(
        "calibrate",
        help="fit IVROM's parameters to Mitsuba's multiple scattering; score held-out views",
        description=(
            "Fit ivrom.w_direct, ivrom.w_indirect, transfer.sigma_i_ratio, "
            "ivrom.specular_exponent and ivrom.indirect_post to the reference's multiple "
            "scattering on training views (bounded Powell), report the held-out views' error "
            "before and after next to the noise floor and the Blinn-Phong baseline, and write "
            "the calibrated scene as TOML. VIEWS: comma-separated BETA (degrees, at the "
            "scene's alpha) or ALPHA/BETA items, optionally prefixed 'beta:', e.g. "
            "beta:0,90,180 or -90/0,-60/90 (a list that starts with a minus needs the = form, "
            "--test-views=-90/45)."
        ),
    )
    add_scene_arguments(p)
    p.add_argument("--train-views", metavar="VIEWS", help="training views (default beta:0,90,180)")
    p.add_argument("--test-views", metavar="VIEWS", help="held-out views (default beta:45,135,270)")
    p.add_argument(
        "--objective",
        choices=("relmse", "flip"),
        default="relmse",
        help="mean relMSE or HDR-FLIP over the training views (default relmse)",
    )
    p.add_argument("--out", help="calibrated scene TOML (default SCENE-calibrated.toml)")
    p.add_argument(
        "--max-evals",
        type=positive_int,
        default=200,
        help="evaluation cap of each Powell run (default 200)",
    )
    add_reference_flags(p, no_cache="render the references anew")
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    p.set_defaults(func=_cmd_calibrate)


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from experiments.studies.calibrate import (
        CalibrationSettings,
        calibrate,
        default_views,
        parse_views,
        summary_lines,
    )
    from ivrom.atomic import check_outputs, write_text_atomic
    from reference.cli import reference_settings
    from reference.context import ReferenceContext

    scene = scene_from_args(args)
    train, test = default_views(scene)
    alpha = scene.camera.alpha_deg
    if args.train_views is not None:
        train = parse_views(args.train_views, alpha, where="--train-views")
    if args.test_views is not None:
        test = parse_views(args.test_views, alpha, where="--test-views")
    out = Path(args.out or f"{scene.name}-calibrated.toml")
    check_outputs([out], input_paths(args, scene))
    settings = CalibrationSettings(
        train_views=train,
        test_views=test,
        objective=args.objective,
        reference=reference_settings(args, scene),
        max_evals=args.max_evals,
    )
    result = calibrate(scene, settings, context=ReferenceContext.from_args(args))
    write_text_atomic(out, result.to_toml(out.parent))
    data = {**result.to_json(), "output": str(out)}
    if args.json:
        print(json.dumps(data, indent=2))
    else:
        print("\n".join(summary_lines(result)))
        print(f"wrote {out}", file=sys.stderr)
    return 0


def add_sweep_commands(sub) -> None:
    """Register ``sweep`` and ``plot`` on the ``ivrom`` parser's subparsers."""
    import argparse

    from experiments.studies.sweep.driver import default_workers
    from reference.cli import _add_cache_dir
    from reference.variant import VARIANTS

    def positive(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = 0
        if value < 1:
            raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
        return value

    p = sub.add_parser(
        "sweep",
        help="a grid of comparisons from a sweep file, on Dask (embedded or a cluster)",
        description=(
            "Run every point of a sweep file (a base scene and axes of dotted scene keys) as one "
            "comparison, on an embedded Dask LocalCluster or an existing cluster. Each finished "
            "point is appended to DIR/results.jsonl; a rerun skips finished points. Exit status "
            "1 if a point failed."
        ),
    )
    p.add_argument("sweep", help="sweep TOML file")
    p.add_argument("--scheduler", metavar="ADDR", help="tcp://HOST:PORT of a running scheduler")
    p.add_argument(
        "--workers",
        type=positive,
        help=f"workers of the embedded cluster (default {default_workers()} here)",
    )
    p.add_argument(
        "--threads", type=positive, help="DrJit/IVROM threads per point (default: cores shared)"
    )
    p.add_argument("--dashboard", action="store_true", help="serve the embedded dashboard")
    p.add_argument("--out", type=Path, help="output folder (default results/SWEEP[-quick])")
    p.add_argument(
        "--quick", action="store_true", help="first and last value of each axis, [quick].set"
    )
    p.add_argument("--retry-failed", action="store_true", help="run failed points again")
    p.add_argument(
        "--fresh", action="store_true", help="start over: delete DIR/results.jsonl first"
    )
    p.add_argument("--plot", action="store_true", help="then write tracking.png and .json")
    p.add_argument("--variant", choices=VARIANTS, help="Mitsuba variant (default: probe)")
    _add_cache_dir(p)
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bar on stderr (default: if a terminal)",
    )
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.set_defaults(func=_cmd_sweep)

    p = sub.add_parser(
        "plot", help="the tracking study of a sweep folder: tracking.png and tracking.json"
    )
    p.add_argument("dir", type=Path, help="a sweep's output folder")
    p.add_argument("--json", action="store_true", help="print tracking.json on stdout")
    p.set_defaults(func=_cmd_plot)


def _cmd_sweep(args) -> int:
    from experiments.studies.sweep.driver import run_sweep
    from experiments.studies.sweep.results import RESULTS_FILE, SPEC_FILE
    from experiments.studies.sweep.spec import load_sweep
    from ivrom.atomic import check_outputs, make_output_folder
    from reference.context import ReferenceContext

    if args.scheduler is not None and (args.workers is not None or args.dashboard):
        raise InputError("--workers and --dashboard apply to the embedded cluster, not --scheduler")
    spec = load_sweep(args.sweep)
    if args.quick:
        spec = spec.quick_version()
    out = args.out or Path("results") / (spec.name + ("-quick" if spec.quick else ""))
    make_output_folder(out)
    check_outputs([out / RESULTS_FILE, out / SPEC_FILE], [args.sweep])
    summary = run_sweep(
        spec,
        out,
        scheduler=args.scheduler,
        workers=args.workers,
        dashboard=args.dashboard,
        context=ReferenceContext.from_args(args),
        retry_failed=args.retry_failed,
        fresh=args.fresh,
    )
    data = summary.to_json()
    lines = [
        f"sweep {spec.name}: {summary.total} points, {summary.skipped} already done, "
        f"{summary.ran} run now ({summary.ok} ok, {summary.failed} failed) in "
        f"{summary.seconds:.1f} s on {summary.workers or 'no'} workers"
    ]
    lines += [f"  failed: {params}: {error}" for params, error in summary.failed_points]
    if args.plot:
        from experiments.studies.tracking import plot_tracking, summary_lines

        png, _, result = plot_tracking(out)
        data["tracking"] = result
        lines += [*summary_lines(result), f"wrote {png}"]
    if args.json:
        print(json.dumps(data, indent=2))
    else:
        print("\n".join(lines))
    print(f"results in {out / RESULTS_FILE}", file=sys.stderr)
    return 1 if summary.failed else 0


def _cmd_plot(args) -> int:
    from experiments.studies.tracking import plot_tracking, summary_lines

    png, js, result = plot_tracking(args.dir)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print("\n".join(summary_lines(result)))
        print(f"wrote {png} and {js}", file=sys.stderr)
    return 0


def add_heldout_command(sub) -> None:
    """Register ``heldout`` on the ``ivrom`` parser."""
    from experiments.studies.heldout import MODEL_PARAMETERS

    p = sub.add_parser(
        "heldout",
        help="fit each indirect model on half of a tracking sweep's conditions, score the rest",
    )
    p.add_argument("sweep", help="a finished sweep folder (e.g. results/tracking)")
    p.add_argument("--models", default=",".join(MODEL_PARAMETERS), help="comma-separated models")
    p.add_argument("--max-evals", type=int, default=60, help="evaluation cap per model (60)")
    p.add_argument("--out", help="write the result as JSON here (atomically)")
    p.add_argument("--cache-dir", help="the reference cache the sweep used")
    p.add_argument(
        "--engine",
        choices=("numpy", "fused"),
        help="render with this engine (default: the sweep's; the same images to float32 "
        "rounding, and numpy needs no kernels compiled)",
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    p.set_defaults(func=_cmd_heldout)


def _cmd_heldout(args) -> int:
    from experiments.studies.heldout import heldout, summary_lines
    from ivrom.atomic import check_writable, write_text_atomic
    from reference.context import ReferenceContext

    if args.max_evals < 1:
        raise InputError("--max-evals must be at least 1")
    target = check_writable(args.out) if args.out else None
    models = tuple(m.strip() for m in args.models.split(",") if m.strip())
    context = ReferenceContext.from_args(args)
    data = heldout(
        args.sweep, models, max_evals=args.max_evals, context=context, engine=args.engine
    )
    if target is not None:
        write_text_atomic(target, json.dumps(data, indent=1) + "\n")
    if args.json:
        print(json.dumps(data, indent=2))
    else:
        print("\n".join(summary_lines(data)))
        if target is not None:
            print(f"wrote {target}", file=sys.stderr)
    return 0


def add_study_command(sub) -> None:
    """Register ``study`` on the ``ivrom`` parser's subparsers."""
    import argparse

    from experiments.studies.study import family_files
    from reference.cli import _add_cache_dir
    from reference.variant import VARIANTS

    p = sub.add_parser(
        "study",
        help="every indirect model against multiple - single on the study suite's families",
        description=(
            "Run every family of experiments/sweeps/study/ as a sweep (resuming finished points) "
            "and score each indirect model of ivrom.render.INDIRECT_MODELS against Mitsuba's "
            "multiple - single estimator (and ivrom against multiple): per family, overall and "
            "leave-one-family-out held out. Writes study.json and study-MODEL.png into --out "
            "(docs/tracking.md#the-study-suite)."
        ),
    )
    p.add_argument("--out", type=Path, help="output folder (default results/study[-quick])")
    p.add_argument("--quick", action="store_true", help="first and last value per axis, 32 spp")
    p.add_argument("--families", help=f"comma-separated (default all: {', '.join(family_files())})")
    p.add_argument("--fresh", action="store_true", help="start over: delete the families' results")
    p.add_argument("--workers", type=int, help="workers of the embedded Dask cluster")
    p.add_argument("--threads", type=int, help="DrJit/IVROM threads per point")
    p.add_argument("--variant", choices=VARIANTS, help="Mitsuba variant (default: probe)")
    _add_cache_dir(p)
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bars on stderr (default: if a terminal)",
    )
    p.add_argument("--json", action="store_true", help="print study.json on stdout")
    p.set_defaults(func=_cmd_study)


def _cmd_study(args) -> int:
    from experiments.studies.study import (
        STUDY_FILE,
        run_study,
        scored_models,
        select_families,
        summary_lines,
    )
    from reference.context import ReferenceContext

    for flag in ("workers", "threads"):
        value = getattr(args, flag)
        if value is not None and value < 1:
            raise InputError(f"--{flag}: expected a positive integer, got {value}")
    from ivrom.atomic import check_output_folder, check_outputs

    select_families(args.families)
    out = check_output_folder(
        args.out or Path("results") / ("study-quick" if args.quick else "study")
    )
    if out.is_dir():
        # Before the first point: a study.json or figure that is a link, a FIFO or a folder.
        figures = [out / f"study-{m}.{ext}" for m in scored_models() for ext in ("png", "svg")]
        check_outputs([out / STUDY_FILE, *figures])
    result = run_study(
        out,
        families=args.families,
        quick=args.quick,
        fresh=args.fresh,
        workers=args.workers,
        context=ReferenceContext.from_args(args),
    )
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print("\n".join(summary_lines(result)))
    print(f"wrote {out / STUDY_FILE} and study-MODEL.png in {out}", file=sys.stderr)
    return 1 if result["run"]["failed"] else 0


#: Each command of the group and the function that registers it (``plot`` with ``sweep``).
REGISTER = {
    "calibrate": add_calibrate_command,
    "sweep": add_sweep_commands,
    "plot": add_sweep_commands,
    "heldout": add_heldout_command,
    "study": add_study_command,
}
