"""What an action is, in one place: discrete (CartPole, Acrobot, MountainCar) or a box of
continuous torques (Pendulum).

The policy head, its distribution, the random reference policy, the world model's action
features and the clipping before a step all ask the ``ActionSpec`` instead of branching on
the env themselves.
"""

from __future__ import annotations

from dataclasses import dataclass

import distrax
import jax
import jax.numpy as jnp
import numpy as np


def _flat_bounds(space, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """A gymnax Box's low and high, broadcast to its shape and flattened (float64)."""
    low = np.broadcast_to(np.asarray(space.low, np.float64), shape).reshape(-1)
    high = np.broadcast_to(np.asarray(space.high, np.float64), shape).reshape(-1)
    return low, high


@dataclass(frozen=True)
class ActionSpec:
    """Hashable (it closes over jitted functions and sits in flax module attributes)."""

    discrete: bool
    size: int  # number of actions (discrete) or action dimensions (continuous)
    low: tuple[float, ...] = ()
    high: tuple[float, ...] = ()

    @classmethod
    def from_gymnax(cls, space) -> "ActionSpec":
        if hasattr(space, "n"):
            return cls(discrete=True, size=int(space.n))
        low, high = _flat_bounds(space, tuple(space.shape) or (1,))
        return cls(discrete=False, size=low.size, low=tuple(map(float, low)), high=tuple(map(float, high)))

    @property
    def head_size(self) -> int:
        """Policy-head outputs: logits, or the Gaussian's means (log-stds are a parameter)."""
        return self.size

    @property
    def feature_size(self) -> int:
        """Width of the action part of a world model's input."""
        return self.size

    def distribution(self, head: jax.Array, log_std: jax.Array | None = None) -> distrax.Distribution:
        if self.discrete:
            return distrax.Categorical(logits=head)
        return distrax.MultivariateNormalDiag(head, jnp.exp(jnp.broadcast_to(log_std, head.shape)))

    def mode(self, head: jax.Array) -> jax.Array:
        return jnp.argmax(head, -1) if self.discrete else head

    def to_env(self, action: jax.Array) -> jax.Array:
        """What the env is stepped with: a sampled Gaussian action clipped to the box."""
        if self.discrete:
            return action
        return jnp.clip(action, jnp.asarray(self.low), jnp.asarray(self.high))

    def random(self, key: jax.Array, batch: int) -> jax.Array:
        """A uniformly random action per env (the reference policy)."""
        if self.discrete:
            return jax.random.randint(key, (batch,), 0, self.size)
        return jax.random.uniform(key, (batch, self.size), minval=jnp.asarray(self.low), maxval=jnp.asarray(self.high))

    def features(self, action: jax.Array) -> jax.Array:
        """One-hot for discrete actions; the clipped action scaled to [-1, 1] otherwise."""
        if self.discrete:
            return jax.nn.one_hot(action, self.size)
        low, high = jnp.asarray(self.low), jnp.asarray(self.high)
        action = jnp.clip(action, low, high)  # [..., size]
        return (action - (low + high) / 2) / ((high - low) / 2)

    def storage(self, action: np.ndarray) -> np.ndarray:
        """The dtype and shape datasets keep: int32 [N], or float32 [N, size]."""
        if self.discrete:
            return np.asarray(action).astype(np.int32).reshape(-1)
        return np.asarray(action, np.float32).reshape(-1, self.size)

    def to_json(self) -> dict:
        return {"discrete": self.discrete, "size": self.size, "low": list(self.low), "high": list(self.high)}

    @classmethod
    def from_json(cls, d: dict) -> "ActionSpec":
        return cls(bool(d["discrete"]), int(d["size"]), tuple(d.get("low", ())), tuple(d.get("high", ())))


@dataclass(frozen=True)
class ObsScale:
    """An affine map of observations to [-1, 1] from the observation space's finite bounds.

    Dimensions without finite bounds (CartPole's velocities) pass unchanged. The map is a
    property of the env, not learned: real and world-model envs share one observation
    space, so an agent trained in the models sees the real env's observations alike.
    """

    offset: tuple[float, ...]
    scale: tuple[float, ...]

    @classmethod
    def from_gymnax(cls, space) -> "ObsScale":
        low, high = _flat_bounds(space, tuple(space.shape))
        # float32's max stands in for "unbounded" in gymnax spaces (CartPole); inf and NaN fail too.
        bounded = (high > low) & (np.maximum(np.abs(low), np.abs(high)) < 1e30)
        offset = np.where(bounded, (low + high) / 2, 0.0)
        scale = 2.0 / np.where(bounded, high - low, 2.0)
        return cls(tuple(map(float, offset)), tuple(map(float, scale)))

    def __call__(self, obs: jax.Array) -> jax.Array:
        return (obs - jnp.asarray(self.offset, obs.dtype)) * jnp.asarray(self.scale, obs.dtype)
