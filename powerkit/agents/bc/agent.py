"""`agent: bc` — behaviour cloning: the policy that maximises the likelihood of the
dataset's actions, trained offline on the dataset alone (requires: dataset). A real
offline baseline, and the smallest example of an agent that needs no world model."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax

from powerkit.agents.actor_critic import ActorCriticAgent, init_actor_critic
from powerkit.agents.base import AgentInputs
from powerkit.agents.bc.params import BCParams
from powerkit.agents.policy import ActorCriticPolicy, TrainedAgent
from powerkit.agents.seeds import seed_keys, seed_programs
from powerkit.errors import PowerkitError


class BCAgent(ActorCriticAgent):
    """An ``Agent``: the registered ``params.network`` fitted to the dataset's actions."""

    params: BCParams

    def train(self, ctx, inputs: AgentInputs) -> TrainedAgent:
        p, data, env = self.params, inputs.dataset, inputs.env
        if p.bc_episodes < 1:
            data = data.best_episodes(p.bc_episodes)
        network = self.network(env)
        policy = ActorCriticPolicy(network)
        n = len(data)
        batch_size = min(p.batch_size, n)
        n_batches = n // batch_size
        # Observations are gathered by index from the frames, each stored once.
        frames, obs_index = jnp.asarray(data.frames), jnp.asarray(data.obs_index)
        actions = jnp.asarray(data.action)
        tx = optax.adam(p.lr)

        def loss_fn(params, idx):
            obs = frames[obs_index[idx]]
            _, pi, _ = network.apply(params, network.initial_hidden(idx.shape[0]),
                                     (obs[None], jnp.zeros((1, idx.shape[0]), bool)))
            return -pi.log_prob(actions[idx][None]).mean()

        def epoch(carry, _):
            params, opt_state, key = carry
            key, k_perm = jax.random.split(key)
            batches = jax.random.permutation(k_perm, n)[: n_batches * batch_size].reshape(n_batches, batch_size)

            def step(c, idx):
                params, opt_state = c
                loss, grads = jax.value_and_grad(loss_fn)(params, idx)
                updates, opt_state = tx.update(grads, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), loss

            (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), batches)
            return (params, opt_state, key), losses.mean()

        # Equal chunks keep one compiled program; the epochs are rounded up to whole chunks.
        per_chunk = math.ceil(p.epochs / min(p.log_chunks, p.epochs))
        chunks = math.ceil(p.epochs / per_chunk)

        def init(key):
            k_net, k_run = jax.random.split(key)
            params = init_actor_critic(network, env.obs_shape, k_net)
            return params, tx.init(params), k_run

        def chunk(state):
            return jax.lax.scan(epoch, state, None, per_chunk)

        seeds = ctx.seeds
        init_fn, chunk_fn = seed_programs(init, chunk, seeds, ctx.vmap_seeds)
        state = init_fn(seed_keys(ctx.key, seeds, ctx.first_seed))
        progress = ctx.progress_callback("agent", chunks)
        history = []
        for i in range(chunks):
            state, losses = chunk_fn(state)
            # No env steps: the dataset is all it learns from; curves count gradient updates.
            summary = {"epochs": (i + 1) * per_chunk, "updates": (i + 1) * per_chunk * n_batches,
                       "loss/bc": float(np.mean(losses[..., -1])), "env_steps": 0}
            if not np.isfinite(summary["loss/bc"]):
                raise PowerkitError(f"agent: behaviour-cloning loss became {summary['loss/bc']} after "
                                    f"{summary['epochs']} epochs; try a lower agent.params.lr")
            stop = ctx.agent_monitor is not None and ctx.agent_monitor(summary, state[0], policy)
            history.append(summary)
            progress(i, summary)
            if stop:
                break
        return TrainedAgent(policy, state[0], history, seeds)


def make_bc_agent(params: BCParams, registry=None) -> BCAgent:
    return BCAgent(params, registry)
