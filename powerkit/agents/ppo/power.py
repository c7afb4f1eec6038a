"""`agent: ppo_rnn` — the POWER agent: recurrent PPO trained only inside the ensemble."""

from __future__ import annotations

from powerkit.agents.ppo.train import PPOResult, make_network, plan_ppo, train_ppo
from powerkit.config import RecurrentPPOParams


def train_power_agent(params: RecurrentPPOParams, ctx, env) -> PPOResult:
    """Train on ``env`` (an ``EnsembleBatchEnv`` with ``params.num_envs`` envs)."""
    progress = ctx.progress_callback("agent", plan_ppo(params).num_chunks)
    network = make_network(params, env.num_actions, recurrent=True)

    def on_chunk(i, plan, summary, state) -> bool:
        progress(i, summary, step=summary["env_steps"])
        # The framework's monitor (hold-out evaluation, early stopping) may end training here.
        return ctx.agent_monitor is not None and ctx.agent_monitor(summary["env_steps"], state.params, network)

    return train_ppo(params, env, ctx.key, recurrent=True, on_chunk=on_chunk)
