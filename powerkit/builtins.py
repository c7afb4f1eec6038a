"""Registers powerkit's built-in components, through the same hook third parties use.

Factories are ``"module:attribute"`` strings and params models live in light modules
beside their components (``*/params.py``), so listing and validating manifests never
imports JAX; a component's module is imported only when a run builds it.
"""

from __future__ import annotations

from powerkit.agents.bc.params import BCParams
from powerkit.agents.ppo.params import OnlinePPOParams, RecurrentPPOParams
from powerkit.config import NoParams
from powerkit.data.params import CuratedDatasetParams, FileDatasetParams, VD4RLDatasetParams
from powerkit.envs.params import BraxEnvParams, GymnaxEnvParams
from powerkit.evaluate.params import RealEnvEvalParams
from powerkit.hookspecs import hookimpl
from powerkit.samplers import params as sampler_params
from powerkit.worldmodels.params import ConvWorldModelParams, LatentConvWorldModelParams, MLPWorldModelParams


@hookimpl
def powerkit_register(registry) -> None:
    registry.add(
        "env", "gymnax", params=GymnaxEnvParams,
        factory="powerkit.envs.gymnax_env:make_env",
        description="A gymnax environment (the real env: curation and evaluation only).",
    )
    registry.add(
        "env", "brax", params=BraxEnvParams,
        factory="powerkit.envs.brax_env:make_brax_env",
        description="A Brax environment (continuous control; curation, evaluation, the online baseline).",
    )
    for env_id, rule in [("CartPole-v1", "cartpole_rule"), ("Acrobot-v1", "acrobot_rule"),
                         ("MountainCar-v0", "mountain_car_rule"), ("Pendulum-v1", "never_rule"),
                         ("hopper", "hopper_rule"), ("walker2d", "walker2d_rule"), ("ant", "ant_rule"),
                         ("halfcheetah", "never_rule")]:
        registry.add("termination", env_id, params=NoParams, factory=f"powerkit.envs.termination:{rule}",
                     description=f"{env_id}'s own termination rule on (predicted) observations.")
    for env_id in ("halfcheetah", "hopper", "walker2d", "ant"):
        registry.add("reward_term", env_id, params=NoParams, factory=f"powerkit.envs.reward_terms:{env_id}_term",
                     description=f"Brax {env_id}'s control cost, a known function of the action "
                     "(world_model.known_reward: members learn the rest of the reward).")
    registry.add(
        "dataset", "curated", params=CuratedDatasetParams,
        factory="powerkit.data.curation:curate_dataset",
        description="PPO checkpoints in the real env, episodes from each (paper §4.1).",
    )
    registry.add(
        "dataset", "file", params=FileDatasetParams,
        factory="powerkit.data.files:load_dataset",
        description="A dataset .npz written by powerkit.",
    )
    registry.add(
        "dataset", "vd4rl", params=VD4RLDatasetParams,
        factory="powerkit.data.vd4rl:load_vd4rl",
        description="V-D4RL's pixel episodes (.npz per episode) from a local folder; needs a pixel env.",
    )
    registry.add(
        "world_model", "mlp", params=MLPWorldModelParams,
        factory="powerkit.worldmodels.mlp:make_mlp_world_model",
        description="An ensemble of MLPs predicting Δobs and reward, trained vmapped over members.",
    )
    registry.add(
        "world_model", "conv", params=ConvWorldModelParams,
        factory="powerkit.worldmodels.conv:make_conv_world_model",
        description="An ensemble of convolutional models over stacks of frames (encoder, dynamics, decoder, reward).",
    )
    registry.add(
        "world_model", "conv_latent", params=LatentConvWorldModelParams,
        factory="powerkit.worldmodels.latent:make_latent_world_model",
        description="Convolutional models that step a latent state (encode once, decode each step), "
                    "trained on multi-step windows.",
    )
    for name, params, factory, description in [
        ("dr", sampler_params.DRParams, "dr:make_dr", "Domain randomisation: a uniformly random member per episode."),
        ("wm", sampler_params.WMSamplerParams, "wm:make_wm", "One member for the whole run (single world-model baseline)."),
        ("dr_step", sampler_params.DRStepParams, "dr:make_dr_step", "A uniformly random member at every step."),
        ("dr_prob", sampler_params.DRProbParams, "dr:make_dr_prob", "Resample the member with probability p at every step."),
        ("plr", sampler_params.PLRParams, "plr:make_plr", "Prioritized Level Replay over members, L1 value loss."),
        ("plr_pvl", sampler_params.PLRPVLParams, "plr:make_plr", "Prioritized Level Replay, positive value loss (eq. 5)."),
    ]:
        registry.add("sampler", name, params=params, factory=f"powerkit.samplers.{factory}", description=description)
    for name, description in [
        ("l1_value_loss", "Mean |GAE advantage| over the steps in a level."),
        ("positive_value_loss", "Mean max(GAE advantage, 0) over the steps in a level (eq. 5)."),
        ("max_mc", "Robust PLR's MaxMC: the best episode return finished in a level so far minus V(s_t), averaged over its steps (a level with no finished episode yet: its best return-to-go this rollout)."),
    ]:
        registry.add("score", name, params=sampler_params.ScoreParams,
                     factory=f"powerkit.samplers.scores:make_{name}", description=description)
    registry.add("network", "mlp", params=NoParams, factory="powerkit.agents.ppo.networks:FeedForwardActorCritic",
                 description="Feed-forward actor-critic: two dense layers each for policy and value.")
    registry.add("network", "gru", params=NoParams, factory="powerkit.agents.ppo.networks:RecurrentActorCritic",
                 description="Recurrent actor-critic: dense, GRU (reset at episode starts), dense heads.")
    registry.add("network", "conv_gru", params=NoParams,
                 factory="powerkit.agents.ppo.networks:ConvRecurrentActorCritic",
                 description="Recurrent actor-critic over frames: ARLBench's conv torso, then the GRU and heads.")
    registry.add(
        "agent", "ppo_rnn", params=RecurrentPPOParams,
        factory="powerkit.agents.ppo.agent:make_ppo_agent",
        requires={"dataset", "world_models", "sampler"},
        description="PPO with a GRU actor-critic, trained inside the world-model ensemble.",
    )
    registry.add(
        "agent", "ppo_online", params=OnlinePPOParams,
        factory="powerkit.agents.ppo.agent:make_ppo_agent",
        requires={"real_env"},
        description="The same GRU PPO trained online in the real env (the paper's online baseline; no dataset).",
    )
    registry.add(
        "agent", "bc", params=BCParams,
        factory="powerkit.agents.bc.agent:make_bc_agent",
        requires={"dataset"},
        description="Behaviour cloning: the dataset's actions by maximum likelihood (offline, no world model).",
    )
    registry.add(
        "evaluate", "real_env", params=RealEnvEvalParams,
        factory="powerkit.evaluate.real_env:evaluate_real_env",
        description="Zero-shot evaluation in the real env, against a random policy.",
    )
