"""The reference context: the cache, variant, threads and progress travel as one object, from
each command line to :func:`reference.reference_cached`, with one set of defaults."""

from __future__ import annotations

import inspect
from pathlib import Path

import pytest

from experiments.checks.regress import measure_case, run_regress
from experiments.comparison.compare import compare
from experiments.performance.bench import run_bench
from experiments.studies.calibrate import calibrate, score_views
from experiments.studies.heldout import heldout
from experiments.studies.sweep.driver import run_sweep
from experiments.studies.sweep.worker import run_point
from ivrom.cli import _parser
from reference import ReferenceContext, reference_cached

CONTEXT_FIELDS = {"cache_dir", "use_cache", "variant", "threads", "progress"}


@pytest.mark.parametrize(
    "function",
    [
        reference_cached,
        compare,
        calibrate,
        score_views,
        heldout,
        measure_case,
        run_regress,
        run_point,
        run_sweep,
        run_bench,
    ],
)
def test_the_context_travels_whole(function):
    params = inspect.signature(function).parameters
    assert not set(params) & CONTEXT_FIELDS, function.__name__
    assert "context" in params
    # Those that may be called without one take its defaults, not their own.
    assert params["context"].default in (None, inspect.Parameter.empty)


def _context(argv: list[str]) -> ReferenceContext:
    args = _parser(argv).parse_args(argv)
    return ReferenceContext.from_args(args)


def test_the_defaults_are_the_contexts():
    assert _context(["compare", "phantom"]) == ReferenceContext()
    assert _context(["reference", "phantom"]) == ReferenceContext()
    assert _context(["heldout", "results/tracking"]) == ReferenceContext()


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (
            ["compare", "slab", "--no-cache", "--variant", "scalar_rgb", "--threads", "3"],
            ReferenceContext(use_cache=False, variant="scalar_rgb", threads=3),
        ),
        (
            ["reference", "slab", "--no-cache", "--cache-dir", "/tmp/c", "--no-progress"],
            ReferenceContext(cache_dir=Path("/tmp/c"), use_cache=False, progress=False),
        ),
        (
            ["regress", "--threads", "2", "--cache-dir", "c"],
            ReferenceContext(cache_dir=Path("c"), threads=2),
        ),
        (
            ["sweep", "s.toml", "--variant", "llvm_ad_rgb", "--progress"],
            ReferenceContext(variant="llvm_ad_rgb", progress=True),
        ),
        (["bench", "--cache-dir", "b"], ReferenceContext(cache_dir=Path("b"))),
        (["calibrate", "slab", "--no-cache"], ReferenceContext(use_cache=False)),
    ],
)
def test_each_command_line_gives_its_context(argv, expected):
    assert _context(argv) == expected


def test_replace_keeps_the_other_fields():
    base = ReferenceContext(cache_dir=Path("x"), variant="scalar_rgb", threads=2)
    quiet = base.replace(progress=False)
    assert quiet == ReferenceContext(Path("x"), True, "scalar_rgb", 2, False)
    assert base.progress is None
