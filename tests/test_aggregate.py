"""rliable aggregation across seeds."""

import numpy as np
import pytest
from scipy import stats

from powerkit.evaluate.aggregate import aggregate_seeds


def test_point_estimates_and_intervals():
    x = np.array([-300.0, -200.0, -190.0, -180.0, -20.0])
    agg = aggregate_seeds(x, reps=500)
    assert agg["iqm"]["point"] == pytest.approx(stats.trim_mean(x, 0.25))  # the outliers are cut
    assert agg["mean"]["point"] == pytest.approx(x.mean())
    assert agg["median"]["point"] == pytest.approx(-190.0)
    for m in ("iqm", "mean", "median"):
        assert agg[m]["ci_low"] < agg[m]["point"] < agg[m]["ci_high"]
        assert x.min() <= agg[m]["ci_low"] and agg[m]["ci_high"] <= x.max()
    assert aggregate_seeds(x, reps=500) == agg  # the bootstrap is seeded: reports are reproducible


def test_one_seed_has_a_degenerate_interval():
    agg = aggregate_seeds(np.array([42.0]))
    assert agg["iqm"] == {"point": 42.0, "ci_low": 42.0, "ci_high": 42.0}


def test_the_callers_global_numpy_generator_is_left_as_it_was():
    x = np.array([-300.0, -200.0, -190.0, -180.0, -20.0])
    np.random.seed(123)
    before = np.random.get_state()
    agg = aggregate_seeds(x, reps=300)
    after = np.random.get_state()
    assert before[0] == after[0] and np.array_equal(before[1], after[1]) and before[2:] == after[2:]
    np.random.seed(7)  # another caller state: the same intervals (the bootstrap's seed is its own)
    assert aggregate_seeds(x, reps=300) == agg
    np.random.seed(123)
    assert np.random.random() == np.random.RandomState(123).random()  # the caller's draws are its own
