"""`agent: ppo_rnn` — the POWER agent: recurrent PPO trained only inside the ensemble (or,
registered with ``requires: real_env``, the same PPO online in the real env)."""

from __future__ import annotations

from powerkit.agents.actor_critic import ActorCriticAgent
from powerkit.agents.base import AgentInputs
from powerkit.agents.policy import ActorCriticPolicy, TrainedAgent
from powerkit.agents.ppo.params import PPOParams
from powerkit.agents.ppo.train import plan_ppo, train_ppo


class PPOAgent(ActorCriticAgent):
    """An ``Agent``: PPO on ``inputs.batch_env(num_envs)`` with ``params.network``."""

    params: PPOParams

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

        behaviour = None
        if getattr(self.params, "bc_coef", 0.0):
            from powerkit.worldmodels.train import DeviceRows

            data = inputs.dataset if self.params.bc_episodes == 1 else inputs.dataset.best_episodes(
                self.params.bc_episodes)
            behaviour = DeviceRows.of(data, horizon=self.params.num_steps)
        return train_ppo(self.params, env, ctx.key, network=network, seeds=ctx.seeds, first_seed=ctx.first_seed,
                         vmap_seeds=ctx.vmap_seeds, on_chunk=on_chunk, behaviour=behaviour)


def make_ppo_agent(params: PPOParams, registry=None) -> PPOAgent:
    return PPOAgent(params, registry)
