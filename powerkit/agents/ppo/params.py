"""Params of the PPO agents (no JAX: `powerkit validate` imports this)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from powerkit.config import NetworkName, Params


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
    network: NetworkName = Field(
        "mlp", description="The actor-critic: a registered `network` component (mlp: feed-forward; "
        "gru: recurrent, its hidden state reset at episode starts).",
    )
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
    network: NetworkName = Field("gru", description="The actor-critic: a registered `network` component.")
    # The conv actor-critic's own keys: here, not in PPOParams, so the curation PPO's params
    # (part of every curated dataset's cache key) are unchanged by them.
    frames_seen: Literal["stack", "newest"] = Field(
        "stack", description="On frames (network: conv_gru): the conv torso sees the env's whole stack "
        "of frames, or only the newest frame (the GRU carries the motion between steps; the torso's "
        "first layer then costs a third).",
    )
    torso_channels: list[int] = Field(
        [32, 64, 64], min_length=3, max_length=3, description="On frames: the channels of the conv torso's "
        "three layers (8x8/4, 4x4/2, 3x3/1; ARLBench's 32, 64, 64). A CPU may need narrower ones: the torso's "
        "gradient is most of a pixel agent's cost there (docs/performance.md).")
    torso_dense: int = Field(512, ge=1, description="On frames: the width of the layer after the conv torso "
                             "(ARLBench's 512).")
    bc_coef: float = Field(
        0.0, ge=0, description="Behaviour regularisation: the PPO loss adds this times the policy's negative "
        "log-likelihood of the dataset's actions, on windows of `num_steps` consecutive dataset rows (as many "
        "per minibatch as the minibatch has envs; the GRU starts each window from zeros). Keeps the agent "
        "near what the data shows, where the world models are right. 0: plain PPO.",
    )
    bc_episodes: float = Field(
        1.0, gt=0, le=1, description="With bc_coef: the fraction of the dataset's episodes, those with the "
        "highest returns, whose actions the behaviour term imitates (1: all of them, the average of every "
        "behaviour policy; 0.1: the best tenth, in a curated dataset the best checkpoints' episodes).",
    )

    @model_validator(mode="after")
    def _bc_episodes_needs_bc_coef(self):
        # bc_coef: 0 said outright turns the term off (e.g. a manifest's online baseline, below).
        if "bc_episodes" in self.model_fields_set and "bc_coef" not in self.model_fields_set:
            raise ValueError("bc_episodes chooses what the behaviour term imitates, but bc_coef is not set: "
                             "set bc_coef too, or remove bc_episodes")
        return self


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


class OnlinePPOParams(RecurrentPPOParams):
    """The GRU PPO trained online in the real env: the paper's online baseline."""

    total_timesteps: int = Field(1_000_000, ge=1, description="Env steps in the real env over the whole run.")

    @model_validator(mode="after")
    def _no_behaviour_data(self):
        if self.bc_coef:
            raise ValueError("bc_coef regularises towards a dataset's actions; the online PPO has no dataset "
                             "(it requires only the real env): remove it, or set agent.params.bc_coef=0")
        return self
