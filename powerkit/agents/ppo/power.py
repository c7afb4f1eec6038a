"""`agent: ppo_rnn` — the POWER agent: recurrent PPO trained only inside the ensemble."""

from __future__ import annotations

from powerkit.agents.ppo.train import PPOResult, plan_ppo, train_ppo
from powerkit.config import RecurrentPPOParams


def train_power_agent(params: RecurrentPPOParams, ctx, env) -> PPOResult:
    """Train on ``env`` (an ``EnsembleBatchEnv`` with ``params.num_envs`` envs)."""
    progress = ctx.progress_callback("agent", plan_ppo(params).num_chunks)
    return train_ppo(
        params, env, ctx.key, recurrent=True,
        on_chunk=lambda i, plan, summary, state: progress(i, summary, step=summary["env_steps"]),
    )
