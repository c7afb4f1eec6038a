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


@dataclass(frozen=True)
class PanelBlock:
    """One policy of a ``PolicyPanel``: ``seeds`` agents stacked on a leading params axis
    (``None``: a policy without params, e.g. the random one), greedy or sampling."""

    policy: Policy
    seeds: int | None
    deterministic: bool

    @property
    def runs(self) -> int:
        return self.seeds or 1


class PolicyPanel:
    """Several policies in one batch, each acting on its own block of ``episodes`` envs (a
    seeded block: ``seeds`` blocks, one per agent), so that one compiled program plays them
    all. An evaluation plays the agent greedy and sampling beside the random and the
    zero-action policy: on a CPU each Brax program takes 15–60 s to compile, one is enough.

    ``params`` and the carry are tuples, one entry per block; every block gets the same key,
    so on the same start states (``run_episodes(groups=panel.runs)``) each plays exactly as
    it would alone. ``act``'s own ``deterministic`` is ignored: each block has its own."""

    def __init__(self, blocks: list[PanelBlock], episodes: int):
        self.blocks, self.episodes = tuple(blocks), episodes

    @property
    def runs(self) -> int:
        """How many blocks of ``episodes`` envs the panel plays (a seeded block counts its seeds)."""
        return sum(b.runs for b in self.blocks)

    def initial_carry(self, n: int) -> Carry:
        assert n == self.runs * self.episodes, (n, self.runs, self.episodes)
        carries = []
        for b in self.blocks:
            carry = b.policy.initial_carry(self.episodes)
            carries.append(carry if b.seeds is None else jax.tree.map(lambda x: jnp.stack([x] * b.seeds), carry))
        return tuple(carries)

    def act(self, params, carry, obs, key, deterministic: bool = False):
        actions, carries, start = [], [], 0
        for b, p, c in zip(self.blocks, params, carry):
            n = b.runs * self.episodes
            o = obs[start:start + n]
            start += n
            if b.seeds is None:
                a, c = b.policy.act(p, c, o, key, b.deterministic)
            else:
                a, c = jax.vmap(lambda pp, cc, oo, b=b: b.policy.act(pp, cc, oo, key, b.deterministic))(
                    p, c, o.reshape(b.seeds, self.episodes, *o.shape[1:]))
                a = a.reshape(n, *a.shape[2:])
            actions.append(a)
            carries.append(c)
        return jnp.concatenate(actions), tuple(carries)

    def split(self, values) -> list:
        """``[runs * episodes, ...]`` → one ``[runs, episodes, ...]`` array per block."""
        out, start = [], 0
        for b in self.blocks:
            n = b.runs * self.episodes
            out.append(values[start:start + n].reshape(b.runs, self.episodes, *values.shape[1:]))
            start += n
        return out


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
