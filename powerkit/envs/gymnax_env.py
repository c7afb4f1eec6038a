"""The real-env adapter over gymnax. Used for curation and evaluation, never for training
the POWER agent (that happens in the world models)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnax
import jax

from powerkit.config import GymnaxEnvParams
from powerkit.envs.spaces import ActionSpec, ObsScale
from powerkit.envs.termination import TerminationFn, termination_fn_for
from powerkit.errors import PowerkitError


@dataclass(frozen=True)
class RealEnv:
    """A gymnax env plus what the rest of the pipeline needs to know about it."""

    env_id: str
    env: Any
    env_params: Any
    obs_dim: int
    action_spec: ActionSpec
    obs_scale: ObsScale
    max_steps: int
    termination_fn: TerminationFn | None

    def reset(self, key: jax.Array):
        return self.env.reset(key, self.env_params)

    def step(self, key: jax.Array, state, action):
        return self.env.step(key, state, action, self.env_params)

    def observation_space(self, params=None):
        return self.env.observation_space(self.env_params)

    def action_space(self, params=None):
        return self.env.action_space(self.env_params)


def make_env(params: GymnaxEnvParams) -> RealEnv:
    """Build the real env named by ``params.env_id``."""
    try:
        env, env_params = gymnax.make(params.env_id)
    except (ValueError, KeyError) as exc:
        raise PowerkitError(
            f"env.params.env_id: gymnax has no environment {params.env_id!r} "
            f"(available: {', '.join(gymnax.registered_envs)})"
        ) from exc
    obs_shape = env.observation_space(env_params).shape
    return RealEnv(
        env_id=params.env_id,
        env=env,
        env_params=env_params,
        obs_dim=int(obs_shape[0]),
        action_spec=ActionSpec.from_gymnax(env.action_space(env_params)),
        obs_scale=ObsScale.from_gymnax(env.observation_space(env_params)),
        max_steps=int(env_params.max_steps_in_episode),
        termination_fn=termination_fn_for(params.env_id),
    )
