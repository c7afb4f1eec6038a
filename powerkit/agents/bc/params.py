"""Params of the behaviour-cloning agent (no JAX: `powerkit validate` imports this)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from powerkit.config import NetworkName, Params


class BCParams(Params):
    """Behaviour cloning: maximise the likelihood of the dataset's actions (offline; needs no
    world model). With mixed behaviour policies it learns their average action per state."""

    epochs: int = Field(20, ge=1, description="Passes over the dataset.")
    batch_size: int = Field(256, ge=1, description="Minibatch size.")
    lr: float = Field(1e-3, gt=0, description="Adam learning rate.")
    hidden_size: int = Field(64, ge=1, description="Width of the dense layers.")
    activation: Literal["tanh", "relu"] = Field("tanh", description="Activation of the dense layers.")
    network: NetworkName = Field("mlp", description="A registered feed-forward `network` component.")
    normalize_obs: bool = Field(False, description="Scale bounded observation dimensions to [-1, 1].")
    bc_episodes: float = Field(
        1.0, gt=0, le=1, description="The fraction of the dataset's episodes, those with the highest returns, "
        "it imitates (1: all of them; 0.1: the best tenth, in a curated dataset the best checkpoints': '%BC').",
    )
    log_chunks: int = Field(5, ge=1, description="Epochs are run in this many equal jitted chunks (the epochs rounded up to whole chunks); the host logs between them.")
