"""`sampler: dr` — domain randomisation: a uniformly random member per episode
(Algorithm 1, line 13)."""

from __future__ import annotations

from powerkit.config import DRParams
from powerkit.samplers.base import (
    Sampler, ignore_scores, keep_level, uniform_init, uniform_sample, uniform_weights,
)


def make_dr(params: DRParams) -> Sampler:
    del params
    return Sampler(
        init=uniform_init, sample=uniform_sample, step_level=keep_level,
        update=ignore_scores, weights=uniform_weights,
    )
