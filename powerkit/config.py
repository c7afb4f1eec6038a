"""Parameter models of the built-in components.

Kept free of JAX imports: `powerkit validate` and `powerkit schema` import this module
to check manifests without paying for (or needing) a JAX start-up.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator


class Params(BaseModel):
    """Base of every component's params: unknown keys are errors, not silent defaults."""

    model_config = ConfigDict(extra="forbid", frozen=True)


# --- env -------------------------------------------------------------------------------


class GymnaxEnvParams(Params):
    env_id: str = Field("CartPole-v1", description="gymnax environment id, e.g. CartPole-v1.")


# --- agent (PPO is shared by curation and the POWER agent) --------------------------------


class PPOParams(Params):
    """PPO hyperparameters. Defaults follow the paper's Table 7 (CartPole column)."""

    total_timesteps: int = Field(500_000, ge=1, description="Env steps over the whole run.")
    num_envs: int = Field(4, ge=1, description="Parallel envs stepped in one scan step.")
    num_steps: int = Field(128, ge=1, description="Rollout length per update.")
    update_epochs: int = Field(4, ge=1, description="Passes over each rollout.")
    num_minibatches: int = Field(4, ge=1, description="Minibatches per epoch (split over envs).")
    lr: float = Field(2.5e-4, gt=0, description="Adam learning rate.")
    anneal_lr: bool = Field(True, description="Decay the learning rate linearly to 0.")
    gamma: float = Field(0.99, gt=0, le=1, description="Discount factor.")
    gae_lambda: float = Field(0.95, ge=0, le=1, description="GAE λ.")
    clip_eps: float = Field(0.2, gt=0, description="PPO ratio (and value) clipping.")
    ent_coef: float = Field(0.01, ge=0, description="Entropy bonus coefficient.")
    vf_coef: float = Field(0.5, ge=0, description="Value loss coefficient.")
    max_grad_norm: float = Field(0.5, gt=0, description="Global gradient-norm clip.")
    reward_scale: float = Field(
        1.0, gt=0, description="Rewards are multiplied by this for learning (returns are logged unscaled). "
        "Large returns (Pendulum's per-step costs reach -16; Acrobot's -1 per step runs for up to 500 "
        "steps) make value gradients swamp the policy's under one global-norm clip; 0.1 brings them "
        "into range.",
    )
    normalize_obs: bool = Field(
        False, description="Scale every observation dimension with finite bounds in the env's observation "
        "space to [-1, 1] before the network (unbounded ones pass unchanged). MountainCar needs it: its "
        "velocity spans ±0.07, and unscaled PPO never reaches the flag.",
    )
    activation: Literal["tanh", "relu"] = Field("tanh", description="Activation of the dense layers.")
    hidden_size: int = Field(128, ge=1, description="Width of the dense layers (and the GRU).")
    log_chunks: int = Field(
        20, ge=1, description="The jitted training program is run in this many chunks; "
        "the host logs and shows progress between them."
    )


class RecurrentPPOParams(PPOParams):
    """PPO with a GRU actor-critic; the hidden state is reset at episode starts.

    More envs per scan step than the paper's 4 (with a higher learning rate): on a CPU the
    GRU's backprop-through-time dominates and batches of one env waste it.
    """

    num_envs: int = Field(32, ge=1, description="Parallel envs stepped in one scan step.")
    num_steps: int = Field(64, ge=1, description="Rollout length per update.")
    lr: float = Field(1e-3, gt=0, description="Adam learning rate.")
    total_timesteps: int = Field(1_000_000, ge=1, description="Env steps (in the world models) over the whole run.")


class CurationPPOParams(PPOParams):
    """The feed-forward PPO that produces behaviour checkpoints for curation.

    Its training is cut into ``checkpoints - 1`` equal chunks; the policy after each chunk
    (and the random initial one) is a behaviour policy, so ``log_chunks`` is not accepted.
    """

    @model_validator(mode="after")
    def _no_log_chunks(self):
        if "log_chunks" in self.model_fields_set:
            raise ValueError("log_chunks is set by dataset.params.checkpoints for curation; remove it")
        return self

    total_timesteps: int = Field(250_000, ge=1, description="Env steps of behaviour-policy training.")
    num_envs: int = Field(16, ge=1, description="Parallel envs stepped in one scan step.")
    num_steps: int = Field(128, ge=1, description="Rollout length per update.")
    lr: float = Field(1e-3, gt=0, description="Adam learning rate.")
    hidden_size: int = Field(64, ge=1, description="Width of the dense layers.")
    log_chunks: int = Field(20, ge=1, description="Not accepted here: checkpoints sets the chunks.")


# --- dataset ----------------------------------------------------------------------------


RATIOS = (1, 5, 10, 20, 50, 70, 100)


class DatasetParams(Params):
    """Keys every dataset plugin accepts: what part of its data the world models see."""

    ratio: float = Field(
        100, gt=0, le=100, description="Percent of the dataset the world models train on (the paper "
        "uses 1, 5, 10, 20, 50, 70, 100), subsampled at transition level; the full dataset is made "
        "(and cached) once for all ratios.",
    )
    subsample_seed: int = Field(0, description="Seed of the transition-level subsample, fixed across runs.")


