"""experiments.convergence.continuum: the continuum image and the split of a row's error in image
space.

Each check builds image sequences whose limit is known (``I_m = I∞ + C·m^(−p)`` with chosen
``I∞``, ``C``, ``p``), so the extrapolation is held to the answer, not to its own formula.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from experiments.comparison.metrics import energy_ratio, relmse
from experiments.convergence.continuum import (
    ASSUMED_ORDER,
    MIN_ORDER,
    extrapolate_images,
    fit_order,
    relative_weights,
    split_error,
)
from ivrom.errors import InputError

#: float64 algebra on images of order 1 (float32 storage of the continuum: 2⁻²⁴ relative).
FLOAT32_RTOL = 2.0**-23


def _field(seed: int, shape=(12, 10, 3)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(0.2, 1.0, shape)


def _levels(limit, c, p, levels):
    return [limit + c * float(m) ** (-p) for m in levels]


@pytest.fixture
def scene_images():
    limit = _field(0)
    c = _field(1) - 0.6  # an error of both signs, as a grid's is
    mask = np.ones(limit.shape[:2], bool)
    mask[0, :] = False  # a pixel row outside the medium must not count
    return limit, c, mask


@pytest.mark.parametrize("p", [1.0, 1.5, 2.0])
@pytest.mark.parametrize("levels", [(1, 2, 4), (1, 3, 9), (1, 2, 4, 8)])
def test_recovers_the_known_limit_and_order(scene_images, p, levels):
    limit, c, mask = scene_images
    w = relative_weights(limit, mask)
    ratio = levels[1] / levels[0]
    ex = extrapolate_images(_levels(limit, c, p, levels), ratio, w)
    assert ex.order == pytest.approx(p, rel=1e-9)
    assert ex.converged is True and ex.order_assumed is False
    np.testing.assert_allclose(ex.continuum, limit, rtol=FLOAT32_RTOL * 4)
    # Every pixel converges at the same order here: the spread collapses onto it.
    lo, hi = ex.order_spread
    assert lo == pytest.approx(p, rel=1e-9) and hi == pytest.approx(p, rel=1e-9)
    # Successive differences shrink by r^p.
    d = ex.differences
    assert all(a / b == pytest.approx(ratio**p, rel=1e-9) for a, b in itertools.pairwise(d))


def test_four_levels_report_the_order_of_every_triple(scene_images):
    # A coarse level outside the asymptotic range: level 1 off by a term of its own. The
    # continuum comes from the finest three, and the triples' orders show the difference.
    limit, c, mask = scene_images
    w = relative_weights(limit, mask)
    images = _levels(limit, c, 2.0, (1, 2, 4, 8))
    images[0] = images[0] + 0.5 * c
    ex = extrapolate_images(images, 2.0, w)
    assert len(ex.orders) == 2
    assert ex.orders[-1] == pytest.approx(2.0, rel=1e-9) and ex.order == ex.orders[-1]
    assert ex.orders[0] > 2.5
    np.testing.assert_allclose(ex.continuum, limit, rtol=FLOAT32_RTOL * 4)


def test_levels_that_oscillate_are_not_extrapolated(scene_images):
    # Differences that change sign and shrink by less than first order (a silhouette between
    # coarse levels): the finest level stands for the continuum.
    limit, c, mask = scene_images
    w = relative_weights(limit, mask)
    images = [limit + c, limit - 0.7 * c, limit + 0.3 * c]
    ex = extrapolate_images(images, 2.0, w)
    assert ex.order is None
    np.testing.assert_allclose(ex.continuum, np.maximum(images[-1], 0), rtol=FLOAT32_RTOL)
    # Sign changes that shrink fast (order 1.9 by the norms alone): the differences point
    # opposite ways (cosine −1), so no order is fitted either.
    images = [limit + c, limit - 0.3 * c, limit + 0.05 * c]
    ex = extrapolate_images(images, 2.0, w)
    assert ex.alignment == pytest.approx(-1.0) and ex.order is None
    assert fit_order(*ex.differences, 2.0) > MIN_ORDER


def test_a_wrong_level_is_detected(scene_images):
    # The finest level off by 5 % of its error: the continuum moves with it, so a test of the
    # limit cannot pass on a broken level.
    limit, c, mask = scene_images
    w = relative_weights(limit, mask)
    images = _levels(limit, c, 2.0, (1, 2, 4))
    images[-1] = images[-1] + 0.05 * c / 16
    ex = extrapolate_images(images, 2.0, w)
    assert not np.allclose(ex.continuum, limit, rtol=1e-3)


def test_two_levels_assume_first_order(scene_images):
    limit, c, mask = scene_images
    w = relative_weights(limit, mask)
    i1, i2 = _levels(limit, c, 1.0, (1, 2))
    ex = extrapolate_images([i1, i2], 2.0, w)
    assert ex.order == ASSUMED_ORDER and ex.order_assumed is True and ex.converged is None
    np.testing.assert_allclose(ex.continuum, limit, rtol=FLOAT32_RTOL * 4)


def test_no_order_where_the_levels_do_not_converge(scene_images):
    limit, c, mask = scene_images
    w = relative_weights(limit, mask)
    # Differences that grow: the finest level stands for the continuum, flagged.
    growing = [limit + c * k for k in (0.1, 0.2, 0.4)]
    ex = extrapolate_images(growing, 2.0, w)
    assert ex.order is None and ex.converged is False
    np.testing.assert_allclose(ex.continuum, np.maximum(growing[-1], 0), rtol=FLOAT32_RTOL)
    # Shrinking, but slower than MIN_ORDER: not extrapolated either.
    slow = _levels(limit, c, 0.5 * MIN_ORDER, (1, 2, 4))
    assert extrapolate_images(slow, 2.0, w).order is None
    # Levels that stopped moving: converged, no order needed.
    still = [limit, limit, limit]
    ex = extrapolate_images(still, 2.0, w)
    assert ex.order is None and ex.converged is True


def test_an_overshoot_below_zero_is_clipped_and_counted(scene_images):
    limit, c, mask = scene_images
    w = relative_weights(limit, mask)
    images = _levels(limit, c, 1.0, (1, 2, 4))
    images = [im - 2.0 * limit for im in images]  # a limit below zero everywhere
    ex = extrapolate_images([np.maximum(i, -10) for i in images], 2.0, w)
    assert (ex.continuum >= 0).all()
    assert ex.clipped == pytest.approx(1.0)


def test_weights_reproduce_relmse(scene_images):
    limit, _, mask = scene_images
    x = _field(7)
    w = relative_weights(limit, mask)
    d = x - limit
    assert float(np.mean((d * d * w)[w > 0])) == pytest.approx(
        relmse(limit, x, mask=mask), rel=1e-12
    )


def test_the_split_adds_up_and_each_part_is_what_it_names(scene_images):
    limit, c, mask = scene_images
    reference = limit * 1.3 + 0.05 * _field(3)  # the model errs: I∞ ≠ R
    w = relative_weights(reference, mask)
    images = _levels(limit, c, 2.0, (1, 2, 4))
    ex = extrapolate_images(images, 2.0, w)
    for image in images:
        s = split_error(image, ex.continuum, reference, w)
        assert s.total == pytest.approx(relmse(reference, image, mask=mask), rel=1e-9)
        assert s.model == pytest.approx(relmse(reference, limit, mask=mask), rel=1e-6)
        assert s.discretization >= 0 and s.model >= 0
        assert s.total == pytest.approx(s.model + s.discretization + s.cross, rel=1e-12)
        assert 0.0 <= s.share <= 1.0
        # Energies multiply: level / reference = (level / continuum)(continuum / reference).
        assert energy_ratio(reference, image, mask=mask) == pytest.approx(
            s.energy_discretization * energy_ratio(reference, ex.continuum, mask=mask), rel=1e-6
        )
    # An exact model (I∞ = R): the whole error is the grid's.
    exact = split_error(images[0], ex.continuum, ex.continuum, relative_weights(ex.continuum, mask))
    assert exact.model == 0.0 and exact.cross == 0.0 and exact.share == 1.0


def test_fit_order_rules():
    assert fit_order(4.0, 1.0, 2.0) == pytest.approx(2.0)
    assert fit_order(1.0, 1.0, 2.0) is None  # not shrinking
    assert fit_order(1.0, 0.0, 2.0) is None  # stopped
    assert fit_order(2.0**MIN_ORDER * 0.99, 1.0, 2.0) is None
    assert fit_order(2.0**MIN_ORDER * 1.01, 1.0, 2.0) == pytest.approx(
        MIN_ORDER + math.log2(1.01), rel=1e-9
    )


def test_bad_input_names_the_problem(scene_images):
    limit, _c, mask = scene_images
    w = relative_weights(limit, mask)
    with pytest.raises(InputError, match="two levels"):
        extrapolate_images([limit], 2.0, w)
    with pytest.raises(InputError, match="ratio"):
        extrapolate_images([limit, limit], 1.0, w)
    with pytest.raises(InputError, match="shape"):
        extrapolate_images([limit, limit[:-1]], 2.0, w)
    with pytest.raises(InputError, match="no pixel"):
        relative_weights(limit, np.zeros_like(mask))
