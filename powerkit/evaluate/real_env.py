"""Evaluation in the *real* env: many episodes vmapped in one program, the trained agent
against a uniformly random policy on the same start states."""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from powerkit.config import RealEnvEvalParams
from powerkit.envs.spaces import ActionSpec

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
        action = real_env.action_spec.to_env(action)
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
        hidden, pi, _ = network.apply(params, hidden, (obs[None], resets))
        action = pi.mode() if deterministic else pi.sample(seed=key)
        return action[0], hidden

    return policy


def random_policy(action: ActionSpec) -> PolicyStep:
    def policy(carry, obs, key):
        return action.random(key, obs.shape[0]), carry

    return policy


def make_real_env_evaluator(real_env, network, episodes: int, deterministic: bool, seeds: int = 1):
    """Jitted ``(agent_params, key) -> (returns, lengths)``, each ``[seeds, episodes]``.

    Every seed's agent meets the same start states (one key), so seeds differ by policy only.
    """

    def one(params, key):
        policy = network_policy(network, params, deterministic)
        return run_episodes(real_env, policy, network.initial_hidden(episodes), key, episodes)

    if seeds == 1:
        return jax.jit(lambda p, k: jax.tree.map(lambda x: x[None], one(p, k)))
    return jax.jit(jax.vmap(one, (0, None)))


def evaluate_real_env(params: RealEnvEvalParams, ctx, agent) -> dict:
    """The `evaluate: real_env` stage: each seed's agent zero-shot in the real env on
    ``params.episodes`` episodes, a random policy on the same start states, and the seeds'
    mean returns aggregated with rliable."""
    from powerkit.evaluate.aggregate import aggregate_seeds, iqm

    env = ctx.env
    k_eval = ctx.key
    evaluate = make_real_env_evaluator(env, agent.network, params.episodes, params.deterministic, agent.seeds)
    returns, lengths = (np.asarray(x) for x in jax.device_get(evaluate(agent.params, k_eval)))
    # Same key: the random policy faces the same start states.
    rand = jax.jit(lambda key: run_episodes(env, random_policy(env.action_spec), 0, key, params.episodes))
    random_returns, _ = jax.device_get(rand(k_eval))
    seed_means = returns.mean(1)
    return {
        "env": env.env_id,
        "episodes": params.episodes,
        "seeds": int(returns.shape[0]),
        "deterministic": params.deterministic,
        "return_mean": float(np.mean(returns)),
        "return_std": float(np.std(returns)),
        "return_iqm": iqm(returns),
        "return_min": float(np.min(returns)),
        "return_max": float(np.max(returns)),
        "length_mean": float(np.mean(lengths)),
        "random_return_mean": float(np.mean(random_returns)),
        "seed_return_means": seed_means.tolist(),
        "aggregate": aggregate_seeds(seed_means),
        "returns": returns.tolist(),
    }
