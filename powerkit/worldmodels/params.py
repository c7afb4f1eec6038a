"""Params of the world-model components (no JAX: `powerkit validate` imports this)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from powerkit.config import Params


class EnsembleTrainingParams(Params):
    """What every ensemble trained by ``worldmodels/train.py`` takes: a plugin's world model
    subclasses this and adds its architecture's own keys."""

    lr: float = Field(1e-3, gt=0, description="Adam learning rate.")
    batch_size: int = Field(256, ge=1, description="Minibatch size per member.")
    epochs: int = Field(8, ge=1, description="Passes over the training split; each member has its own order.")
    val_fraction: float = Field(0.1, gt=0, lt=1, description="Held out for validation loss.")
    feed: Literal["auto", "device", "host"] = Field(
        "auto", description="Where minibatches come from: device: the split's frames sit on the device "
        "and an epoch is one program; host: frames stay in host memory and each minibatch is gathered "
        "there and sent (datasets larger than the device's memory, e.g. pixels); auto: host when the "
        "frames exceed 1 GiB and the member has no encode step.",
    )


class MLPWorldModelParams(EnsembleTrainingParams):
    """An MLP that predicts Δobs and reward from (obs, action), trained with L2 loss."""

    hidden_sizes: list[int] = Field([256, 256, 256], min_length=1, description="Widths of the hidden layers.")
    activation: Literal["swish", "relu", "tanh"] = Field("swish", description="Hidden-layer activation.")
