"""Params of the env components (no JAX: `powerkit validate` imports this)."""

from __future__ import annotations

from pydantic import Field, ValidationInfo, field_validator, model_validator

from powerkit.config import Params


class GymnaxEnvParams(Params):
    env_id: str = Field("CartPole-v1", description="gymnax environment id, e.g. CartPole-v1.")


# Brax's registry in the version we test against (brax 0.14): `validate` lists these
# without importing JAX; the factory checks brax's own registry too.
BRAX_ENVS = ("ant", "fast", "halfcheetah", "hopper", "humanoid", "humanoidstandup", "inverted_pendulum",
             "inverted_double_pendulum", "pusher", "reacher", "swimmer", "walker2d")
BRAX_BACKENDS = ("generalized", "positional", "spring", "mjx")
PIXEL_ENVS = ("halfcheetah",)  # never terminate: no termination rule needed on frames


class PixelParams(Params):
    """The side view of a physics env (``envs/pixels.py``): what a frame shows, in metres."""

    size: int = Field(64, ge=16, le=512, description="Frame height and width in pixels (square RGB frames).")
    view_width: float = Field(3.0, gt=0, description="Metres of the world across a frame; the camera follows the root body.")
    mark_spacing: float = Field(0.5, gt=0, description="Width in metres of each ground stripe, so a still frame shows motion.")
    ground_fraction: float = Field(0.2, ge=0.05, le=0.6, description="Share of the frame's height below the ground line.")
    frame_stack: int = Field(
        3, ge=1, le=16, description="Observations are the last k frames stacked on the channel axis "
        "([size, size, 3k]): one frame holds no velocity (V-D4RL's DrQ+BC uses 3).")


class BraxEnvParams(Params):
    env_id: str = Field("hopper", description=f"Brax environment name: one of {', '.join(BRAX_ENVS)}.")
    backend: str = Field(
        "generalized", description=f"Brax physics pipeline: one of {', '.join(BRAX_BACKENDS)}.")
    episode_length: int = Field(1000, ge=1, description="The time limit: a truncation, never a termination.")
    pixels: PixelParams | None = Field(
        None, description="Observe rendered frames instead of the state vector (envs/pixels.py: a side "
        "view drawn with OpenCV); the behaviour policy of `dataset: curated` still sees states.")

    @property
    def frame_size(self) -> int | None:
        """The side of the square frames observed, or None on state vectors."""
        return None if self.pixels is None else self.pixels.size

    @field_validator("env_id", "backend")
    @classmethod
    def _a_known_choice(cls, value: str, info: ValidationInfo) -> str:
        what, choices = {"env_id": ("a Brax environment", BRAX_ENVS),
                         "backend": ("a Brax backend", BRAX_BACKENDS)}[info.field_name]
        if value not in choices:
            raise ValueError(f"{value!r} is not {what} (choices: {', '.join(choices)})")
        return value

    @model_validator(mode="after")
    def _pixels_need_a_termination_source(self) -> "BraxEnvParams":
        # On frames there is no observation vector for the env's healthy-state rule, and no
        # learned termination head yet: only envs that never terminate can go on pixels.
        if self.pixels is not None and self.env_id not in PIXEL_ENVS:
            raise ValueError(f"pixels: {self.env_id} can terminate, and a world model over its frames has no "
                             f"termination source (its rule reads the state vector; a learned termination head "
                             f"is not built yet); envs on pixels today: {', '.join(PIXEL_ENVS)}")
        return self

