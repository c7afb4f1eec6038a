"""Actor-critic networks for PPO: a GRU one (the POWER agent) and a feed-forward one
(curation policies). Both take ``(hidden, (obs, resets))`` over a time axis and return
``(hidden, pi, value)`` with ``pi`` a distrax distribution over actions — categorical, or a
diagonal Gaussian with state-independent log-stds for continuous actions — so one PPO
implementation drives either network on either kind of env."""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax.linen.initializers import constant, orthogonal

from powerkit.envs.spaces import ActionSpec, ObsScale

ACTIVATIONS = {"tanh": nn.tanh, "relu": nn.relu}


def _dense(features: int, scale: float = np.sqrt(2)) -> nn.Dense:
    return nn.Dense(features, kernel_init=orthogonal(scale), bias_init=constant(0.0))


class ScannedGRU(nn.Module):
    """A GRU scanned over time whose carry is reset to zeros where ``resets`` is set."""

    hidden_size: int

    @functools.partial(
        nn.scan, variable_broadcast="params", in_axes=0, out_axes=0, split_rngs={"params": False}
    )
    @nn.compact
    def __call__(self, carry, inputs):
        x, resets = inputs
        carry = jnp.where(resets[:, None], jnp.zeros_like(carry), carry)
        carry, y = nn.GRUCell(features=self.hidden_size)(carry, x)
        return carry, y


def _policy(module: nn.Module, action: ActionSpec, x: jax.Array):
    head = _dense(action.head_size, 0.01)(x)
    log_std = None if action.discrete else module.param("log_std", constant(0.0), (action.size,))
    return action.distribution(head, log_std)


class RecurrentActorCritic(nn.Module):
    action: ActionSpec
    hidden_size: int = 128
    activation: str = "tanh"
    obs_scale: ObsScale | None = None  # applied to observations first (PPOParams.normalize_obs)

    @nn.compact
    def __call__(self, hidden, inputs):
        obs, resets = inputs  # [T, B, D], [T, B]
        obs = obs if self.obs_scale is None else self.obs_scale(obs)
        act = ACTIVATIONS[self.activation]
        x = act(_dense(self.hidden_size)(obs))
        hidden, x = ScannedGRU(self.hidden_size)(hidden, (x, resets))
        pi = _policy(self, self.action, act(_dense(self.hidden_size)(x)))
        value = _dense(1, 1.0)(act(_dense(self.hidden_size)(x)))
        return hidden, pi, jnp.squeeze(value, -1)

    def initial_hidden(self, batch: int) -> jax.Array:
        return jnp.zeros((batch, self.hidden_size))


class FeedForwardActorCritic(nn.Module):
    action: ActionSpec
    hidden_size: int = 64
    activation: str = "tanh"
    obs_scale: ObsScale | None = None

    @nn.compact
    def __call__(self, hidden, inputs):
        obs, _ = inputs
        obs = obs if self.obs_scale is None else self.obs_scale(obs)
        act = ACTIVATIONS[self.activation]
        pi = act(_dense(self.hidden_size)(obs))
        pi = act(_dense(self.hidden_size)(pi))
        pi = _policy(self, self.action, pi)
        v = act(_dense(self.hidden_size)(obs))
        v = act(_dense(self.hidden_size)(v))
        value = _dense(1, 1.0)(v)
        return hidden, pi, jnp.squeeze(value, -1)

    def initial_hidden(self, batch: int) -> jax.Array:
        # A zero-width carry keeps one code path for both networks.
        return jnp.zeros((batch, 0))


def build_network(cfg, env, registry=None) -> nn.Module:
    """The actor-critic ``cfg.network`` names (a registered ``network`` component: ``mlp``,
    ``gru``, ...) for ``env`` (anything with an ``action_spec`` and an ``obs_scale``: a real
    env, a ``BatchEnv``). ``cfg`` is a PPO params model (hidden_size, activation,
    normalize_obs). The one place an actor-critic is made."""
    if registry is None:
        from powerkit.registry import get_registry

        registry = get_registry()
    cls = registry.get("network", cfg.network).load()
    return cls(action=env.action_spec, hidden_size=cfg.hidden_size, activation=cfg.activation,
               obs_scale=env.obs_scale if cfg.normalize_obs else None)
