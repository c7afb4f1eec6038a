"""Regret approximations used to score levels: pure functions of a rollout.

Each returns a per-step score ``[T, N]``; the training loop averages it per level over only
the steps spent in that level (so a level is scored from a partial episode too, and never
from another level's steps).

- ``l1_value_loss``       |GAE advantage| (PLR, Jiang et al. 2021b)
- ``positive_value_loss`` max(GAE advantage, 0) — the time-mean of eq. 5 of the paper
- ``max_mc``              the highest episode return achieved in the level so far minus
                          V(s_t) (Robust PLR's MaxMC, Jiang et al. 2021a)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from powerkit.agents.ppo.batch_env import RolloutSummary
from powerkit.config import ScoreParams


def l1_value_loss(rollout: RolloutSummary, num_levels: int) -> jax.Array:
    return jnp.abs(rollout.advantage)


def positive_value_loss(rollout: RolloutSummary, num_levels: int) -> jax.Array:
    return jnp.maximum(rollout.advantage, 0.0)


def max_mc(rollout: RolloutSummary, num_levels: int) -> jax.Array:
    """Robust PLR's MaxMC: per level, the highest (undiscounted) episode return finished
    there so far, this and earlier rollouts, minus the value estimate at each step spent
    there. A level with no finished episode yet is scored from the best discounted
    return-to-go seen in it this rollout (bootstrapped from V), so it is still scored."""
    levels = rollout.level.ravel()
    best_this_rollout = jax.ops.segment_max(rollout.returns.ravel(), levels, num_levels)
    best = best_this_rollout
    if rollout.best_return is not None:
        best = jnp.where(jnp.isfinite(rollout.best_return), rollout.best_return, best_this_rollout)
    return best[rollout.level] - rollout.value


def make_l1_value_loss(params: ScoreParams):
    return l1_value_loss


def make_positive_value_loss(params: ScoreParams):
    return positive_value_loss


def make_max_mc(params: ScoreParams):
    return max_mc
