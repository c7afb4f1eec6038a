import numpy as np

from powerkit.evaluate.holdout import EarlyStopping
from powerkit.manifest import EarlyStoppingSpec


def test_lcb_prefers_agreement_across_holdout_members():
    stop = EarlyStopping(EarlyStoppingSpec(watch="holdout_lcb"))
    stop.observe(100, np.array([200.0, 210.0]))  # lcb 200
    stop.observe(200, np.array([100.0, 500.0]))  # mean 300 but std 200: lcb 100
    assert stop.best_step == 100
    mean_only = EarlyStopping(EarlyStoppingSpec(watch="holdout_mean"))
    mean_only.observe(100, np.array([200.0, 210.0]))
    mean_only.observe(200, np.array([100.0, 500.0]))
    assert mean_only.best_step == 200


def test_patience_stops_after_intervals_without_improvement():
    stop = EarlyStopping(EarlyStoppingSpec(watch="holdout_mean", patience=2))
    assert not stop.observe(1, np.array([10.0]))
    assert not stop.observe(2, np.array([20.0]))
    assert not stop.observe(3, np.array([15.0]))
    assert stop.observe(4, np.array([19.0]))
    assert stop.best_step == 2 and "stopped after 2 intervals" in stop.reason
    no_patience = EarlyStopping(EarlyStoppingSpec())
    assert not any(no_patience.observe(i, np.array([10.0 - i])) for i in range(5))
    assert no_patience.best_step == 0 and "trained to the end" in no_patience.reason
