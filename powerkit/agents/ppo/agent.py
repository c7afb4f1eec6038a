"""`agent: ppo_rnn` — the POWER agent: recurrent PPO trained only inside the ensemble (or,
registered with ``requires: real_env``, the same PPO online in the real env)."""

from __future__ import annotations

from pathlib import Path

from powerkit.agents.base import AgentInputs
from powerkit.agents.checkpoint import load_agent, save_agent
from powerkit.agents.policy import ActorCriticPolicy, TrainedAgent
from powerkit.agents.ppo.networks import build_network
from powerkit.agents.ppo.params import PPOParams
from powerkit.agents.ppo.train import plan_ppo, train_ppo


class PPOAgent:
    """An ``Agent``: PPO on ``inputs.batch_env(num_envs)`` with ``params.network``."""

    def __init__(self, params: PPOParams, registry=None):
        self.params, self.registry = params, registry

    def network(self, env):
        return build_network(self.params, env, self.registry)

    def train(self, ctx, inputs: AgentInputs) -> TrainedAgent:
        env = inputs.batch_env(self.params.num_envs)
        progress = ctx.progress_callback("agent", plan_ppo(self.params).num_chunks)
        network = self.network(env)
        policy = ActorCriticPolicy(network)

        def on_chunk(i, plan, summary, state) -> bool:
            # The framework's monitor (real-env curve, hold-out early stopping) sees the params
            # first: what it measures is logged with this chunk's summary.
            stop = ctx.agent_monitor is not None and ctx.agent_monitor(summary, state.params, policy)
            progress(i, summary, step=summary["env_steps"])
            return stop

        return train_ppo(self.params, env, ctx.key, network=network, seeds=ctx.seeds,
                         vmap_seeds=ctx.vmap_seeds, on_chunk=on_chunk)

    def save(self, run_dir: Path, agent: TrainedAgent) -> None:
        save_agent(run_dir, agent)

    def load(self, run_dir: Path, ctx, inputs: AgentInputs) -> TrainedAgent:
        return load_agent(run_dir, self.network(inputs.env), inputs.env.obs_shape, ctx.seeds)


def make_ppo_agent(params: PPOParams, registry=None) -> PPOAgent:
    return PPOAgent(params, registry)
