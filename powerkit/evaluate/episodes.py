"""One masked episode loop for real envs and world-model members alike."""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

from powerkit.agents.policy import Policy
from powerkit.envs.spaces import ActionSpec

# reset(keys [E]) -> (obs, state);  step(keys [E], state, action) -> gymnax's six values
ResetFn = Callable[[jax.Array], tuple[jax.Array, Any]]
StepFn = Callable[[jax.Array, Any, jax.Array], tuple]


def run_episodes(reset: ResetFn, step: StepFn, action_spec: ActionSpec, max_steps: int, policy: Policy,
                 params: Any, key: jax.Array, episodes: int, deterministic: bool) -> tuple[jax.Array, jax.Array]:
    """Returns and lengths of ``episodes`` episodes, each run to its end (at most ``max_steps``).

    Every env steps ``max_steps`` times; steps after an episode's end (the env has reset)
    are masked out of its return, so one fixed-length scan serves every episode."""
    k_reset, k_run = jax.random.split(key)
    obs, state = reset(jax.random.split(k_reset, episodes))

    def body(c, key):
        obs, state, carry, alive, ret, length = c
        k_act, k_env = jax.random.split(key)
        action, carry = policy.act(params, carry, obs, k_act, deterministic)
        obs, state, reward, terminated, truncated, _ = step(
            jax.random.split(k_env, episodes), state, action_spec.to_env(action))
        ret = ret + reward * alive
        length = length + alive
        alive = alive * (1.0 - (terminated | truncated))
        return (obs, state, carry, alive, ret, length), None

    init = (obs, state, policy.initial_carry(episodes), jnp.ones(episodes), jnp.zeros(episodes), jnp.zeros(episodes))
    (_, _, _, _, ret, length), _ = jax.lax.scan(body, init, jax.random.split(k_run, max_steps))
    return ret, length


def real_env_episodes(env, policy: Policy, params: Any, key: jax.Array, episodes: int,
                      deterministic: bool) -> tuple[jax.Array, jax.Array]:
    """``run_episodes`` in a real env (an ``Env``: ``reset(key)``, ``step(key, state, action)``)."""
    return run_episodes(jax.vmap(env.reset), jax.vmap(env.step), env.action_spec, env.max_steps,
                        policy, params, key, episodes, deterministic)