class CuratedDatasetParams(DatasetParams):
    """Paper §4.1: PPO in the real env, checkpoints from random to converged, episodes from each."""

    transitions: int = Field(100_000, ge=100, description="Transitions to collect in total.")
    checkpoints: int = Field(
        10, ge=1, description="Behaviour policies: the random init plus checkpoints along training."
    )
    ppo: CurationPPOParams = Field(CurationPPOParams(), description="The behaviour PPO (feed-forward).")
    save_to: str | None = Field(
        None, description="Also write the dataset to this .npz path, for reuse with `dataset: file`."
    )


class FileDatasetParams(DatasetParams):
    path: str = Field(..., description="A .npz written by powerkit (dataset: curated, save_to).")

    @field_validator("path")
    @classmethod
    def _path_is_a_file(cls, path: str) -> str:
        # Checked at validation (no JAX), so a study does not find out only when a cell's turn comes.
        file = Path(path).expanduser()
        if not file.is_file():
            what = "is a directory" if file.is_dir() else "no such file"
            raise ValueError(f"{path}: {what} (make a dataset file with `dataset: curated` and `save_to`, "
                             "or check the path; relative paths are from the working directory)")
        return path


# --- world model ------------------------------------------------------------------------


class MLPWorldModelParams(Params):
    """An MLP that predicts Δobs and reward from (obs, action), trained with L2 loss."""

    hidden_sizes: list[int] = Field([256, 256, 256], min_length=1, description="Widths of the hidden layers.")
    activation: Literal["swish", "relu", "tanh"] = Field("swish", description="Hidden-layer activation.")
    lr: float = Field(1e-3, gt=0, description="Adam learning rate.")
    batch_size: int = Field(256, ge=1, description="Minibatch size per member.")
    epochs: int = Field(8, ge=1, description="Passes over the training split; each member has its own order.")
    val_fraction: float = Field(0.1, gt=0, lt=1, description="Held out for validation loss.")


# --- sampler ----------------------------------------------------------------------------


class DRParams(Params):
    """Domain randomisation: a uniformly random member per episode. No parameters."""


class WMSamplerParams(Params):
    """A single world model for the whole run (the paper's WM baseline)."""

    member: int | None = Field(
        None, ge=0, description="The member to use; default: one drawn at random at initialisation."
    )


class DRStepParams(Params):
    """A uniformly random member at every step of an episode (paper's DR-Step)."""

    stratified: bool = Field(
        False, description="Assign envs to members by a random permutation each step (⌊N/M⌋ or ⌈N/M⌉ envs "
        "per member) instead of independently: each env's member is still uniform, and the batch is balanced.",
    )


class DRProbParams(Params):
    """At every step, a new uniformly random member with probability p, else keep the member."""

    p: float = Field(0.5, ge=0, le=1, description="Per-step probability of resampling the member.")


class ScoreParams(Params):
    """Regret scores take no parameters: they read the rollout's values, rewards and GAE."""


def _check_score_name(name: str) -> str:
    from powerkit.registry import get_registry  # light: no JAX

    names = get_registry().names("score")
    if name not in names:
        raise ValueError(f"unknown score {name!r} (available: {', '.join(names)})")
    return name


class PLRParams(Params):
    """Prioritized Level Replay over the ensemble members (Jiang et al., 2021b).

    The level set is fixed (all members are in the buffer from the start); members never
    scored are visited before replay begins, as new levels are in PLR. Replay weights are
    ``(1 - staleness_coef) * P_score + staleness_coef * P_staleness`` over scored members.
    Defaults are PLR's published ones (rank prioritisation, temperature 0.1, staleness 0.1)
    with robust PLR's replay probability 0.5 (Jiang et al., 2021a).
    """

    score: str = Field("l1_value_loss", description="A registered `score` component.")
    replay_prob: float = Field(0.5, ge=0, le=1, description="Probability of replaying a scored member.")
    staleness_coef: float = Field(0.1, ge=0, le=1, description="ρ: weight of staleness in the mix.")
    prioritization: Literal["rank", "topk"] = Field("rank", description="How scores become weights.")
    temperature: float = Field(0.1, gt=0, description="β: rank weights are (1/rank)^(1/β).")
    k: int = Field(1, ge=1, description="For topk: how many top-scored members share the weight.")
    minimum_fill_ratio: float = Field(
        1.0, ge=0, le=1, description="Fraction of members that must be scored before replay starts."
    )

    @field_validator("score")
    @classmethod
    def _score_exists(cls, v: str) -> str:
        return _check_score_name(v)


class PLRPVLParams(PLRParams):
    """PLR scored by the positive value loss of the paper's eq. 5."""

    score: str = Field("positive_value_loss", description="A registered `score` component.")


# --- evaluate ---------------------------------------------------------------------------


class RealEnvEvalParams(Params):
    episodes: int = Field(50, ge=1, description="Real-env episodes, vmapped.")
    deterministic: bool = Field(True, description="Act greedily (the policy's mode) instead of sampling.")
