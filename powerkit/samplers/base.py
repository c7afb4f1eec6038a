"""The level-sampler contract (optax-style: pure functions in a NamedTuple).

A level is an ensemble member index. A sampler is built outside ``jit`` from its params;
its state is a pytree; all four functions are pure and run inside the jitted training
loop, so a sampler must use ``jax.numpy`` and ``jax.random`` only.

- ``init(key, num_levels) -> state``
- ``sample(state, key) -> (level, state)``          at each episode start, one env at a time
- ``step_level(state, key, level) -> level``        every step, before the env steps
- ``update(state, scores) -> state``                after every rollout
- ``weights(state) -> [num_levels]``                the current sampling distribution, for logs
- ``score``: ``(rollout, num_levels) -> [T, N]`` or None: the per-step score ``update`` needs
- ``step_levels(state, key, levels [N]) -> levels [N]`` or None: a batched ``step_level``
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

SamplerState = Any


class LevelScores(NamedTuple):
    """One rollout's scores per level, from the trajectories that ended in it.

    A trajectory is an env's steps in one level until its episode ends or it changes level,
    across rollouts; ``score[i]`` is the mean over level ``i``'s trajectories that ended in
    this rollout of each one's mean per-step score, and ``count[i]`` how many ended (0: no
    trajectory of level ``i`` ended, its score is meaningless).
    """

    score: jax.Array  # [num_levels] float
    count: jax.Array  # [num_levels] int


class Sampler(NamedTuple):
    init: Callable[[jax.Array, int], SamplerState]
    sample: Callable[[SamplerState, jax.Array], tuple[jax.Array, SamplerState]]
    step_level: Callable[[SamplerState, jax.Array, jax.Array], jax.Array]
    update: Callable[[SamplerState, LevelScores], SamplerState]
    weights: Callable[[SamplerState], jax.Array]
    # Per-step score of a rollout (``(RolloutSummary, num_levels) -> [T, N]``), for samplers
    # that learn from scores; the training loop aggregates it per level and calls ``update``.
    score: Callable[[Any, int], jax.Array] | None = None
    # Optional batched form of step_level, ``(state, key, levels [N]) -> levels [N]``, for
    # rules that coordinate envs (e.g. a stratified assignment); else step_level is vmapped.
    step_levels: Callable[[SamplerState, jax.Array, jax.Array], jax.Array] | None = None

    @property
    def uses_scores(self) -> bool:
        return self.score is not None


def keep_level(state: SamplerState, key: jax.Array, level: jax.Array) -> jax.Array:
    """``step_level`` for samplers that choose once per episode."""
    del state, key
    return level


def ignore_scores(state: SamplerState, scores: LevelScores) -> SamplerState:
    """``update`` for samplers that do not learn from scores."""
    del scores
    return state


class UniformState(NamedTuple):
    """State of samplers that draw uniformly: the level count lives in the array's shape."""

    probs: jax.Array  # [num_levels], all equal


def uniform_init(key: jax.Array, num_levels: int) -> UniformState:
    del key
    return UniformState(jnp.full((num_levels,), 1.0 / num_levels))


def uniform_sample(state: UniformState, key: jax.Array) -> tuple[jax.Array, UniformState]:
    return jax.random.randint(key, (), 0, state.probs.shape[0]), state


def uniform_weights(state: UniformState) -> jax.Array:
    return state.probs
