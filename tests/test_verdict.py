"""The report's verdict (experiments.comparison.verdict) on synthetic metric tables: which row is
best, by how much, whether beyond the noise floor, and the energy readings."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from experiments.comparison.compare import EXTRA_ROWS, ROWS
from experiments.comparison.verdict import (
    ESTIMATOR_ORDER,
    RESOLVED_FACTOR,
    SUBJECTS,
    best_of,
    energy_verdict,
    headline,
    verdicts,
)


def row(name, estimator, relmse, floor=0.001, energy=1.0, energy_stderr=0.001, **metrics):
    return {
        "name": name,
        "reference_estimator": estimator,
        "ivrom_model": name,
        "metrics": {
            "relmse": relmse,
            "relmse_floor": floor,
            "energy_ratio": energy,
            "energy_ratio_stderr": energy_stderr,
            **metrics,
        },
        "floors": {"relmse_floor": floor},
    }


def phantom_like():
    """The shape of the phantom's table (docs/comparison.md)."""
    return [
        row("shadow", "single", 0.0276, 0.0003, 0.989, 0.0004, ssim=0.917, flip_hdr=0.171),
        row("direct", "single", 0.1036, 0.0003, 0.828, 0.0004, ssim=0.659, flip_hdr=0.347),
        row("indirect", "multiple_only", 0.378, 0.0007, 0.377, 0.002, ssim=0.33, flip_hdr=0.718),
        row("ivrom", "multiple", 0.203, 0.0003, 0.601, 0.0003, ssim=0.654, flip_hdr=0.522),
        row("blinn-phong", "multiple", 0.431, 0.0003, 0.846, 0.0003, ssim=0.555, flip_hdr=0.389),
        row("absorption", "multiple", 1.188, 0.0003, 1.031, 0.0003, ssim=0.455, flip_hdr=0.376),
    ]


def test_the_phantom_table_reads_as_the_docs_read_it():
    found = {v.estimator: v for v in verdicts(phantom_like())}
    assert list(found) == list(ESTIMATOR_ORDER)
    single, only, multiple = found["single"], found["multiple_only"], found["multiple"]
    assert (single.best, single.runner_up) == ("shadow", "direct")
    assert single.margin == pytest.approx(0.1036 - 0.0276)
    assert single.margin_resolved and single.error_resolved
    assert single.times_floor == pytest.approx(0.0276 / 0.0003)
    assert (only.best, only.runner_up, only.margin, only.margin_resolved) == (
        "indirect",
        None,
        None,
        None,
    )
    assert (multiple.best, multiple.runner_up) == ("ivrom", "blinn-phong")
    # HDR-FLIP prefers the absorption row, SSIM agrees with relMSE.
    assert multiple.disagreeing == {"flip_hdr": "absorption"}
    text = " ".join(multiple.sentences())
    assert "HDR-FLIP prefers absorption" in text
    assert "IVROM is 40 % too dark: energy ratio 0.601 ± 0.0003" in text
    energy = {e.row: e for e in multiple.energy}
    assert energy["absorption"].reading == "too bright"


def test_a_margin_inside_the_floor_is_not_beyond_noise():
    inside = [row("a", "single", 0.0100, 0.002), row("b", "single", 0.0100 + 0.002, 0.002)]
    v = verdicts(inside)[0]
    assert v.best == "a" and v.margin == pytest.approx(0.002)
    assert v.margin_resolved is False
    assert "not beyond noise" in v.sentences()[0]
    assert "within noise" in headline([v])[0]
    beyond = [row("a", "single", 0.0100, 0.002), row("b", "single", 0.0300, 0.002)]
    w = verdicts(beyond)[0]
    assert w.margin_resolved is True and "beyond noise, 10× the floor" in w.sentences()[0]


def test_resolution_switches_at_the_factor():
    floor = 0.01
    for times, resolved in ((0.5, False), (RESOLVED_FACTOR * 0.99, False), (2.5, True)):
        v = verdicts([row("a", "single", times * floor, floor)])[0]
        assert v.error_resolved is resolved, times
        text = " ".join(v.sentences())
        assert ("indistinguishable from the reference" in text) is not resolved


def test_unknown_noise_is_said_not_guessed():
    table = [row("a", "single", 0.1, None, energy_stderr=None), row("b", "single", 0.2, None)]
    table[1]["floors"] = {}
    v = verdicts(table)[0]
    assert v.floor is None and v.margin_resolved is None and v.error_resolved is None
    assert v.times_floor is None
    assert "noise unknown" in headline([v])[0]
    e = energy_verdict(table[0])
    assert e.resolved is None and "noise unknown" in e.sentence()


def test_the_best_row_does_not_depend_on_the_tables_order():
    rng = np.random.default_rng(7)
    for _ in range(20):
        values = rng.uniform(0.01, 1.0, 4)
        table = [row(f"r{i}", "multiple", float(v)) for i, v in enumerate(values)]
        expected = f"r{int(np.argmin(values))}"
        for order in itertools.islice(itertools.permutations(table), 6):
            v = verdicts(list(order))[0]
            assert v.best == expected
            assert v.margin == pytest.approx(np.sort(values)[1] - np.sort(values)[0])
            assert v.margin >= 0


def test_best_of_follows_each_metrics_direction():
    table = [
        row("a", "multiple", 0.2, energy=0.7, ssim=0.9, flip_hdr=0.5),
        row("b", "multiple", 0.3, energy=1.2, ssim=0.8, flip_hdr=0.4),
        row("c", "multiple", 0.4, energy=1.1, ssim=0.7, flip_hdr=0.6),
    ]
    assert best_of(table, "relmse") == "a"
    assert best_of(table, "ssim") == "a"  # higher is better
    assert best_of(table, "flip_hdr") == "b"
    assert best_of(table, "energy_ratio") == "c"  # closest to 1
    assert best_of(table, "delta_e2000_mean") is None  # no row has it


@pytest.mark.parametrize(
    ("ratio", "stderr", "reading", "words"),
    [
        (0.60, 0.02, "too dark", "40 % too dark: energy ratio 0.600 ± 0.02"),
        (1.05, 0.01, "too bright", "5.0 % too bright"),
        (0.99, 0.02, "within noise", "within its noise"),
    ],
)
def test_energy_verdicts(ratio, stderr, reading, words):
    e = energy_verdict(row("indirect", "multiple_only", 0.3, energy=ratio, energy_stderr=stderr))
    assert e.reading == reading
    assert words in e.sentence()
    assert e.sentence().startswith("IVROM's indirect term")


def test_the_convergence_split_of_the_best_row_is_reported():
    split = {"ivrom": {"continuum": {"relmse_corrected": 0.21}, "discretization": {}}}
    split["ivrom"]["discretization"]["relmse_corrected"] = 0.007
    found = {v.estimator: v for v in verdicts(phantom_like(), split)}
    assert (found["multiple"].model, found["multiple"].discretization) == (0.21, 0.007)
    text = " ".join(found["multiple"].sentences())
    assert "continuum image reads relMSE 0.21 against the reference" in text
    assert "level 1 reads 0.007 against the continuum" in text
    assert found["single"].model is None


def test_every_row_has_a_subject():
    assert {r.name for r in (*ROWS, *EXTRA_ROWS)} <= set(SUBJECTS)
