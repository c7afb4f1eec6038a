"""A convolutional world-model member that steps a latent state, not its own pixels
(``world_model: conv_latent``).

``world_model: conv`` re-encodes its own predicted frames at every imagined step; its
frames blur within ~5 steps and are noise by ~50, and its reward head then pays for noise
(docs/results.md, the visual world model). This member encodes a real stack of frames
*once*, into a latent state ``s``, and from there steps ``s`` itself:

    s_0 = encode(frames)                   the conv encoder of ``world_model: conv``, then
                                           a dense layer to ``latent_size`` (tanh: bounded,
                                           so 1,000 steps cannot run away)
    z = MLP([s_t, a_t])                    the same fully connected dynamics
    s_{t+1} = tanh(Dense(z)),  r_t = reward_head(z)      (reward_input: transition)
                              or reward_head(s_{t+1})     (reward_input: next_latent)
    frame_{t+1} = decode(s_{t+1})          the same decoder, to the whole frame (a sigmoid
                                           around the mean frame of the data)

The agent still sees frames: the decoded frames, stacked as the real env stacks them. It
trains on windows of ``horizon`` chained rows (``windows.py``): from the window's first real
stack it steps ``horizon`` times on the recorded actions, and every step's decoded frame
(pixel MSE on [0, 1]) and reward (normalised MSE) are in the loss, plus a consistency term
that pulls each stepped latent towards the encoding of the real stack it should match
(gradients stopped on the target): a latent that stays where real frames would put it.
PlaNet's deterministic path and TD-MPC's latent consistency are the pattern; a 1-step
window is ``world_model: conv`` with a latent in the middle.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from powerkit.data.transitions import Batch
from powerkit.envs.spaces import ActionSpec
from powerkit.errors import PowerkitError
from powerkit.worldmodels.conv import FrameMemberShape, check_frame_shape, decode_frame, encode_frames
from powerkit.worldmodels.mlp import STD_FLOOR, Normalizer
from powerkit.worldmodels.windows import WindowBatch


class LatentEncoder(nn.Module):
    """Frames ``[B, H, W, 3k]`` in [0, 1] -> latent ``[B, D]`` in (-1, 1)."""

    channels: tuple[int, ...]
    latent_size: int

    @nn.compact
    def __call__(self, frames: jax.Array) -> jax.Array:
        x = encode_frames(frames, self.channels)
        return jnp.tanh(nn.Dense(self.latent_size)(x.reshape(x.shape[0], -1)))


class LatentDynamics(nn.Module):
    """(latent ``[B, D]``, action features ``[B, A]``) -> (next latent ``[B, D]``, normalised reward ``[B]``)."""

    hidden: tuple[int, ...]
    reward_hidden: int
    latent_size: int
    reward_input: str = "transition"  # or "next_latent": the head reads the stepped latent alone

    @nn.compact
    def __call__(self, latent: jax.Array, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        z = jnp.concatenate([latent, action], -1)
        for width in self.hidden:
            z = nn.relu(nn.Dense(width)(z))

        def reward_head(x):
            return nn.Dense(1)(nn.relu(nn.Dense(self.reward_hidden)(x)))[..., 0]

        if self.reward_input == "next_latent":
            next_latent = jnp.tanh(nn.Dense(self.latent_size)(z))
            return next_latent, reward_head(next_latent)
        # Layers made in this order so that members saved before reward_input existed load.
        reward = reward_head(z)
        return jnp.tanh(nn.Dense(self.latent_size)(z)), reward


class LatentDecoder(nn.Module):
    """Latent ``[B, D]`` and the mean frame's logits ``[H, W, 3]`` -> the frame ``[B, H, W, 3]``
    in [0, 1]: the decoder says how a frame differs from the mean one (most of a frame is
    the same background), as ``world_model: conv`` says how it differs from the last."""

    frame_hw: tuple[int, int]
    channels: int
    decoder: str

    @nn.compact
    def __call__(self, latent: jax.Array, mean_logits: jax.Array) -> jax.Array:
        h, w = self.frame_hw[0] // 8, self.frame_hw[1] // 8
        return jax.nn.sigmoid(decode_frame(latent, h, w, self.channels, self.decoder) + mean_logits)


class LatentConvParams(NamedTuple):
    encoder: Any
    dynamics: Any
    decoder: Any
    reward: Normalizer  # scalar mean/std of the training split's rewards
    mean_logits: jax.Array  # [H, W, 3] logits of the mean frame of the rows init saw (fixed)


REWARD_INPUTS = ("transition", "next_latent")
MEAN_FRAME_CLIP = 0.02  # the mean frame's values kept inside [c, 1 - c]: finite logits


@dataclass(frozen=True)
class LatentConvMember(FrameMemberShape):
    """A ``WorldModelMember`` over stacks of frames that carries a latent state; hashable."""

    latent_size: int = 256
    horizon: int = 8  # chained rows per training window
    consistency: float = 1.0  # weight of the latent consistency term
    reward_input: str = "transition"  # what the reward head reads (params.reward_input)

    def __post_init__(self):
        super().__post_init__()
        if self.latent_size < 1 or self.horizon < 1:
            raise PowerkitError("world_model.params: latent_size and horizon must be at least 1")
        if self.reward_input not in REWARD_INPUTS:
            raise PowerkitError(f"world_model.params.reward_input: {self.reward_input!r} is not one of "
                                f"{', '.join(REWARD_INPUTS)}")

    @property
    def encoder_net(self) -> LatentEncoder:
        return LatentEncoder(tuple(self.encoder_channels), self.latent_size)

    @property
    def dynamics_net(self) -> LatentDynamics:
        return LatentDynamics(tuple(self.dynamics_hidden), self.reward_hidden, self.latent_size, self.reward_input)

    @property
    def decoder_net(self) -> LatentDecoder:
        return LatentDecoder(tuple(self.obs_shape[:2]), self.decoder_channels, self.decoder)

    # --- the member protocol ------------------------------------------------------------

    def init(self, key: jax.Array, example: Batch) -> LatentConvParams:
        reward = np.asarray(example.reward, np.float64)
        stats = Normalizer(jnp.asarray(reward.mean(), jnp.float32),
                           jnp.asarray(max(reward.std(), STD_FLOOR), jnp.float32))
        mean = np.clip(np.asarray(example.next_obs, np.float64)[..., -3:].mean(0) / 255.0,
                       MEAN_FRAME_CLIP, 1 - MEAN_FRAME_CLIP)
        mean_logits = jnp.asarray(np.log(mean / (1 - mean)), jnp.float32)
        k_enc, k_dyn, k_dec = jax.random.split(key, 3)
        latent = jnp.zeros((1, self.latent_size), jnp.float32)
        action = self.action.features(jnp.asarray(np.asarray(example.action)[:1]))
        return LatentConvParams(self.encoder_net.init(k_enc, jnp.zeros((1, *self.obs_shape), jnp.float32)),
                                self.dynamics_net.init(k_dyn, latent, action),
                                self.decoder_net.init(k_dec, latent, mean_logits), stats, mean_logits)

    def decode(self, params: LatentConvParams, latent: jax.Array) -> jax.Array:
        """Latents ``[B, D]`` -> frames ``[B, H, W, 3]`` in [0, 1]."""
        return self.decoder_net.apply(params.decoder, latent, params.mean_logits)

    def latent_of(self, params: LatentConvParams, obs: jax.Array) -> jax.Array:
        """The latent of real stacks ``obs [B, H, W, 3k]`` (0..255), or of one stack."""
        single = obs.ndim == 3
        frames = jnp.asarray(obs if not single else obs[None], jnp.float32) / 255.0
        latent = self.encoder_net.apply(params.encoder, frames)
        return latent[0] if single else latent

    def apply_latent(self, params: LatentConvParams, latent: jax.Array, obs: jax.Array, action: jax.Array):
        """One imagined step: ``(next_obs, reward, next_latent)``; ``next_obs`` is ``obs``'s
        stack moved on by the decoded frame (0..255, float32): what the agent sees."""
        single = obs.ndim == 3
        if single:
            latent, obs, action = latent[None], obs[None], action[None]
        next_latent, reward = self.dynamics_net.apply(params.dynamics, latent, self.action.features(action))
        frame = self.decode(params, next_latent)
        next_obs = jnp.concatenate([jnp.asarray(obs[..., 3:], jnp.float32), frame * 255.0], -1)
        reward = params.reward.denormalize(reward)
        if single:
            return next_obs[0], reward[0], next_latent[0]
        return next_obs, reward, next_latent

    def apply(self, params: LatentConvParams, obs: jax.Array, action: jax.Array):
        next_obs, reward, _ = self.apply_latent(params, self.latent_of(params, obs), obs, action)
        return next_obs, reward, {}

    def loss(self, params: LatentConvParams, batch: WindowBatch):
        """Over windows ``[B, T]``: the decoded frames' pixel MSE on [0, 1] + the normalised
        reward MSE + ``consistency`` x the latent consistency MSE, each a mean over the
        window's real steps (the objective); the pixel MSE alone is what results.json reports."""
        mask = jnp.asarray(batch.mask, jnp.float32)  # [B, T]
        steps = jnp.maximum(mask.sum(), 1.0)
        latent = self.encoder_net.apply(params.encoder, jnp.asarray(batch.obs, jnp.float32) / 255.0)
        actions = jnp.swapaxes(self.action.features(jnp.asarray(batch.action)), 0, 1)  # [T, B, A]

        def step(s, a):
            s, r = self.dynamics_net.apply(params.dynamics, s, a)
            return s, (s, r)

        _, (latents, reward) = jax.lax.scan(step, latent, actions)  # [T, B, D], [T, B]
        t, b = latents.shape[:2]
        frames = self.decode(params, latents.reshape(t * b, -1)).reshape(t, b, *self.obs_shape[:2], 3)
        next_stacks = jnp.swapaxes(jnp.asarray(batch.next_obs, jnp.float32) / 255.0, 0, 1)  # [T, B, H, W, 3k]
        mask_tb = mask.T
        pixel = (((frames - next_stacks[..., -3:]) ** 2).mean((2, 3, 4)) * mask_tb).sum() / steps
        reward_err = params.reward.normalize(jnp.asarray(batch.reward, jnp.float32)).T - reward
        reward_loss = ((reward_err**2) * mask_tb).sum() / steps
        target = jax.lax.stop_gradient(
            self.encoder_net.apply(params.encoder, next_stacks.reshape(t * b, *self.obs_shape)).reshape(t, b, -1))
        consistency = (((latents - target) ** 2).mean(-1) * mask_tb).sum() / steps
        return pixel + reward_loss + self.consistency * consistency, pixel

    def to_json(self) -> dict:
        return {**self.shape_json(), "latent_size": self.latent_size, "horizon": self.horizon,
                "consistency": self.consistency, "reward_input": self.reward_input}

    @classmethod
    def from_json(cls, d: dict) -> LatentConvMember:
        return cls(**cls.shape_from_json(d), latent_size=d["latent_size"], horizon=d["horizon"],
                   consistency=d["consistency"], reward_input=d.get("reward_input", "transition"))


def make_latent_member(params, obs_shape: tuple[int, ...], action: ActionSpec) -> LatentConvMember:
    check_frame_shape(tuple(obs_shape))
    return LatentConvMember(tuple(obs_shape), action, tuple(params.encoder_channels), tuple(params.dynamics_hidden),
                            params.decoder_channels, params.reward_hidden, params.decoder,
                            latent_size=params.latent_size, horizon=params.horizon, consistency=params.consistency,
                            reward_input=params.reward_input)


def make_latent_world_model(params, registry=None):
    """The `world_model: conv_latent` factory."""
    from powerkit.worldmodels.train import EnsembleWorldModel

    return EnsembleWorldModel(params, make_latent_member, LatentConvMember.from_json)
