"""Params of the world-model components (no JAX: `powerkit validate` imports this)."""

from __future__ import annotations

from typing import Any, ClassVar, Literal

from pydantic import Field, model_validator

from powerkit.config import Observes, Params


class EnsembleTrainingParams(Params):
    """What every ensemble trained by ``worldmodels/train.py`` takes: a plugin's world model
    subclasses this and adds its architecture's own keys.

    Each member trains until its validation loss stops improving (Algorithm 1, line 6:
    "until convergence"): the loss on the validation split is measured every ``eval_every``
    steps, and a member stops once ``patience`` steps and ``patience_measurements``
    measurements have passed without a relative improvement of ``min_improvement``; it keeps its best-validation parameters. ``max_steps`` is a cap
    that should not be what stops a member: results.json records, per member, the steps
    taken and whether patience or the cap stopped it.
    """

    observes: ClassVar[Observes] = "vectors"

    lr: float = Field(1e-3, gt=0, description="Adam learning rate at the start (decayed by a cosine over max_steps).")
    lr_final_fraction: float = Field(
        0.1, ge=0, le=1, description="The cosine schedule ends at lr × this at max_steps.")
    batch_size: int = Field(256, ge=1, description="Minibatch size per member.")
    max_steps: int = Field(
        100_000, ge=1, description="Cap on each member's gradient steps, checked at each validation "
        "measurement (training ends at the first one at or past it); patience should stop members first, "
        "and results.json says which stopped each.")
    patience: int = Field(
        2_500, ge=1, description="Gradient steps without a validation improvement after which a member "
        "stops (at the first measurement that far past its best).")
    patience_measurements: int = Field(
        5, ge=1, description="Validation measurements in a row without an improvement that a member also "
        "needs before patience stops it: on a large split one measurement interval is a whole epoch, "
        "longer than patience, and steps alone would stop a member at its first noisy measurement.")
    eval_every: int = Field(
        100, ge=1, description="Gradient steps between validation measurements, rounded to whole epochs "
        "of the training split (at least one epoch).")
    min_improvement: float = Field(
        1e-3, ge=0, lt=1, description="A validation loss counts as an improvement when it is below the "
        "best so far × (1 - this).")
    bootstrap: bool = Field(
        False, description="Each member trains on its own resample of the training split, drawn with "
        "replacement (PETS, MBPO): members then differ where the data is thin, not only by their inits "
        "and data orders. The validation split and the normalisers are the same for every member.")
    val_fraction: float = Field(
        0.1, gt=0, lt=1, description="Fraction of the episodes held out for validation (split by episode, "
        "so neighbouring steps of one episode never sit on both sides).")
    test_max_transitions: int = Field(
        100_000, ge=0, description="Below 100% data, the kept params are also measured on the rows the "
        "subsample left out (results.json: test_*), at most this many of them chosen by a fixed seed; "
        "0 skips the test split.")
    feed: Literal["auto", "device", "host"] = Field(
        "auto", description="Where minibatches come from: device: the split's frames sit on the device "
        "and an evaluation interval is one program; host: frames stay in host memory and each minibatch "
        "is gathered there and sent (datasets larger than the device's memory, e.g. pixels); auto: host "
        "when the member has no encode step and the frames exceed 1 GiB or are pixels on a CPU (where "
        "gathering stacks inside the program trained 6x slower).",
    )

    @model_validator(mode="before")
    @classmethod
    def _epochs_were_replaced(cls, data: Any) -> Any:
        if isinstance(data, dict) and "epochs" in data:
            raise ValueError("epochs: world models now train until their validation loss stops improving; "
                             "remove epochs and set patience / max_steps / eval_every instead")
        return data


class MLPWorldModelParams(EnsembleTrainingParams):
    """An MLP that predicts Δobs and reward from (obs, action), trained with L2 loss."""

    hidden_sizes: list[int] = Field([256, 256, 256], min_length=1, description="Widths of the hidden layers.")
    activation: Literal["swish", "relu", "tanh"] = Field("swish", description="Hidden-layer activation.")


class ConvWorldModelParams(EnsembleTrainingParams):
    """A convolutional member over stacks of frames (paper Table 6; ``worldmodels/conv.py``):
    encoder, fully connected dynamics, a decoder to the next frame, a reward head."""

    observes: ClassVar[Observes] = "frames"
    # The encoder halves a frame three times and the decoder multiplies by 4 and 2.
    frame_divisor: ClassVar[int] = 8

    encoder_channels: list[int] = Field(
        [64, 128, 256], min_length=3, max_length=3,
        description="Channels of the three 3x3 stride-2 encoder convolutions (Table 6: 64, 128, 256).")
    dynamics_hidden: list[int] = Field([256, 256], min_length=1, description="Widths of the fully connected dynamics.")
    decoder_channels: int = Field(64, ge=1, description="Channels of the decoder's 1/8 and 1/2 resolution maps.")
    reward_hidden: int = Field(256, ge=1, description="Width of the reward head's hidden layer (Table 6: 256).")
    decoder: Literal["subpixel", "transposed"] = Field(
        "subpixel", description="Upsampling by 4 then 2: subpixel (a convolution, then depth-to-space) or "
        "transposed (Table 6's transposed convolutions, kernels twice the stride); subpixel is cheaper on a CPU.")
    lr: float = Field(1e-4, gt=0, description="Adam learning rate at the start (Table 6: 1e-4).")
    batch_size: int = Field(8, ge=1, description="Minibatch size per member (Table 6: 8).")


class LatentConvWorldModelParams(ConvWorldModelParams):
    """``world_model: conv`` that steps a latent state instead of re-encoding its own frames
    (``worldmodels/latent.py``): trained on windows of ``horizon`` chained rows."""

    latent_size: int = Field(256, ge=1, description="Width of the latent state the member steps.")
    horizon: int = Field(
        8, ge=1, description="Chained rows per training window: the member steps its latent this many "
        "times from a real stack on the recorded actions, with every step's frame and reward in the loss "
        "(an epoch starts a window at every row, so it costs about horizon x a one-step epoch).")
    consistency: float = Field(
        1.0, ge=0, description="Weight of the latent consistency term: each stepped latent against the "
        "encoding of the real stack it should match (gradients stopped on the target).")
    reward_input: Literal["transition", "next_latent"] = Field(
        "transition", description="What the reward head reads: transition: the dynamics' hidden layer "
        "over (latent, action), so the action reaches the reward directly; next_latent: the stepped latent "
        "alone (PlaNet, Dreamer), which is held to the encoding of the real next stack, so an action is "
        "paid only through the state it leads to. The control cost of known_reward is added either way.")
