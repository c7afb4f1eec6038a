"""One masked episode loop for real envs and world-model members alike."""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from powerkit.agents.policy import Policy
from powerkit.envs.base import FORWARD_VELOCITY, batch_step
from powerkit.envs.spaces import ActionSpec

# reset(keys [E]) -> (obs, state);  step(keys [E], state, action) -> gymnax's six values
ResetFn = Callable[[jax.Array], tuple[jax.Array, Any]]
StepFn = Callable[[jax.Array, Any, jax.Array], tuple]


class Episodes(NamedTuple):
    """Per episode: its return, its length, and its body's mean forward velocity over its
    steps (NaN where the env reports none: gymnax's envs, world models)."""

    returns: Any
    lengths: Any
    forward_velocity: Any


def run_episodes(reset: ResetFn, step: StepFn, action_spec: ActionSpec, max_steps: int, policy: Policy,
                 params: Any, key: jax.Array, episodes: int, deterministic: bool, groups: int = 1) -> Episodes:
    """Returns, lengths and forward velocities (``Episodes``) of ``episodes`` episodes, each
    run to its end (at most ``max_steps``).

    ``groups``: the episodes are that many equal blocks that meet the same start states and
    env keys, block for block (a ``PolicyPanel`` plays one policy per block).

    The envs step together until every episode has ended or ``max_steps`` is reached;
    steps after an episode's end (the env has reset) are masked out of its return. The loop
    stops at the last episode's end instead of running ``max_steps``: a random hopper falls
    in ~20 of its 1000 steps, so evaluating it costs 1/50 of the physics a fixed-length loop
    would (step ``i`` takes the ``i``-th of ``max_steps`` keys either way: same results)."""
    k_reset, k_run = jax.random.split(key)
    per_group = episodes // groups

    def env_keys(k):
        return jnp.tile(jax.random.split(k, per_group), (groups, 1)) if groups > 1 else jax.random.split(k, episodes)

    obs, state = reset(env_keys(k_reset))
    step_keys = jax.random.split(k_run, max_steps)

    reports_velocity = []  # whether the step's info has FORWARD_VELOCITY (known once traced)

    def body(c):
        i, obs, state, carry, alive, ret, length, distance = c
        k_act, k_env = jax.random.split(step_keys[i])
        action, carry = policy.act(params, carry, obs, k_act, deterministic)
        obs, state, reward, terminated, truncated, info = step(env_keys(k_env), state, action_spec.to_env(action))
        velocity = info.get(FORWARD_VELOCITY) if isinstance(info, dict) else None
        reports_velocity.append(velocity is not None)
        ret = ret + reward * alive
        length = length + alive
        distance = distance + (0.0 if velocity is None else velocity) * alive
        alive = alive * (1.0 - (terminated | truncated))
        return i + 1, obs, state, carry, alive, ret, length, distance

    def running(c):
        return (c[0] < max_steps) & jnp.any(c[4] > 0)

    init = (jnp.zeros((), jnp.int32), obs, state, policy.initial_carry(episodes), jnp.ones(episodes),
            jnp.zeros(episodes), jnp.zeros(episodes), jnp.zeros(episodes))
    *_, ret, length, distance = jax.lax.while_loop(running, body, init)
    velocity = distance / jnp.maximum(length, 1.0) if reports_velocity[-1] else jnp.full(episodes, jnp.nan)
    return Episodes(ret, length, velocity)


def real_env_episodes(env, policy: Policy, params: Any, key: jax.Array, episodes: int,
                      deterministic: bool, groups: int = 1) -> Episodes:
    """``run_episodes`` in a real env (an ``Env``: ``reset(key)``, ``step(key, state, action)``)."""
    return run_episodes(jax.vmap(env.reset), batch_step(env), env.action_spec, env.max_steps,
                        policy, params, key, episodes, deterministic, groups)


def host_env_episodes(env, policy: Policy, params: Any, key: jax.Array, episodes: int, deterministic: bool,
                      seeds: int = 1, record: bool = False, groups: int = 1):
    """``run_episodes`` for an env that steps on the host (``host_reset``/``host_step``: a
    pixel env draws its frames between jitted physics steps): ``Episodes`` of
    ``[seeds, episodes]`` arrays. ``params`` are ``seeds`` agents stacked (unstacked when 1, or
    None for a policy without params); every seed meets the same start states and keys, as
    ``make_real_env_evaluator``'s seeds do. The loop stops when every episode has ended.
    ``record``: also the newest frame of the first seed's first episode at every step until
    it ended, ``[T + 1, h, w, 3]`` (a third value). ``groups``: as ``run_episodes``'."""
    k_reset, k_run = jax.random.split(key)

    def env_keys(k):  # every seed's and every group's block of envs on the same keys
        return jnp.tile(jax.random.split(k, episodes // groups), (seeds * groups, 1))

    obs, state = env.host_reset(env_keys(k_reset))
    step_keys = jax.random.split(k_run, env.max_steps)
    if params is None:
        def act(p, c, o, k):
            action, c = policy.act(p, c, o[0], k, deterministic)
            return action[None], c
        carry = policy.initial_carry(episodes)
    else:
        stacked = params if seeds > 1 else jax.tree.map(lambda x: x[None], params)
        act = jax.jit(jax.vmap(lambda p, c, o, k: policy.act(p, c, o, k, deterministic), (0, 0, 0, None)))
        carry = jax.tree.map(lambda x: jnp.stack([x] * seeds), policy.initial_carry(episodes))
        params = stacked
    alive = np.ones((seeds, episodes))
    ret, length, distance = (np.zeros((seeds, episodes)) for _ in range(3))
    reports_velocity = True
    # Copies: a slice of a step's observations is a view that would keep the whole batch
    # alive (every env's stack, every step until the episode ends: 14 GB in a 1,000-step cheetah run).
    frames = [np.array(obs[0][..., -3:])] if record else None
    for i in range(env.max_steps):
        if not alive.any():
            break
        k_act, k_env = jax.random.split(step_keys[i])
        action, carry = act(params, carry, obs.reshape(seeds, episodes, *obs.shape[1:]), k_act)
        action = env.action_spec.to_env(action.reshape(seeds * episodes, *action.shape[2:]))
        obs, state, reward, terminated, truncated, info = env.host_step(env_keys(k_env), state, action)
        reward = np.asarray(reward).reshape(seeds, episodes)
        done = np.asarray(terminated | truncated).reshape(seeds, episodes)
        ret += reward * alive
        length += alive
        if FORWARD_VELOCITY in info:
            distance += np.asarray(info[FORWARD_VELOCITY]).reshape(seeds, episodes) * alive
        else:
            reports_velocity = False
        if record and alive[0, 0]:
            frames.append(np.array(obs[0][..., -3:]))  # after a reset this is the new episode's: stop
        alive = alive * (1.0 - done)
    velocity = distance / np.maximum(length, 1.0) if reports_velocity else np.full_like(ret, np.nan)
    result = Episodes(ret, length, velocity)
    return (result, np.stack(frames)) if record else result
