"""The trade-off helpers of obsanalysis.stats: Pareto set, weighted objective and minimiser,
and the sweep-point adapters that the sweeps and the report share."""

from __future__ import annotations

import math

import numpy as np
import pytest

from obsanalysis.stats import (
    front_points,
    front_weights,
    pareto_mask,
    weighted_argmin,
    weighted_objective,
)


def test_pareto_mask_of_a_hand_made_set():
    # (1, 5), (2, 2), (5, 1) trade off; (3, 3) is beaten by (2, 2); (6, 6) by everything;
    # (2, 4) by (2, 2) with an equal first coordinate (weak dominance)
    pts = [(1, 5), (2, 2), (3, 3), (5, 1), (6, 6), (2, 4)]
    assert pareto_mask(pts).tolist() == [True, True, False, True, False, False]


def test_pareto_mask_in_three_coordinates():
    pts = [(1, 1, 9), (1, 1, 8), (0, 5, 9), (2, 2, 2)]
    assert pareto_mask(pts).tolist() == [False, True, True, True]


def test_equal_points_are_all_kept_and_beaten_ties_all_dropped():
    pts = [(1, 2), (1, 2), (2, 1), (2, 2), (2, 2)]
    assert pareto_mask(pts).tolist() == [True, True, True, False, False]


def test_points_that_are_not_finite_take_no_part():
    # the NaN point would otherwise dominate nothing and be kept; the -inf one would
    # dominate all: both are left out and do not hide (3, 3)
    pts = [(1, 5), (math.nan, 0), (3, 3), (-math.inf, -math.inf), (5, 1), (0, math.inf)]
    assert pareto_mask(pts).tolist() == [True, False, True, False, True, False]
    assert pareto_mask([(math.nan, math.nan)]).tolist() == [False]


def test_pareto_mask_of_no_points_and_of_one():
    assert pareto_mask([]).tolist() == []
    assert pareto_mask(np.empty((0, 2))).tolist() == []
    assert pareto_mask([(4.0, 2.0)]).tolist() == [True]
    with pytest.raises(ValueError, match="shape"):
        pareto_mask([1.0, 2.0])


def test_weighted_objective_and_its_minimiser():
    pts = [(1.0, 5.0), (2.0, 2.0), (3.0, 3.0), (5.0, 1.0)]
    np.testing.assert_array_equal(weighted_objective(pts, (1, 1)), [6, 4, 6, 6])
    np.testing.assert_array_equal(weighted_objective(pts, (0, 4)), [20, 8, 12, 4])
    assert weighted_argmin(pts, (1, 1)) == 1
    assert weighted_argmin(pts, (0, 4)) == 3  # only estimation counts
    assert weighted_argmin(pts, (1, 0)) == 0  # only tracking counts
    # the minimiser of a positive weighting is Pareto-optimal
    for w in ((1, 1), (1, 9), (9, 1), (0.3, 0.7)):
        assert pareto_mask(pts)[weighted_argmin(pts, w)]
    with pytest.raises(ValueError, match="3 weights for points of 2"):
        weighted_objective(pts, (1, 1, 1))


def test_weighted_argmin_takes_the_first_of_ties_and_skips_nan():
    assert weighted_argmin([(2, 2), (1, 3), (3, 1)], (1, 1)) == 0
    assert weighted_argmin([(math.nan, 0), (5, 5), (1, 1)], (1, 1)) == 2
    assert weighted_argmin([(math.nan, 0)], (1, 1)) is None
    assert weighted_argmin([], (1, 1)) is None


def test_weighted_objective_is_the_plain_weighted_sum_to_the_last_bit():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 10, (50, 2))
    w = (0.3, 4.7)
    got = weighted_objective(pts, w)
    assert [float(g) for g in got] == [w[0] * a + w[1] * b for a, b in pts]


def test_front_points_and_weights_of_sweep_points():
    pts = [{"alpha": 0.0, "tracking_mean": 2.0, "estimation_mean": 0.1},
           {"alpha": 0.5, "runs": 0},  # no finished run
           {"alpha": 1.0, "tracking_mean": "x", "estimation_mean": None}]
    xy = front_points(pts)
    assert xy.shape == (3, 2) and xy[0].tolist() == [2.0, 0.1]
    assert np.isnan(xy[1:]).all()
    assert front_points([]).shape == (0, 2)
    assert front_weights({"estimation": 4}).tolist() == [1.0, 4.0]
    assert front_weights({}).tolist() == [1.0, 1.0]
    assert weighted_argmin(xy, front_weights({"tracking": 1, "estimation": 4})) == 0
    assert pareto_mask(xy).tolist() == [True, False, False]
