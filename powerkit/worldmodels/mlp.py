"""`world_model: mlp` — an MLP member that predicts Δobs and reward from (obs, action).

Inputs and targets are normalised with statistics of the training split, fixed before
training and stored in each member's params beside the weights, so a saved ensemble is
self-contained. All members of an ensemble share those statistics (they are fitted on the
same split); the grouped routing path relies on that.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from powerkit.data.transitions import Batch
from powerkit.envs.spaces import ActionSpec

ACTIVATIONS = {"swish": jax.nn.swish, "relu": jax.nn.relu, "tanh": jnp.tanh}
STD_FLOOR = 1e-6  # a constant target (CartPole's reward) must not divide by zero


class Normalizer(NamedTuple):
    mean: jax.Array
    std: jax.Array

    def normalize(self, x):
        return (x - self.mean) / self.std

    def denormalize(self, x):
        return x * self.std + self.mean


class MLPParams(NamedTuple):
    """One member's params (or, stacked, an ensemble's: every leaf gains a leading axis)."""

    layers: list[dict[str, jax.Array]]  # each {"w": [in, out], "b": [out]}
    inputs: Normalizer  # over the observation part of the input
    targets: Normalizer  # over [Δobs, reward]


def fit_normalizers(example: Batch) -> tuple[Normalizer, Normalizer]:
    """Means and floored stds of observations and targets over the training split (numpy)."""
    obs = np.asarray(example.obs)
    y = Batch(obs, None, np.asarray(example.reward), np.asarray(example.next_obs)).targets()
    inputs = Normalizer(jnp.asarray(obs.mean(0)), jnp.asarray(np.maximum(obs.std(0), STD_FLOOR)))
    targets = Normalizer(jnp.asarray(y.mean(0)), jnp.asarray(np.maximum(y.std(0), STD_FLOOR)))
    return inputs, targets


@dataclass(frozen=True)
class MLPMember:
    """A ``WorldModelMember``; hashable, so it can close over jitted functions."""

    obs_shape: tuple[int, ...]
    action: ActionSpec
    hidden_sizes: tuple[int, ...]
    activation: str = "swish"

    def __post_init__(self):
        if len(self.obs_shape) != 1:
            raise ValueError(f"world_model: mlp takes vector observations, got shape {list(self.obs_shape)} "
                             "(pixels need a convolutional world model)")

    @property
    def obs_dim(self) -> int:
        return self.obs_shape[0]

    @property
    def in_dim(self) -> int:
        return self.obs_dim + self.action.feature_size

    @property
    def out_dim(self) -> int:
        return self.obs_dim + 1  # Δobs and reward

    @property
    def sizes(self) -> tuple[int, ...]:
        return (self.in_dim, *self.hidden_sizes, self.out_dim)

    # --- the member protocol ------------------------------------------------------------

    def init(self, key: jax.Array, example: Batch) -> MLPParams:
        """LeCun-normal weights (Algorithm 1, line 4), zero biases; normalisers from ``example``."""
        return MLPParams(init_layers(self, key), *fit_normalizers(example))

    def apply(self, params: MLPParams, obs, action):
        out = apply_layers(self, params.layers, features(self, params.inputs, obs, action))
        next_obs, reward = decode(self, params.targets, obs, out)
        return next_obs, reward, {}

    def encode(self, params: MLPParams, batch: Batch) -> tuple[jax.Array, jax.Array]:
        """Features and normalised targets of a whole split, computed once before training:
        ``loss`` then trains on minibatches of these rows (fixed statistics, so exact)."""
        x = features(self, params.inputs, jnp.asarray(batch.obs), jnp.asarray(batch.action))
        y = params.targets.normalize(jnp.asarray(batch.targets()))
        return x, y

    def loss(self, params: MLPParams, rows: tuple[jax.Array, jax.Array]):
        """Normalised L2 (the objective) and the L2 in raw target units (what is reported),
        on rows of ``encode``."""
        x, y = rows
        err = apply_layers(self, params.layers, x) - y
        target_std = jax.lax.stop_gradient(params.targets.std)
        return (err**2).mean(), ((err * target_std) ** 2).mean()

    def predict_routed(self, params: MLPParams, member, obs, action, capacity: int):
        from powerkit.worldmodels.routing import predict_routed

        return predict_routed(self, params, member, obs, action, capacity)

    def to_json(self) -> dict:
        return {"obs_shape": list(self.obs_shape), "action": self.action.to_json(),
                "hidden_sizes": list(self.hidden_sizes), "activation": self.activation}

    @classmethod
    def from_json(cls, d: dict) -> "MLPMember":
        return cls(tuple(d["obs_shape"]), ActionSpec.from_json(d["action"]), tuple(d["hidden_sizes"]), d["activation"])


def init_layers(spec: MLPMember, key: jax.Array) -> list[dict[str, jax.Array]]:
    init = jax.nn.initializers.lecun_normal()
    keys = jax.random.split(key, len(spec.sizes) - 1)
    return [
        {"w": init(k, (n_in, n_out)), "b": jnp.zeros((n_out,))}
        for k, n_in, n_out in zip(keys, spec.sizes[:-1], spec.sizes[1:])
    ]


def features(spec: MLPMember, inputs: Normalizer, obs: jax.Array, action: jax.Array) -> jax.Array:
    """Normalised observation concatenated with the action's features (one-hot, or scaled to [-1, 1])."""
    return jnp.concatenate([inputs.normalize(obs), spec.action.features(action)], -1)


def apply_layers(spec: MLPMember, layers, x: jax.Array) -> jax.Array:
    """One member's network on ``x [..., in_dim]``; output in normalised target units."""
    act = ACTIVATIONS[spec.activation]
    for layer in layers[:-1]:
        x = act(x @ layer["w"] + layer["b"])
    return x @ layers[-1]["w"] + layers[-1]["b"]


def apply_grouped(spec: MLPMember, layers, x: jax.Array) -> jax.Array:
    """All members at once on grouped inputs ``x [M, C, in_dim]``: one batched matmul per layer."""
    act = ACTIVATIONS[spec.activation]
    for layer in layers[:-1]:
        x = act(jnp.einsum("mci,mio->mco", x, layer["w"]) + layer["b"][:, None])
    return jnp.einsum("mci,mio->mco", x, layers[-1]["w"]) + layers[-1]["b"][:, None]


def decode(spec: MLPMember, targets: Normalizer, obs: jax.Array, out: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Network output -> (next_obs, reward)."""
    y = targets.denormalize(out)
    return obs + y[..., : spec.obs_dim], y[..., spec.obs_dim]


def make_mlp_member(params, obs_shape: tuple[int, ...], action: ActionSpec) -> MLPMember:
    return MLPMember(tuple(obs_shape), action, tuple(params.hidden_sizes), params.activation)


def make_mlp_world_model(params, registry=None):
    """The `world_model: mlp` factory."""
    from powerkit.worldmodels.train import EnsembleWorldModel

    return EnsembleWorldModel(params, make_mlp_member, MLPMember.from_json)
