"""An ensemble of MLP world models as one stacked pytree.

Every leaf of ``EnsembleParams.layers`` has a leading member axis of size M. Training
vmaps over it; stepping gathers or groups by member. Inputs and targets are normalised
with statistics stored beside the weights, so a saved ensemble is self-contained.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from powerkit.envs.spaces import ActionSpec

ACTIVATIONS = {"swish": jax.nn.swish, "relu": jax.nn.relu, "tanh": jnp.tanh}


class Normalizer(NamedTuple):
    mean: jax.Array
    std: jax.Array

    def normalize(self, x):
        return (x - self.mean) / self.std

    def denormalize(self, x):
        return x * self.std + self.mean


class EnsembleParams(NamedTuple):
    layers: list[dict[str, jax.Array]]  # each {"w": [M, in, out], "b": [M, out]}
    inputs: Normalizer  # over the observation part of the input
    targets: Normalizer  # over [Δobs, reward]


@dataclass(frozen=True)
class MLPSpec:
    """Static shape of one member: hashable, so it can close over jitted functions."""

    obs_dim: int
    action: ActionSpec
    hidden_sizes: tuple[int, ...]
    activation: str = "swish"

    @property
    def in_dim(self) -> int:
        return self.obs_dim + self.action.feature_size

    @property
    def out_dim(self) -> int:
        return self.obs_dim + 1  # Δobs and reward

    @property
    def sizes(self) -> tuple[int, ...]:
        return (self.in_dim, *self.hidden_sizes, self.out_dim)


def init_member(spec: MLPSpec, key: jax.Array) -> list[dict[str, jax.Array]]:
    """LeCun-normal weights (Algorithm 1, line 4), zero biases."""
    init = jax.nn.initializers.lecun_normal()
    keys = jax.random.split(key, len(spec.sizes) - 1)
    return [
        {"w": init(k, (n_in, n_out)), "b": jnp.zeros((n_out,))}
        for k, n_in, n_out in zip(keys, spec.sizes[:-1], spec.sizes[1:])
    ]


def init_layers(spec: MLPSpec, keys: jax.Array) -> list[dict[str, jax.Array]]:
    """One member per key, stacked along a leading axis."""
    return jax.vmap(lambda k: init_member(spec, k))(keys)


def features(spec: MLPSpec, inputs: Normalizer, obs: jax.Array, action: jax.Array) -> jax.Array:
    """Normalised observation concatenated with the action's features (one-hot, or scaled to [-1, 1])."""
    return jnp.concatenate([inputs.normalize(obs), spec.action.features(action)], -1)


def apply_member(spec: MLPSpec, layers, x: jax.Array) -> jax.Array:
    """One member's network on ``x [..., in_dim]``; output in normalised target units."""
    act = ACTIVATIONS[spec.activation]
    for layer in layers[:-1]:
        x = act(x @ layer["w"] + layer["b"])
    return x @ layers[-1]["w"] + layers[-1]["b"]


def apply_grouped(spec: MLPSpec, layers, x: jax.Array) -> jax.Array:
    """All members at once on grouped inputs ``x [M, C, in_dim]``: one batched matmul per layer."""
    act = ACTIVATIONS[spec.activation]
    for layer in layers[:-1]:
        x = act(jnp.einsum("mci,mio->mco", x, layer["w"]) + layer["b"][:, None])
    return jnp.einsum("mci,mio->mco", x, layers[-1]["w"]) + layers[-1]["b"][:, None]


def decode(spec: MLPSpec, targets: Normalizer, obs: jax.Array, out: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Network output -> (next_obs, reward)."""
    y = targets.denormalize(out)
    return obs + y[..., : spec.obs_dim], y[..., spec.obs_dim]


def predict_member(spec: MLPSpec, params: EnsembleParams, member: jax.Array, obs, action):
    """Next observation and reward from one member (gathers that member's weights)."""
    layers = jax.tree.map(lambda p: p[member], params.layers)
    out = apply_member(spec, layers, features(spec, params.inputs, obs, action))
    return decode(spec, params.targets, obs, out)


def num_members(params: EnsembleParams) -> int:
    return int(params.layers[0]["w"].shape[0])
