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
    scored are visited before replay begins, as new levels are in PLR. Once at least
    ``minimum_fill_ratio`` of the members are scored, each episode replays with probability
    ``replay_prob`` and otherwise draws a uniformly random member, for the whole run — the
    rule of JaxUED's loop, which the paper builds on. Replay weights are ``(1 -
    staleness_coef) * P_score + staleness_coef * P_staleness`` over scored members.

    The temperature defaults to JaxUED's 1.0, not PLR's 0.1: with ~10 levels, rank weights
    ``(1/rank)^(1/β)`` at β = 0.1 give rank 2 1/1024 of rank 1's weight (PLR then trains on the
    top member alone); at β = 1 they are 1, 1/2, 1/3, ... (rank 1 about a third of 10).
    """

    score: ScoreName = Field("l1_value_loss", description="A registered `score` component.")
    replay_prob: float = Field(
        0.5, ge=0, le=1, description="Probability that an episode replays a scored member (else a uniformly "
        "random one), once minimum_fill_ratio is reached.")
    replay_when_all_seen: bool = Field(
        False, description="The original level-replay rule for a finite level set: always replay once every "
        "member is scored (replay_prob then only acts while some are unseen).")
    staleness_coef: float = Field(0.1, ge=0, le=1, description="ρ: weight of staleness in the mix.")
    prioritization: Literal["rank", "topk"] = Field("rank", description="How scores become weights.")
    temperature: float = Field(1.0, gt=0, description="β: rank weights are (1/rank)^(1/β) (JaxUED's default).")
    k: int = Field(1, ge=1, description="For topk: how many top-scored members share the weight.")
    minimum_fill_ratio: float = Field(
        1.0, ge=0, le=1, description="Fraction of members that must be scored before replay starts."
    )


class PLRPVLParams(PLRParams):
    """PLR scored by the positive value loss of the paper's eq. 5."""

    score: ScoreName = Field("positive_value_loss", description="A registered `score` component.")
