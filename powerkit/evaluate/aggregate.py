"""Aggregate returns across seeds with rliable: IQM, mean and median, each with a 95%
stratified-bootstrap confidence interval (Agarwal et al., 2021)."""

from __future__ import annotations

import warnings

import numpy as np

METRICS = ("iqm", "mean", "median")


def aggregate_seeds(seed_returns: np.ndarray, reps: int = 2000, seed: int = 0) -> dict[str, dict[str, float]]:
    """``seed_returns [S]`` (one number per independently trained agent) →
    ``{"iqm"|"mean"|"median": {"point", "ci_low", "ci_high"}, "seeds": S}``.

    With one seed the interval collapses to the point: there is nothing to resample.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # rliable's dependencies warn about deprecations on import
        from rliable import library as rly
        from rliable import metrics

    scores = np.asarray(seed_returns, np.float64).reshape(-1, 1)  # [runs, tasks=1]

    def estimates(x: np.ndarray) -> np.ndarray:
        # rliable's aggregate_median is a median over tasks of per-task means; across the
        # seeds of one task the median is over runs.
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x), np.median(x)])

    # rliable's bootstrap draws its indices from numpy's global generator whatever its
    # random_state says (StratifiedBootstrap.update_indices calls np.random.choice), so the
    # global state is seeded for the draws and the caller's state put back afterwards.
    caller_state = np.random.get_state()
    try:
        np.random.seed(seed)
        point, interval = rly.get_interval_estimates({"run": scores}, estimates, reps=reps)
    finally:
        np.random.set_state(caller_state)
    out: dict = {
        name: {"point": float(point["run"][i]), "ci_low": float(interval["run"][0, i]),
               "ci_high": float(interval["run"][1, i])}
        for i, name in enumerate(METRICS)
    }
    out["seeds"] = int(len(scores))
    out["confidence"] = 0.95
    return out


def iqm(x: np.ndarray) -> float:
    """Interquartile mean of a flat sample (rliable's point estimate, no bootstrap)."""
    from scipy import stats

    return float(stats.trim_mean(np.asarray(x, np.float64).ravel(), proportiontocut=0.25))
