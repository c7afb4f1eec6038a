"""The batched-env protocol PPO trains against, and its real-env implementation.

PPO never sees whether it steps a real gymnax env or the world-model ensemble: both are a
``BatchEnv`` that auto-resets, reports each env's current *level* (the ensemble member; 0
for a real env) and takes a look at every finished rollout (where a level sampler updates
its scores).
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp

from powerkit.envs.base import batch_step
from powerkit.envs.spaces import ActionSpec, ObsScale


class RolloutSummary(NamedTuple):
    """What a level sampler may score after a rollout; every array is ``[T, N]``."""

    level: jax.Array  # the level each env stepped in
    value: jax.Array  # V(s_t)
    reward: jax.Array
    done: jax.Array  # the episode ended with this step
    # GAE(γ, λ) and the discounted return-to-go, both cut where the episode ends *or the env
    # changes level* (bootstrapping from V there and at the rollout's end), so a step's
    # score depends only on steps in its own level.
    advantage: jax.Array
    returns: jax.Array
    # The return of the episode that ended with this step, earlier rollouts' steps included
    # (0 where no episode ended); in the agent's reward units, like ``value``.
    episode_return: jax.Array | None = None


class BatchStep(NamedTuple):
    """What a ``BatchEnv.step`` returns: every array ``[N, ...]``, auto-reset applied."""

    obs: jax.Array  # the next observation (after a reset where the episode ended)
    state: Any
    reward: jax.Array
    done: jax.Array  # the episode ended with this step: terminated or truncated
    level: jax.Array  # where each env stepped
    # The episode was cut by a time limit, not ended by the env's rule: PPO bootstraps from
    # V(final_obs) there instead of treating the end as terminal.
    truncated: jax.Array
    final_obs: jax.Array  # the observation the step reached, before any reset


class BatchEnv(Protocol):
    num_envs: int
    obs_shape: tuple[int, ...]
    action_spec: ActionSpec
    obs_scale: ObsScale  # from the observation space, for PPOParams.normalize_obs
    # What reset and step take as ``env_params``: the world models' weights (None for a real
    # env). Passed to the training program as an argument, shared by every seed.
    params: Any

    def reset(self, key: jax.Array, params: Any) -> tuple[jax.Array, Any]:
        """Observations ``[N, *obs_shape]`` and the batched state."""

    def step(self, key: jax.Array, state: Any, action: jax.Array,
             params: Any) -> BatchStep:
        """One step of every env, auto-resetting where an episode ended."""

    def on_rollout(self, state: Any, rollout: RolloutSummary) -> tuple[Any, dict[str, jax.Array]]:
        """Called once per rollout inside jit; returns the new state and metrics to log."""


class GymnaxBatchEnv:
    """``num_envs`` copies of a real env (an ``Env``), vmapped."""

    params = None  # a real env's own params are small and static: closed over

    def __init__(self, real_env, num_envs: int):
        self.real_env = real_env
        self.num_envs = num_envs
        self.obs_shape = real_env.obs_shape
        self.action_spec = real_env.action_spec
        self.obs_scale = real_env.obs_scale

    def reset(self, key, params=None):
        keys = jax.random.split(key, self.num_envs)
        return jax.vmap(self.real_env.reset)(keys)

    def step(self, key, state, action, params=None):
        keys = jax.random.split(key, self.num_envs)
        obs, state, reward, terminated, truncated, info = batch_step(self.real_env)(keys, state, action)
        # A time limit that coincides with a termination is a termination (nothing to bootstrap).
        return BatchStep(obs, state, reward, terminated | truncated, jnp.zeros(self.num_envs, jnp.int32),
                         truncated & ~terminated, info["final_observation"])

    def on_rollout(self, state, rollout):
        return state, {}
