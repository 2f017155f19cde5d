"""``ivrom regress`` and ``ivrom stress``: their registration on the ``ivrom`` parser and their
runs."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ivrom.arguments import positive_int
from ivrom.atomic import check_writable

__all__ = ["REGISTER", "add_regress_command", "add_stress_command"]


def add_regress_command(sub) -> None:
    """Register ``regress``."""
    from reference.cli import _add_cache_dir

    p = sub.add_parser(
        "regress",
        help="re-run the stored metric baselines; exit 1 if a metric moved beyond its noise",
        description="Re-run every case of a suite of stored metric baselines "
        "(experiments/baselines/SUITE) and check each metric within the reference's measured "
        "noise. Prints the metrics out of tolerance and a one-line summary (--verbose: every "
        "metric); exit status 1 if one moved (docs/regression.md).",
    )
    p.add_argument("--suite", default="default", help="suite folder name (default: default)")
    p.add_argument(
        "--baselines", type=Path, help="folder holding the suites (default: experiments/baselines)"
    )
    p.add_argument("--case", action="append", default=[], help="only this case (repeatable)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a key of every case's scene, to see what a change does (not with --update)",
    )
    p.add_argument("--update", action="store_true", help="rewrite the baselines, print changes")
    p.add_argument("--variant", help="Mitsuba variant (default: the baseline's where it works)")
    p.add_argument("--threads", type=positive_int, help="DrJit threads")
    p.add_argument(
        "--no-cache", action="store_true", help="render every reference anew, store nothing"
    )
    _add_cache_dir(p)
    p.add_argument(
        "--verbose",
        action="store_true",
        help="every metric, changed image and note, not only failures",
    )
    p.add_argument("--junit", metavar="FILE", help="also write the checks as JUnit XML (for CI)")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.set_defaults(func=_cmd_regress)


def _cmd_regress(args: argparse.Namespace) -> int:
    from experiments.checks.regress import (
        default_baselines_dir,
        format_report,
        junit_xml,
        run_regress,
    )
    from ivrom.atomic import write_text_atomic
    from reference.context import ReferenceContext

    root = args.baselines if args.baselines is not None else default_baselines_dir()
    junit = check_writable(args.junit) if args.junit else None
    report = run_regress(
        root / args.suite,
        update=args.update,
        cases=args.case,
        overrides=args.overrides,
        context=ReferenceContext.from_args(args),
    )
    if junit is not None:
        write_text_atomic(junit, junit_xml(report))
    if args.json:
        print(json.dumps(report.to_json(), indent=2))
    else:
        print("\n".join(format_report(report, verbose=args.verbose)))
    return 1 if report.failed else 0


def add_stress_command(sub) -> None:
    """Register ``stress`` on the ``ivrom`` parser."""
    p = sub.add_parser(
        "stress",
        help="adversarial cases through every model; exit 1 if any invariant breaks",
    )
    p.add_argument("--quick", action="store_true", help="the quick catalogue (under a minute)")
    p.add_argument("--out", help="output folder (default results/stress-full or stress-quick)")
    p.add_argument("--verbose", action="store_true", help="every case, not only the failing ones")
    p.add_argument("--json", action="store_true", help="print stress.json on stdout")
    p.set_defaults(func=_cmd_stress)


def _cmd_stress(args) -> int:
    from experiments.checks.stress import format_table, run_stress
    from ivrom.atomic import check_writable, make_output_folder, write_text_atomic

    out = Path(args.out or f"results/stress-{'quick' if args.quick else 'full'}")
    make_output_folder(out)
    target = check_writable(out / "stress.json")
    data = run_stress(quick=args.quick)
    write_text_atomic(target, json.dumps(data, indent=2) + "\n")
    if args.json:
        print(json.dumps(data, indent=2))
    else:
        print("\n".join(format_table(data, verbose=args.verbose)))
        print(f"wrote {target}", file=sys.stderr)
    return 0 if data["passed"] else 1


#: Each command of the group and the function that registers it.
REGISTER = {
    "regress": add_regress_command,
    "stress": add_stress_command,
}
