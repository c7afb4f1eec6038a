"""Actor-critic networks for PPO: a GRU one (the POWER agent) and a feed-forward one
(curation policies). Both take ``(hidden, (obs, resets))`` over a time axis and return
``(hidden, pi, value)`` with ``pi`` a distrax distribution over actions — categorical, or a
diagonal Gaussian with state-independent log-stds for continuous actions — so one PPO
implementation drives either network on either kind of env."""

from __future__ import annotations

from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax.linen.initializers import constant, lecun_normal, orthogonal, zeros_init

from powerkit.agents.ppo.gru import gru_scan
from powerkit.envs.spaces import ActionSpec, ObsScale
from powerkit.errors import PowerkitError
from powerkit.layers import Conv

ACTIVATIONS = {"tanh": nn.tanh, "relu": nn.relu}


def _dense(features: int, scale: float = np.sqrt(2)) -> nn.Dense:
    return nn.Dense(features, kernel_init=orthogonal(scale), bias_init=constant(0.0))


class _Weight(nn.Module):
    """One gate's kernel (and bias), declared exactly as ``nn.Dense`` declares them."""

    features: int
    use_bias: bool
    kernel_init: Callable

    @nn.compact
    def __call__(self, in_features: int):
        kernel = self.param("kernel", self.kernel_init, (in_features, self.features))
        bias = self.param("bias", zeros_init(), (self.features,)) if self.use_bias else None
        return kernel, bias


class _GRUWeights(nn.Module):
    """The six gate weights of ``nn.GRUCell`` under its names and initializers (so a
    parameter tree, its initial values from a key, and saved agents are the same), joined
    into one input and one recurrent matrix."""

    features: int

    @nn.compact
    def __call__(self, in_features: int):
        size = self.features
        inputs = [_Weight(size, True, lecun_normal(), name=n)(in_features) for n in ("ir", "iz", "in")]
        hidden = [_Weight(size, n == "hn", orthogonal(), name=n)(size) for n in ("hr", "hz", "hn")]
        w_in = jnp.concatenate([k for k, _ in inputs], axis=1)
        b_in = jnp.concatenate([b for _, b in inputs])
        w_hidden = jnp.concatenate([k for k, _ in hidden], axis=1)
        return w_in, b_in, w_hidden, hidden[2][1]


class ScannedGRU(nn.Module):
    """``nn.GRUCell``'s GRU (the same parameters and math) scanned over time, its carry reset
    to zeros where ``resets`` is set.

    The input side of every gate is one matmul over all time steps before the scan; the
    recurrence runs one ``[B, H] x [H, 3H]`` matmul per step instead of three (six with the
    inputs) and has a hand-written backward pass (``gru.gru_scan``): on XLA:CPU a step of a
    small GRU costs per operation, not per flop (docs/performance.md).
    """

    hidden_size: int

    @nn.compact
    def __call__(self, carry, inputs):
        x, resets = inputs  # [T, B, D], [T, B]
        w_in, b_in, w_hidden, b_hn = _GRUWeights(self.hidden_size, name="GRUCell_0")(x.shape[-1])
        return gru_scan(x @ w_in + b_in, carry, resets, w_hidden, b_hn)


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
        return _recurrent_heads(self, hidden, obs, resets)

    def initial_hidden(self, batch: int) -> jax.Array:
        return jnp.zeros((batch, self.hidden_size))


def _recurrent_heads(module: nn.Module, hidden, x: jax.Array, resets: jax.Array):
    """A dense layer, the GRU and the policy and value heads, inside ``module``'s compact
    ``__call__`` (so the parameter names are the module's own, as before this was shared)."""
    act = ACTIVATIONS[module.activation]
    x = act(_dense(module.hidden_size)(x))
    hidden, x = ScannedGRU(module.hidden_size)(hidden, (x, resets))
    pi = _policy(module, module.action, act(_dense(module.hidden_size)(x)))
    value = _dense(1, 1.0)(act(_dense(module.hidden_size)(x)))
    return hidden, pi, jnp.squeeze(value, -1)


class ConvRecurrentActorCritic(nn.Module):
    """The GRU actor-critic over frames: ARLBench's convolutional torso (Becktepe et al.,
    2024: 32@8x8/4, 64@4x4/2, 64@3x3/1, a 512-unit layer) before the same GRU and heads.
    Observations are ``[T, B, H, W, C]`` frames (stacked on C), 0..255 as the env draws them."""

    action: ActionSpec
    hidden_size: int = 128
    activation: str = "tanh"
    obs_scale: ObsScale | None = None  # unused: frames are scaled to [0, 1]
    newest_frame_only: bool = False  # the torso sees the stack's last RGB frame, not all of it
    torso_channels: tuple[int, int, int] = (32, 64, 64)
    torso_dense: int = 512

    @nn.compact
    def __call__(self, hidden, inputs):
        obs, resets = inputs  # [T, B, H, W, C], [T, B]
        if self.newest_frame_only:
            obs = obs[..., -3:]
        lead = obs.shape[:2]
        x = jnp.asarray(obs, jnp.float32).reshape(-1, *obs.shape[2:]) / 255.0
        for features, kernel, stride in zip(self.torso_channels, (8, 4, 3), (4, 2, 1)):
            x = nn.relu(Conv(features, (kernel, kernel), strides=(stride, stride), padding="VALID",
                             kernel_init=orthogonal(np.sqrt(2)))(x))
        x = nn.relu(_dense(self.torso_dense)(x.reshape(x.shape[0], -1))).reshape(*lead, self.torso_dense)
        return _recurrent_heads(self, hidden, x, resets)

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
    from powerkit.config import FRAME_NETWORKS

    pixels = len(getattr(env, "obs_shape", ())) == 3
    if pixels != (cfg.network in FRAME_NETWORKS):
        raise PowerkitError(
            f"agent.params.network: {cfg.network!r} on observations of shape {list(env.obs_shape)}: frames need "
            "network: conv_gru, vectors a dense network (gru, mlp)")
    cls = registry.get("network", cfg.network).load()
    frames = {"newest_frame_only": getattr(cfg, "frames_seen", "stack") == "newest",
              "torso_channels": tuple(getattr(cfg, "torso_channels", (32, 64, 64))),
              "torso_dense": getattr(cfg, "torso_dense", 512)} if pixels else {}
    return cls(action=env.action_spec, hidden_size=cfg.hidden_size, activation=cfg.activation,
               obs_scale=env.obs_scale if cfg.normalize_obs else None, **frames)
