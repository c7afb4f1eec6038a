"""A linear world-model member as a powerkit `world_model` plugin.

``[Δobs, reward] = [obs, action features] @ W + b``, fitted by L2 on the dataset. Inputs
are whitened with the training split's statistics so one learning rate suits every env.
"""

from __future__ import annotations

from dataclasses import dataclass

from pydantic import Field

from powerkit.hookspecs import hookimpl
from powerkit.worldmodels.params import EnsembleTrainingParams


class LinearWorldModelParams(EnsembleTrainingParams):
    lr: float = Field(1e-2, gt=0, description="Adam learning rate.")
    max_steps: int = Field(5_000, ge=1, description="Cap on each member's gradient steps (a linear fit converges fast).")


@dataclass(frozen=True)
class LinearMember:
    obs_shape: tuple[int, ...]
    action: object  # powerkit.envs.spaces.ActionSpec

    def _features(self, params, obs, action):
        import jax.numpy as jnp

        return jnp.concatenate([(obs - params["mean"]) / params["std"], self.action.features(action)], -1)

    def init(self, key, example):
        import jax
        import jax.numpy as jnp
        import numpy as np

        obs = np.asarray(example.obs)
        d_in, d_out = obs.shape[1] + self.action.feature_size, obs.shape[1] + 1
        return {"w": jax.random.normal(key, (d_in, d_out)) * 0.01, "b": jnp.zeros(d_out),
                "mean": jnp.asarray(obs.mean(0)), "std": jnp.asarray(np.maximum(obs.std(0), 1e-6))}

    def apply(self, params, obs, action):
        out = self._features(params, obs, action) @ params["w"] + params["b"]
        return obs + out[..., :-1], out[..., -1], {}

    def loss(self, params, batch):
        import jax
        import jax.numpy as jnp

        stats = jax.lax.stop_gradient({"mean": params["mean"], "std": params["std"]})
        pred = self._features({**params, **stats}, batch.obs, batch.action) @ params["w"] + params["b"]
        target = jnp.concatenate([batch.next_obs - batch.obs, batch.reward[:, None]], -1)
        loss = ((pred - target) ** 2).mean()
        return loss, loss

    def to_json(self) -> dict:
        return {"obs_shape": list(self.obs_shape), "action": self.action.to_json()}

    @classmethod
    def from_json(cls, d: dict) -> "LinearMember":
        from powerkit.envs.spaces import ActionSpec

        return cls(tuple(d["obs_shape"]), ActionSpec.from_json(d["action"]))


def make_linear_world_model(params: LinearWorldModelParams):
    from powerkit.worldmodels.train import EnsembleWorldModel

    return EnsembleWorldModel(params, lambda p, obs_shape, action: LinearMember(tuple(obs_shape), action),
                              LinearMember.from_json)


@hookimpl
def powerkit_register(registry) -> None:
    registry.add("world_model", "linear", params=LinearWorldModelParams, factory=make_linear_world_model,
                 description="A linear member: [Δobs, reward] affine in (obs, action); the gather path.")
