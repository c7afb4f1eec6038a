"""A convolutional world-model member over pixels (paper §4.2, Table 6): an encoder of the
last k frames, the same fully connected dynamics as the MLP, a decoder back to the next
frame and a reward head.

Observations are stacks of the last ``k`` RGB frames, channels last and concatenated
(``[H, W, 3k]``, values 0..255 as the env's uint8 frames); ``apply`` returns the next
stack: the last ``k - 1`` frames moved on and the predicted frame appended, in the same
0..255 units (float32), so an imagined episode feeds its own predictions back as a real
one feeds frames. The decoder predicts the *change* from the last frame (most of a frame
stays as it was), in [0, 1] units; the loss is the pixel MSE of the next frame on [0, 1]
frames (what Table 3 reports for cheetah-run) plus the normalised reward MSE.

Two decoders, both upsampling 8x in two steps of 4 and 2 (Table 6's strides):
``transposed`` (Table 6's transposed convolutions) and ``subpixel`` (a convolution to
``s² · c`` channels, then depth-to-space by ``s``), which computes the same resolution
for far less work at the high resolutions on a CPU (benchmarks/visual_world_model.py).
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
from powerkit.layers import Conv
from powerkit.worldmodels.mlp import STD_FLOOR, Normalizer

ENCODER_STRIDES = 3  # three stride-2 convolutions: H/8
DECODER_STRIDES = (4, 2)  # Table 6: 8x back to the frame


def _depth_to_space(x: jax.Array, s: int) -> jax.Array:
    """``[..., h, w, s·s·c]`` -> ``[..., h·s, w·s, c]``."""
    *lead, h, w, c = x.shape
    x = x.reshape(*lead, h, w, s, s, c // (s * s))
    x = jnp.moveaxis(x, -3, -4)  # [..., h, s, w, s, c]
    return x.reshape(*lead, h * s, w * s, c // (s * s))


def encode_frames(x: jax.Array, channels: tuple[int, ...]) -> jax.Array:
    """The encoder's 3x3 stride-2 convolutions (call inside a compact module): ``[B, H, W, C]``
    -> ``[B, H/8, W/8, channels[-1]]``."""
    for c in channels:
        x = nn.relu(Conv(c, (3, 3), strides=(2, 2), padding="SAME")(x))
    return x


def decode_frame(z: jax.Array, h: int, w: int, channels: int, decoder: str) -> jax.Array:
    """The decoder (call inside a compact module): features ``[B, F]`` -> a dense map at
    ``h x w`` (1/8 of the frame), upsampled 4x then 2x to ``[B, 8h, 8w, 3]``."""
    c = channels
    y = nn.relu(nn.Dense(h * w * c)(z)).reshape(-1, h, w, c)
    first, second = DECODER_STRIDES
    if decoder == "transposed":
        y = nn.relu(nn.ConvTranspose(c, (2 * first, 2 * first), strides=(first, first), padding="SAME")(y))
        return nn.ConvTranspose(3, (2 * second, 2 * second), strides=(second, second), padding="SAME")(y)
    y = nn.relu(_depth_to_space(Conv(first * first * c, (3, 3), padding="SAME")(y), first))
    return _depth_to_space(Conv(second * second * 3, (3, 3), padding="SAME")(y), second)


class ConvNet(nn.Module):
    """Frames ``[B, H, W, 3k]`` in [0, 1] and action features ``[B, A]`` -> (Δ next frame
    ``[B, H, W, 3]``, normalised reward ``[B]``)."""

    encoder_channels: tuple[int, ...]
    dynamics_hidden: tuple[int, ...]
    decoder_channels: int
    reward_hidden: int
    decoder: str

    @nn.compact
    def __call__(self, frames: jax.Array, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = encode_frames(frames, self.encoder_channels)
        h, w = x.shape[-3], x.shape[-2]
        z = jnp.concatenate([x.reshape(x.shape[0], -1), action], -1)
        for width in self.dynamics_hidden:
            z = nn.relu(nn.Dense(width)(z))
        reward = nn.Dense(1)(nn.relu(nn.Dense(self.reward_hidden)(z)))[..., 0]
        delta = decode_frame(z, h, w, self.decoder_channels, self.decoder)
        return delta, reward


class ConvParams(NamedTuple):
    net: Any  # flax params of ConvNet
    reward: Normalizer  # scalar mean/std of the training split's rewards


@dataclass(frozen=True)
class FrameMemberShape:
    """What the conv members share: the frames they take, their layers' widths and how an
    ensemble of them runs. Hashable (members close over jitted functions)."""

    obs_shape: tuple[int, int, int]  # (H, W, 3k)
    action: ActionSpec
    encoder_channels: tuple[int, ...] = (64, 128, 256)
    dynamics_hidden: tuple[int, ...] = (256, 256)
    decoder_channels: int = 64
    reward_hidden: int = 256
    decoder: str = "subpixel"
    # How an ensemble runs its members: "vmap", "map" (lax.map: one after another in one
    # program) or "auto": map on a CPU, where vmapped convolutions are several times slower.
    member_axis: str = "auto"

    @property
    def map_members(self) -> bool:
        return self.member_axis == "map" or (self.member_axis == "auto" and jax.default_backend() == "cpu")

    def __post_init__(self):
        check_frame_shape(self.obs_shape, len(self.encoder_channels))
        if self.decoder not in ("subpixel", "transposed"):
            raise PowerkitError(f"world_model.params.decoder: {self.decoder!r} is not subpixel or transposed")

    @property
    def frame_stack(self) -> int:
        return self.obs_shape[-1] // 3

    def shape_json(self) -> dict:
        return {"obs_shape": list(self.obs_shape), "action": self.action.to_json(),
                "encoder_channels": list(self.encoder_channels), "dynamics_hidden": list(self.dynamics_hidden),
                "decoder_channels": self.decoder_channels, "reward_hidden": self.reward_hidden,
                "decoder": self.decoder}

    @staticmethod
    def shape_from_json(d: dict) -> dict:
        """``shape_json``'s keys back as keyword arguments."""
        return {"obs_shape": tuple(d["obs_shape"]), "action": ActionSpec.from_json(d["action"]),
                "encoder_channels": tuple(d["encoder_channels"]), "dynamics_hidden": tuple(d["dynamics_hidden"]),
                "decoder_channels": d["decoder_channels"], "reward_hidden": d["reward_hidden"],
                "decoder": d["decoder"]}


