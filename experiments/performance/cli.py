"""``ivrom bench``: its registration on the ``ivrom`` parser and its run."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ivrom.atomic import check_writable, make_output_folder

__all__ = ["REGISTER", "add_bench_command"]


def add_bench_command(sub) -> None:
    """Register ``bench``."""
    from reference.cli import _add_cache_dir

    p = sub.add_parser(
        "bench", help="timings: the paper workload, time against error, skipping, scaling"
    )
    p.add_argument("--quick", action="store_true", help="a small version (under 3 minutes)")
    p.add_argument("--out", help="output folder (default results/bench-full or bench-quick)")
    _add_cache_dir(p)
    p.add_argument(
        "--sections",
        type=_bench_sections,
        help="comma-separated sections to run (default: all): "
        "paper, tve, skipping, scaling, speed, peers, candidates; plots need the first four",
    )
    p.add_argument("--json", action="store_true", help="print bench.json on stdout")
    p.set_defaults(func=_cmd_bench)


def _bench_sections(text: str) -> tuple[str, ...]:
    """``--sections``: known section names, in the bench's order."""
    from experiments.performance.bench import SECTIONS

    names = {n.strip() for n in text.split(",") if n.strip()}
    unknown = sorted(names - set(SECTIONS))
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown bench section(s) {', '.join(unknown) or '(none given)'} "
            f"(choose from {', '.join(SECTIONS)})"
        )
    return tuple(n for n in SECTIONS if n in names)


def _cmd_bench(args: argparse.Namespace) -> int:
    from experiments.performance.bench import PRESETS, SECTIONS, run_bench, summary_lines
    from reference.context import ReferenceContext

    cfg = PRESETS["quick" if args.quick else "full"]
    out = Path(args.out or f"results/bench-{cfg.name}")
    make_output_folder(out)
    check_writable(out / "bench.json")
    context = ReferenceContext.from_args(args)
    data = run_bench(cfg, out, context=context, sections=args.sections or SECTIONS)
    if args.json:
        print(json.dumps(data, indent=2))
    else:
        print("\n".join(summary_lines(data)))
        figures = (
            "and its figures"
            if data.get("plots")
            else "(the figures need the sections paper, tve, skipping and scaling)"
        )
        print(f"wrote {out}/bench.json {figures}", file=sys.stderr)
    return 0


#: Each command of the group and the function that registers it.
REGISTER = {
    "bench": add_bench_command,
}
