"""`agent: ppo_rnn` — the POWER agent: recurrent PPO trained only inside the ensemble."""

from __future__ import annotations

from powerkit.agents.ppo.train import PPOResult, make_network, plan_ppo, train_ppo
from powerkit.config import RecurrentPPOParams


def train_power_agent(params: RecurrentPPOParams, ctx, env) -> PPOResult:
    """Train ``ctx.seeds`` agents on ``env``, an ``EnsembleBatchEnv`` with ``params.num_envs``
    envs per agent: vmapped, or one after another when ``ctx.vmap_seeds`` is off."""
    progress = ctx.progress_callback("agent", plan_ppo(params).num_chunks)
    network = make_network(params, env, recurrent=True)

    def on_chunk(i, plan, summary, state) -> bool:
        # The framework's monitor (real-env curve, hold-out early stopping) sees the params
        # first: what it measures is logged with this chunk's summary.
        stop = ctx.agent_monitor is not None and ctx.agent_monitor(summary, state.params, network)
        progress(i, summary, step=summary["env_steps"])
        return stop

    return train_ppo(params, env, ctx.key, recurrent=True, seeds=ctx.seeds, vmap_seeds=ctx.vmap_seeds,
                     on_chunk=on_chunk)
