"""The real-env adapter over Brax: continuous-control physics behind the same ``Env``
contract as gymnax, so curation, evaluation and the online baseline step it jitted end to
end (a Brax step is a pure JAX function, vmapped by the callers like a gymnax one).

The adapter owns what Brax's training wrappers would add: the step counter, the time
limit (a truncation, kept apart from the env's own ``done``, which is a termination) and
the auto-reset, returning the observation the step reached as ``final_observation``.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib.metadata import version
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from powerkit.envs.base import TerminationFn
from powerkit.envs.params import BraxEnvParams
from powerkit.envs.spaces import ActionSpec, ObsScale
from powerkit.envs.termination import termination_for
from powerkit.errors import PowerkitError


class BraxEnvState(NamedTuple):
    physics: Any  # brax.envs.base.State
    t: jax.Array  # steps taken in this episode


@dataclass(frozen=True)
class BraxEnv:
    """A Brax env plus what the rest of the pipeline needs to know about it (an ``Env``)."""

    env_id: str
    backend: str
    env: Any  # brax.envs.Env, unwrapped
    obs_shape: tuple[int, ...]
    action_spec: ActionSpec
    obs_scale: ObsScale
    max_steps: int
    termination_fn: TerminationFn | None

    def reset(self, key: jax.Array) -> tuple[jax.Array, BraxEnvState]:
        physics = self.env.reset(key)
        return physics.obs, BraxEnvState(physics, jnp.zeros((), jnp.int32))

    def step(self, key: jax.Array, state: BraxEnvState, action: jax.Array):
        physics = self.env.step(state.physics, action)
        t = state.t + 1
        terminated = physics.done > 0.5
        truncated = t >= self.max_steps
        done = terminated | truncated
        reset_obs, reset_state = self.reset(key)
        next_state = jax.tree.map(lambda r, s: jnp.where(done, r, s), reset_state, BraxEnvState(physics, t))
        return (jnp.where(done, reset_obs, physics.obs), next_state, physics.reward, terminated, truncated,
                {"final_observation": physics.obs})

    def observation_space(self, params=None):
        from gymnax.environments import spaces

        return spaces.Box(-jnp.inf, jnp.inf, self.obs_shape, jnp.float32)

    def action_space(self, params=None):
        from gymnax.environments import spaces

        return spaces.Box(-1.0, 1.0, (self.action_spec.size,), jnp.float32)

    def describe(self) -> dict[str, Any]:
        return {"env_id": self.env_id, "library": "brax", "version": version("brax"), "backend": self.backend}


def make_brax_env(params: BraxEnvParams, registry=None) -> BraxEnv:
    """Build the Brax env ``params.env_id`` on ``params.backend``; its termination rule comes
    from the ``termination`` component of the same name in ``registry``."""
    from brax import envs

    if params.env_id not in envs._envs:
        raise PowerkitError(f"env.params.env_id: brax {version('brax')} has no environment {params.env_id!r} "
                            f"(available: {', '.join(sorted(envs._envs))})")
    env = envs.get_environment(params.env_id, backend=params.backend)
    # Brax's actuators take actions in [-1, 1]; observations are unbounded.
    action_spec = ActionSpec(discrete=False, size=int(env.action_size), low=(-1.0,) * env.action_size,
                             high=(1.0,) * env.action_size)
    obs_shape = (int(env.observation_size),)
    return BraxEnv(
        env_id=params.env_id, backend=params.backend, env=env, obs_shape=obs_shape, action_spec=action_spec,
        obs_scale=ObsScale((0.0,) * obs_shape[0], (1.0,) * obs_shape[0]), max_steps=params.episode_length,
        termination_fn=termination_for(params.env_id, registry),
    )
