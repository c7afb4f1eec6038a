"""Evaluation in the *real* env: many episodes vmapped in one program, the trained agent
against a uniformly random policy on the same start states."""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from powerkit.config import RealEnvEvalParams

# policy(carry, obs [E, D], key) -> (action [E], carry)
PolicyStep = Callable[[Any, jax.Array, jax.Array], tuple[jax.Array, Any]]


def run_episodes(real_env, policy: PolicyStep, carry: Any, key: jax.Array, episodes: int) -> tuple[jax.Array, jax.Array]:
    """Returns and lengths of ``episodes`` real-env episodes, each run to its end."""
    k_reset, k_run = jax.random.split(key)
    obs, state = jax.vmap(real_env.reset)(jax.random.split(k_reset, episodes))

    def step(c, key):
        obs, state, carry, alive, ret, length = c
        k_act, k_env = jax.random.split(key)
        action, carry = policy(carry, obs, k_act)
        obs, state, reward, terminated, truncated, _ = jax.vmap(real_env.step)(
            jax.random.split(k_env, episodes), state, action
        )
        ret = ret + reward * alive
        length = length + alive
        alive = alive * (1.0 - (terminated | truncated))
        return (obs, state, carry, alive, ret, length), None

    init = (obs, state, carry, jnp.ones(episodes), jnp.zeros(episodes), jnp.zeros(episodes))
    (_, _, _, _, ret, length), _ = jax.lax.scan(step, init, jax.random.split(k_run, real_env.max_steps))
    return ret, length


def network_policy(network, params, deterministic: bool) -> PolicyStep:
    """Wrap an actor-critic (recurrent or not) as a batched policy step."""

    def policy(hidden, obs, key):
        resets = jnp.zeros((1, obs.shape[0]), bool)
        hidden, logits, _ = network.apply(params, hidden, (obs[None], resets))
        logits = logits[0]
        action = jnp.argmax(logits, -1) if deterministic else jax.random.categorical(key, logits)
        return action, hidden

    return policy


def random_policy(num_actions: int) -> PolicyStep:
    def policy(carry, obs, key):
        return jax.random.randint(key, (obs.shape[0],), 0, num_actions), carry

    return policy


def iqm(x: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% (rliable's point estimate)."""
    x = np.sort(np.asarray(x, np.float64))
    n = len(x)
    lo, hi = int(np.floor(0.25 * n)), int(np.ceil(0.75 * n))
    return float(x[lo:hi].mean()) if hi > lo else float(x.mean())


def evaluate_real_env(params: RealEnvEvalParams, ctx, agent) -> dict:
    """The `evaluate: real_env` stage: the agent zero-shot in the real env, and a random policy."""
    env = ctx.env
    k_eval = ctx.key
    agent_policy = network_policy(agent.network, agent.params, params.deterministic)
    hidden = agent.network.initial_hidden(params.episodes)
    run = jax.jit(lambda key: run_episodes(env, agent_policy, hidden, key, params.episodes))
    returns, lengths = jax.device_get(run(k_eval))
    # Same key: the random policy faces the same start states.
    rand = jax.jit(lambda key: run_episodes(env, random_policy(env.num_actions), 0, key, params.episodes))
    random_returns, _ = jax.device_get(rand(k_eval))
    return {
        "env": env.env_id,
        "episodes": params.episodes,
        "deterministic": params.deterministic,
        "return_mean": float(np.mean(returns)),
        "return_std": float(np.std(returns)),
        "return_iqm": iqm(returns),
        "return_min": float(np.min(returns)),
        "return_max": float(np.max(returns)),
        "length_mean": float(np.mean(lengths)),
        "random_return_mean": float(np.mean(random_returns)),
        "returns": [float(r) for r in returns],
    }