@dataclass(frozen=True)
class ConvMember(FrameMemberShape):
    """A ``WorldModelMember`` over stacks of frames that re-encodes its own predicted frames."""

    @property
    def net(self) -> ConvNet:
        return ConvNet(tuple(self.encoder_channels), tuple(self.dynamics_hidden), self.decoder_channels,
                       self.reward_hidden, self.decoder)

    # --- the member protocol ------------------------------------------------------------

    def init(self, key: jax.Array, example: Batch) -> ConvParams:
        reward = np.asarray(example.reward, np.float64)
        stats = Normalizer(jnp.asarray(reward.mean(), jnp.float32),
                           jnp.asarray(max(reward.std(), STD_FLOOR), jnp.float32))
        frames = jnp.zeros((1, *self.obs_shape), jnp.float32)
        return ConvParams(self.net.init(key, frames, self.action.features(jnp.asarray(example.action[:1]))), stats)

    def predict(self, params: ConvParams, obs: jax.Array, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``obs [B, H, W, 3k]`` (0..255) -> (next frame ``[B, H, W, 3]`` in [0, 1], reward ``[B]``)."""
        frames = jnp.asarray(obs, jnp.float32) / 255.0
        delta, reward = self.net.apply(params.net, frames, self.action.features(action))
        return jnp.clip(frames[..., -3:] + delta, 0.0, 1.0), params.reward.denormalize(reward)

    def apply(self, params: ConvParams, obs: jax.Array, action: jax.Array):
        single = obs.ndim == 3
        if single:
            obs, action = obs[None], action[None]
        frame, reward = self.predict(params, obs, action)
        next_obs = jnp.concatenate([jnp.asarray(obs[..., 3:], jnp.float32), frame * 255.0], -1)
        if single:
            next_obs, reward = next_obs[0], reward[0]
        return next_obs, reward, {}

    def predict_routed(self, params: ConvParams, member, obs, action, capacity: int):
        """Envs in different members, grouped by member (``routing.route_members``)."""
        from powerkit.worldmodels.routing import route_members

        return route_members(self, params, member, obs, action, capacity)

    def loss(self, params: ConvParams, batch: Batch):
        """Pixel MSE of the next frame on [0, 1] plus the normalised reward MSE (the
        objective), and the pixel MSE alone (what results.json reports)."""
        frames = jnp.asarray(batch.obs, jnp.float32) / 255.0
        target = jnp.asarray(batch.next_obs[..., -3:], jnp.float32) / 255.0
        delta, reward = self.net.apply(params.net, frames, self.action.features(batch.action))
        # The loss sees the unclipped prediction: a clip would stop gradients at 0 and 1.
        pixel = ((frames[..., -3:] + delta - target) ** 2).mean()
        reward_err = params.reward.normalize(jnp.asarray(batch.reward, jnp.float32)) - reward
        return pixel + (reward_err**2).mean(), pixel

    def to_json(self) -> dict:
        return self.shape_json()

    @classmethod
    def from_json(cls, d: dict) -> "ConvMember":
        return cls(**cls.shape_from_json(d))


def check_frame_shape(obs_shape: tuple[int, ...], encoder_layers: int = ENCODER_STRIDES) -> None:
    """Frames the encoder's stride-2 convolutions and the decoder's 4x2 upsampling map back
    onto exactly: ``[H, W, 3k]`` with H and W divisible by 8 (and by 2^layers)."""
    if len(obs_shape) != 3 or obs_shape[-1] % 3:
        raise PowerkitError(f"world_model: conv takes stacks of RGB frames [H, W, 3k], got observations "
                            f"of shape {list(obs_shape)} (vector observations need world_model: mlp)")
    down = 2**encoder_layers
    if down != int(np.prod(DECODER_STRIDES)):
        raise PowerkitError(f"world_model.params.encoder_channels: {encoder_layers} stride-2 layers shrink "
                            f"frames {down}x, the decoder grows them {int(np.prod(DECODER_STRIDES))}x; use 3 layers")
    h, w = obs_shape[:2]
    if h % down or w % down:
        raise PowerkitError(f"world_model: conv: frames of {h}x{w} do not divide by {down} (the encoder's "
                            f"strides); use a size such as {max(down, h // down * down)} in env.params.pixels.size")


def make_conv_member(params, obs_shape: tuple[int, ...], action: ActionSpec) -> ConvMember:
    check_frame_shape(tuple(obs_shape))
    return ConvMember(tuple(obs_shape), action, tuple(params.encoder_channels), tuple(params.dynamics_hidden),
                      params.decoder_channels, params.reward_hidden, params.decoder)


def make_conv_world_model(params, registry=None):
    """The `world_model: conv` factory."""
    from powerkit.worldmodels.train import EnsembleWorldModel

    return EnsembleWorldModel(params, make_conv_member, ConvMember.from_json)
