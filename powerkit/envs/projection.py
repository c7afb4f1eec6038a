"""Keeping world-model predictions inside the observation space: free env knowledge, like
the termination rules.

A member predicts ``obs + Δ`` unconstrained, while the real envs clip (MountainCar's
position and velocity, Acrobot's velocities) and keep (cos, sin) pairs on the unit circle.
``ObservationProjection`` clips every dimension to the space's finite bounds and puts each
known (cos, sin) pair back on the circle, so a rollout in the models never visits a state
the real env cannot be in. ``world_model.project_observations: false`` turns it off.
``world_model.data_bounds_margin`` also clips to the training data's box (widened), for
spaces with no finite bounds (Brax), where nothing else stops a runaway imagined state.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

# (cos, sin) index pairs of the gymnax observations that hold angles as points on a circle.
CIRCLE_PAIRS: dict[str, tuple[tuple[int, int], ...]] = {
    "Acrobot-v1": ((0, 1), (2, 3)),
    "Pendulum-v1": ((0, 1),),
}
UNBOUNDED = 1e30  # gymnax writes "no bound" as float32's max


@dataclass(frozen=True)
class ObservationProjection:
    """Hashable (it closes over jitted functions). Bounds are flat, one per dimension."""

    shape: tuple[int, ...]  # one observation's shape
    low: tuple[float, ...]
    high: tuple[float, ...]
    circle_pairs: tuple[tuple[int, int], ...] = ()

    @classmethod
    def for_env(cls, env_id: str, observation_space) -> "ObservationProjection":
        shape = tuple(observation_space.shape)
        low = np.broadcast_to(np.asarray(observation_space.low, np.float64), shape).reshape(-1)
        high = np.broadcast_to(np.asarray(observation_space.high, np.float64), shape).reshape(-1)
        low = np.where(np.abs(low) < UNBOUNDED, low, -np.inf)
        high = np.where(np.abs(high) < UNBOUNDED, high, np.inf)
        pairs = CIRCLE_PAIRS.get(env_id, ())
        # A pair is projected onto the circle, not clipped first (clipping one component
        # past ±1 would turn the angle).
        for pair in pairs:
            low[list(pair)], high[list(pair)] = -np.inf, np.inf
        return cls(shape, tuple(map(float, low)), tuple(map(float, high)), pairs)

    def within_data(self, frames: np.ndarray, margin: float) -> "ObservationProjection":
        """These bounds intersected with the box of ``frames`` (observations seen in the data,
        ``[N, *shape]``) widened by ``margin`` × its width on each side."""
        flat = np.asarray(frames, np.float64).reshape(len(frames), -1)
        lo, hi = flat.min(0), flat.max(0)
        widen = margin * (hi - lo)
        low, high = np.maximum(self.low, lo - widen), np.minimum(self.high, hi + widen)
        for pair in self.circle_pairs:  # pairs stay projected onto the circle, not clipped
            low[list(pair)], high[list(pair)] = -np.inf, np.inf
        return ObservationProjection(self.shape, tuple(map(float, low)), tuple(map(float, high)), self.circle_pairs)

    def __call__(self, obs: jax.Array) -> jax.Array:
        batch = obs.shape[: obs.ndim - len(self.shape)]
        flat = obs.reshape(*batch, -1)
        flat = jnp.clip(flat, jnp.asarray(self.low, obs.dtype), jnp.asarray(self.high, obs.dtype))
        for c, s in self.circle_pairs:
            norm = jnp.sqrt(flat[..., c] ** 2 + flat[..., s] ** 2)
            norm = jnp.where(norm > 0, norm, 1.0)  # (0, 0) has no direction: left as it is
            flat = flat.at[..., c].divide(norm).at[..., s].divide(norm)
        return flat.reshape(obs.shape)
