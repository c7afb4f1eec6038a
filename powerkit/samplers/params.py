"""Params of the level samplers and scores (no JAX: `powerkit validate` imports this)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from powerkit.config import NoParams, Params, ScoreName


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


class ScoreParams(NoParams):
    """Regret scores take no parameters: they read the rollout's values, rewards and GAE."""


class PLRParams(Params):
    """Prioritized Level Replay over the ensemble members (Jiang et al., 2021b).

    The level set is fixed (all members are in the buffer from the start); members never
    scored are visited before replay begins, as new levels are in PLR. Replay weights are
    ``(1 - staleness_coef) * P_score + staleness_coef * P_staleness`` over scored members.
    Defaults are PLR's published ones (rank prioritisation, temperature 0.1, staleness 0.1)
    with robust PLR's replay probability 0.5 (Jiang et al., 2021a).
    """

    score: ScoreName = Field("l1_value_loss", description="A registered `score` component.")
    replay_prob: float = Field(0.5, ge=0, le=1, description="Probability of replaying a scored member.")
    staleness_coef: float = Field(0.1, ge=0, le=1, description="ρ: weight of staleness in the mix.")
    prioritization: Literal["rank", "topk"] = Field("rank", description="How scores become weights.")
    temperature: float = Field(0.1, gt=0, description="β: rank weights are (1/rank)^(1/β).")
    k: int = Field(1, ge=1, description="For topk: how many top-scored members share the weight.")
    minimum_fill_ratio: float = Field(
        1.0, ge=0, le=1, description="Fraction of members that must be scored before replay starts."
    )


class PLRPVLParams(PLRParams):
    """PLR scored by the positive value loss of the paper's eq. 5."""

    score: ScoreName = Field("positive_value_loss", description="A registered `score` component.")
