"""``ivrom converge``: its registration on the ``ivrom`` parser and its run."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["REGISTER", "add_converge_command"]


def add_converge_command(sub) -> None:
    """Register ``converge`` on the ``ivrom`` parser."""
    from experiments.comparison.compare import ALL_ROW_NAMES, ROW_NAMES
    from experiments.convergence.converge import DEFAULT_LEVELS
    from ivrom.arguments import add_scene_arguments
    from reference.cli import add_reference_flags

    p = sub.add_parser(
        "converge",
        help="split each row's error into model and discretization by refining IVROM's grids",
        description=(
            "Render every comparison row with ivrom.refine = m at each level against one Mitsuba "
            "reference and extrapolate the row's images to m → ∞ (Richardson, the order fitted "
            "from the levels): the continuum image against the reference is the optical "
            "model's error, each level against the continuum its discretization. Rows: "
            + ", ".join(ROW_NAMES)
            + " (opt-in: "
            + ", ".join(n for n in ALL_ROW_NAMES if n not in ROW_NAMES)
            + "). Writes converge.json, continuum-ROW.exr and converge-ROW.png/.svg per row."
        ),
    )
    add_scene_arguments(p, optional=True)
    p.add_argument(
        "--levels",
        default=",".join(str(m) for m in DEFAULT_LEVELS),
        help="refinement levels, increasing with a constant ratio (default 1,2,4,8; cost ≈ m³)",
    )
    p.add_argument(
        "--rows",
        help=f"comma-separated rows (default: {', '.join(ROW_NAMES)}; any of "
        f"{', '.join(ALL_ROW_NAMES)})",
    )
    p.add_argument("--out", help="output folder (default results/SCENE-converge-HASH)")
    add_reference_flags(p, no_cache="render the reference anew (once), store nothing")
    p.add_argument("--json", action="store_true", help="print converge.json on stdout")
    p.set_defaults(func=_cmd_converge)


def _cmd_converge(args: argparse.Namespace) -> int:
    from experiments.comparison.compare import select_rows
    from experiments.convergence.converge import (
        converge,
        converge_schema,
        format_table,
        parse_levels,
        write_continuum_images,
        write_plots,
    )
    from ivrom.arguments import input_paths, scene_from_args
    from ivrom.atomic import check_outputs, make_output_folder, write_text_atomic
    from reference.cli import reference_settings

    # Every input is checked before the output folder exists: bad input leaves no files.
    levels = parse_levels(args.levels)
    rows = [r.strip() for r in args.rows.split(",")] if args.rows else None
    select_rows(rows)
    scene = scene_from_args(args)
    for m in levels:
        scene.with_overrides([f"ivrom.refine={m}"])
    settings = reference_settings(args, scene)
    out = Path(args.out or f"results/{scene.name}-converge-{scene.content_hash()}")
    make_output_folder(out)
    check_outputs([out / "converge.json"], input_paths(args, scene))
    result = converge(
        scene,
        levels=levels,
        rows=rows,
        settings=settings,
        cache_dir=args.cache_dir,
        use_cache=not args.no_cache,
        variant=args.variant,
        threads=args.threads,
    )
    write_continuum_images(result, out)
    write_plots(result, out)
    data = result.to_json()
    import jsonschema

    jsonschema.validate(data, converge_schema())
    text = json.dumps(data, indent=2)
    write_text_atomic(out / "converge.json", text + "\n")
    if args.json:
        print(text)
    else:
        print("\n".join(format_table(result)))
        print(
            f"wrote {out}/converge.json, continuum-ROW.exr and converge-ROW.png/.svg",
            file=sys.stderr,
        )
    return 0


#: Each command of the group and the function that registers it.
REGISTER = {
    "converge": add_converge_command,
}
