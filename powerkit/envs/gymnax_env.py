"""The real-env adapter over gymnax. Used for curation and evaluation, never for training
the POWER agent (that happens in the world models)."""

from __future__ import annotations

from dataclasses import dataclass
from importlib.metadata import version
from typing import Any

import jax

from powerkit.envs.base import TerminationFn
from powerkit.envs.params import GymnaxEnvParams
from powerkit.envs.spaces import ActionSpec, ObsScale
from powerkit.envs.termination import termination_for
from powerkit.errors import PowerkitError


@dataclass(frozen=True)
class GymnaxEnv:
    """A gymnax env plus what the rest of the pipeline needs to know about it (an ``Env``)."""

    env_id: str
    env: Any
    env_params: Any
    obs_shape: tuple[int, ...]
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

    def describe(self) -> dict[str, Any]:
        return {"env_id": self.env_id, "library": "gymnax", "version": version("gymnax")}


def make_env(params: GymnaxEnvParams, registry=None) -> GymnaxEnv:
    """Build the real env named by ``params.env_id``; its termination rule comes from the
    ``termination`` component of the same name in ``registry``."""
    # Imported here: importing gymnax starts JAX's backend, and XLA flags must be set first
    # (powerkit.xla.configure_xla, which run_pipeline calls before building the env).
    import gymnax

    try:
        env, env_params = gymnax.make(params.env_id)
    except (ValueError, KeyError) as exc:
        raise PowerkitError(
            f"env.params.env_id: gymnax has no environment {params.env_id!r} "
            f"(available: {', '.join(gymnax.registered_envs)})"
        ) from exc
    return GymnaxEnv(
        env_id=params.env_id,
        env=env,
        env_params=env_params,
        obs_shape=tuple(int(d) for d in env.observation_space(env_params).shape),
        action_spec=ActionSpec.from_gymnax(env.action_space(env_params)),
        obs_scale=ObsScale.from_gymnax(env.observation_space(env_params)),
        max_steps=int(env_params.max_steps_in_episode),
        termination_fn=termination_for(params.env_id, registry),
    )
