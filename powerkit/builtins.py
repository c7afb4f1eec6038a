"""Registers powerkit's built-in components, through the same hook third parties use.

Factories are ``"module:attribute"`` strings so that listing and validating manifests
never imports JAX; the module is imported only when a run builds the component.
"""

from __future__ import annotations

from powerkit import config
from powerkit.hookspecs import hookimpl


@hookimpl
def powerkit_register(registry) -> None:
    registry.add(
        "env", "gymnax", params=config.GymnaxEnvParams,
        factory="powerkit.envs.gymnax_env:make_env",
        description="A gymnax environment (the real env: curation and evaluation only).",
    )
    registry.add(
        "dataset", "curated", params=config.CuratedDatasetParams,
        factory="powerkit.data.curation:curate_dataset",
        description="PPO checkpoints in the real env, episodes from each (paper §4.1).",
    )
    registry.add(
        "dataset", "file", params=config.FileDatasetParams,
        factory="powerkit.data.files:load_dataset",
        description="A dataset .npz written by powerkit.",
    )
    registry.add(
        "world_model", "mlp", params=config.MLPWorldModelParams,
        factory="powerkit.worldmodels.train:train_mlp_ensemble",
        description="An ensemble of MLPs predicting Δobs and reward, trained vmapped over members.",
    )
    registry.add(
        "sampler", "dr", params=config.DRParams,
        factory="powerkit.samplers.dr:make_dr",
        description="Domain randomisation: a uniformly random member per episode.",
    )
    for name, params, factory, description in [
        ("wm", config.WMSamplerParams, "wm:make_wm", "One member for the whole run (single world-model baseline)."),
        ("dr_step", config.DRStepParams, "dr:make_dr_step", "A uniformly random member at every step."),
        ("dr_prob", config.DRProbParams, "dr:make_dr_prob", "Resample the member with probability p at every step."),
        ("plr", config.PLRParams, "plr:make_plr", "Prioritized Level Replay over members, L1 value loss."),
        ("plr_pvl", config.PLRPVLParams, "plr:make_plr", "Prioritized Level Replay, positive value loss (eq. 5)."),
    ]:
        registry.add("sampler", name, params=params, factory=f"powerkit.samplers.{factory}", description=description)
    for name, description in [
        ("l1_value_loss", "Mean |GAE advantage| over the steps in a level."),
        ("positive_value_loss", "Mean max(GAE advantage, 0) over the steps in a level (eq. 5)."),
        ("max_mc", "Robust PLR's MaxMC: the best episode return finished in a level so far minus V(s_t), averaged over its steps (a level with no finished episode yet: its best return-to-go this rollout)."),
    ]:
        registry.add("score", name, params=config.ScoreParams,
                     factory=f"powerkit.samplers.scores:make_{name}", description=description)
    registry.add(
        "agent", "ppo_rnn", params=config.RecurrentPPOParams,
        factory="powerkit.agents.ppo.power:train_power_agent",
        description="PPO with a GRU actor-critic, trained inside the world-model ensemble.",
    )
    registry.add(
        "evaluate", "real_env", params=config.RealEnvEvalParams,
        factory="powerkit.evaluate.real_env:evaluate_real_env",
        description="Zero-shot evaluation in the real env, against a random policy.",
    )
