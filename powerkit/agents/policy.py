"""What every agent hands back: a ``Policy`` and its trained params.

The real-env evaluator, the learning-curve monitor, the hold-out monitor and curation
act through ``Policy`` alone, never through a flax network or an algorithm's checkpoint
functions, so an agent of any kind (PPO, behaviour cloning, CQL) is evaluated the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import jax
import jax.numpy as jnp

from powerkit.envs.spaces import ActionSpec

Carry = Any  # a policy's recurrent state for a batch of envs (a GRU's hidden; () for none)


class Policy(Protocol):
    """A batched policy: pure functions, run inside ``jit``.

    ``act`` returns the action as sampled (a Gaussian sample is not clipped: callers step
    an env with ``action_spec.to_env(action)``)."""

    def initial_carry(self, n: int) -> Carry:
        """The carry of ``n`` envs at an episode start."""

    def act(self, params: Any, carry: Carry, obs: jax.Array, key: jax.Array,
            deterministic: bool) -> tuple[jax.Array, Carry]:
        """``obs [n, *obs_shape]`` → ``(action [n, ...], carry)``; ``deterministic``: the mode."""


class ActorCriticPolicy:
    """A ``Policy`` over an actor-critic ``network(hidden, (obs [T, B, ...], resets [T, B]))
    -> (hidden, pi, value)`` (the networks in ``agents/ppo/networks.py``)."""

    def __init__(self, network):
        self.network = network

    def initial_carry(self, n: int) -> Carry:
        return self.network.initial_hidden(n)

    def act(self, params, carry, obs, key, deterministic: bool):
        resets = jnp.zeros((1, obs.shape[0]), bool)
        carry, pi, _ = self.network.apply(params, carry, (obs[None], resets))
        action = pi.mode() if deterministic else pi.sample(seed=key)
        return action[0], carry


class RandomPolicy:
    """Uniformly random actions (the reference every evaluation is compared with)."""

    def __init__(self, action: ActionSpec):
        self.action = action

    def initial_carry(self, n: int) -> Carry:
        return 0

    def act(self, params, carry, obs, key, deterministic: bool = False):
        return self.action.random(key, obs.shape[0]), carry


class ZeroActionPolicy:
    """Zero force on every actuator, always (continuous actions only): the do-nothing
    reference of locomotion, whose return (≈ 0 on HalfCheetah) already beats a random
    policy's control cost, so "moves forward" means beating it, not the random policy."""

    def __init__(self, action: ActionSpec):
        if action.discrete:
            raise ValueError("a zero action is defined for continuous action spaces only")
        self.action = action

    def initial_carry(self, n: int) -> Carry:
        return 0

    def act(self, params, carry, obs, key, deterministic: bool = False):
        return jnp.zeros((obs.shape[0], self.action.size)), carry


@dataclass
class TrainedAgent:
    """An agent stage's output: ``seeds`` trained agents behind one ``policy``.

    With ``seeds > 1`` every leaf of ``params`` has a leading seed axis. ``history`` holds
    one summary per training chunk (or epoch); ``env_steps`` in its last entry, when there,
    is how many env steps the agent trained on.
    """

    policy: Policy
    params: Any
    history: list[dict[str, Any]] = field(default_factory=list)
    seeds: int = 1

    def seed_params(self, i: int) -> Any:
        """The params of seed ``i`` (the params themselves for a single-seed agent)."""
        return self.params if self.seeds == 1 else jax.tree.map(lambda x: x[i], self.params)

    @property
    def env_steps(self) -> int:
        """Steps actually trained (fewer than planned when early stopping ended the run)."""
        return int(self.history[-1].get("env_steps", 0)) if self.history else 0
