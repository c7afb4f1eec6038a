"""Regret approximations used to score levels: pure functions of a rollout.

Each gives a per-step score ``[T, N]``; the ensemble env averages it over each whole
trajectory (an env's steps in one level until its episode ends or it changes level, across
rollouts: ``worldmodels/env.py``'s ``trajectory_scores``), so a level is scored from whole
trajectories, never from another level's steps nor from a fragment at a rollout's end.

A score is either a plain function ``(rollout, num_levels) -> [T, N]`` or, when it keeps
something across rollouts, a ``Score``: ``init(num_levels) -> state`` and ``update(state,
rollout, num_levels) -> ([T, N], state)``. MaxMC is one (its best return per level); the
env that trains the agent carries the state without knowing what is in it.

- ``l1_value_loss``       |GAE advantage| (PLR, Jiang et al. 2021b)
- ``positive_value_loss`` max(GAE advantage, 0) — the time-mean of eq. 5 of the paper
- ``max_mc``              the highest episode return achieved in the level so far minus
                          V(s_t) (Robust PLR's MaxMC, Jiang et al. 2021a)
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from powerkit.agents.ppo.batch_env import RolloutSummary
from powerkit.samplers.params import ScoreParams

ScoreFn = Callable[[RolloutSummary, int], jax.Array]


class Score(NamedTuple):
    init: Callable[[int], Any]
    update: Callable[[Any, RolloutSummary, int], tuple[jax.Array, Any]]


def as_score(score: "Score | ScoreFn") -> Score:
    """A plain score function as a ``Score`` with no state."""
    if isinstance(score, Score):
        return score
    return Score(init=lambda num_levels: (), update=lambda state, rollout, num_levels: (score(rollout, num_levels), state))


def l1_value_loss(rollout: RolloutSummary, num_levels: int) -> jax.Array:
    return jnp.abs(rollout.advantage)


def positive_value_loss(rollout: RolloutSummary, num_levels: int) -> jax.Array:
    return jnp.maximum(rollout.advantage, 0.0)


def best_returns(best: jax.Array, rollout: RolloutSummary, num_levels: int) -> jax.Array:
    """``best [num_levels]`` raised by the episodes this rollout finished (an episode counts
    for the level of its last step; -inf: none finished yet)."""
    if rollout.episode_return is None:  # a rollout that does not say: nothing finished
        return best
    ended = jnp.where(rollout.done, rollout.episode_return, -jnp.inf).ravel()
    return jnp.maximum(best, jax.ops.segment_max(ended, rollout.level.ravel(), num_levels))


def max_mc_score(rollout: RolloutSummary, best: jax.Array, num_levels: int) -> jax.Array:
    """Robust PLR's MaxMC: per level, the highest (undiscounted) episode return finished
    there so far, this and earlier rollouts (``best``), minus the value estimate at each step
    spent there. A level with no finished episode yet is scored from the best discounted
    return-to-go seen in it this rollout (bootstrapped from V), so it is still scored."""
    levels = rollout.level.ravel()
    best_this_rollout = jax.ops.segment_max(rollout.returns.ravel(), levels, num_levels)
    best = jnp.where(jnp.isfinite(best), best, best_this_rollout)
    return best[rollout.level] - rollout.value


MAX_MC = Score(
    init=lambda num_levels: jnp.full(num_levels, -jnp.inf),
    update=lambda best, rollout, num_levels: (
        max_mc_score(rollout, best_returns(best, rollout, num_levels), num_levels),
        best_returns(best, rollout, num_levels)),
)


def make_l1_value_loss(params: ScoreParams):
    return l1_value_loss


def make_positive_value_loss(params: ScoreParams):
    return positive_value_loss


def make_max_mc(params: ScoreParams) -> Score:
    return MAX_MC
