"""`agent: bc` — behaviour cloning: the policy that maximises the likelihood of the
dataset's actions, trained offline on the dataset alone (requires: dataset). A real
offline baseline, and the smallest example of an agent that needs no world model."""

from __future__ import annotations

import json
from pathlib import Path

from powerkit.agents.bc.params import BCParams


class BCAgent:
    def __init__(self, params: BCParams, registry=None):
        self.params, self.registry = params, registry

    def _network(self, env):
        from powerkit.agents.ppo.networks import build_network

        return build_network(self.params, env, self.registry)

    def _init(self, network, env, key):
        import jax.numpy as jnp

        return network.init(key, network.initial_hidden(1),
                            (jnp.zeros((1, 1, *env.obs_shape)), jnp.zeros((1, 1), bool)))

    def train(self, ctx, inputs):
        import jax
        import jax.numpy as jnp
        import numpy as np
        import optax

        from powerkit.agents.policy import ActorCriticPolicy, TrainedAgent
        from powerkit.agents.seeds import seed_programs

        p, data, env = self.params, inputs.dataset, inputs.env
        network = self._network(env)
        policy = ActorCriticPolicy(network)
        n = len(data)
        batch_size = min(p.batch_size, n)
        n_batches = n // batch_size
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

        chunks = min(p.log_chunks, p.epochs)
        per_chunk = -(-p.epochs // chunks)

        def init(key):
            k_net, k_run = jax.random.split(key)
            params = self._init(network, env, k_net)
            return params, tx.init(params), k_run

        def chunk(state):
            return jax.lax.scan(epoch, state, None, per_chunk)

        seeds = ctx.seeds
        keys = jax.random.split(ctx.key, seeds) if seeds > 1 else ctx.key
        init_fn, chunk_fn = seed_programs(init, chunk, seeds, ctx.vmap_seeds)
        state = init_fn(keys)
        progress = ctx.progress_callback("agent", chunks)
        history = []
        for i in range(chunks):
            state, losses = chunk_fn(state)
            # No env steps: the dataset is all it learns from; curves count gradient updates.
            summary = {"epochs": (i + 1) * per_chunk, "updates": (i + 1) * per_chunk * n_batches,
                       "loss/bc": float(np.mean(losses[..., -1])), "env_steps": 0}
            if not np.isfinite(summary["loss/bc"]):
                from powerkit.errors import PowerkitError

                raise PowerkitError(f"agent: behaviour-cloning loss became {summary['loss/bc']} after "
                                    f"{summary['epochs']} epochs; try a lower agent.params.lr")
            stop = ctx.agent_monitor is not None and ctx.agent_monitor(summary, state[0], policy)
            history.append(summary)
            progress(i, summary)
            if stop:
                break
        return TrainedAgent(policy, state[0], history, seeds)

    def save(self, run_dir: Path, agent) -> None:
        from powerkit.rundir import save_checkpoint, write_json

        save_checkpoint(run_dir / "agent.msgpack", agent.params)
        write_json(run_dir / "agent.json", {"history": agent.history})

    def load(self, run_dir: Path, ctx, inputs):
        import jax

        from powerkit.agents.policy import ActorCriticPolicy, TrainedAgent
        from powerkit.rundir import load_checkpoint

        network = self._network(inputs.env)
        key = jax.random.PRNGKey(0)
        target = (self._init(network, inputs.env, key) if ctx.seeds == 1
                  else jax.vmap(lambda k: self._init(network, inputs.env, k))(jax.random.split(key, ctx.seeds)))
        history = json.loads((run_dir / "agent.json").read_text())["history"]
        return TrainedAgent(ActorCriticPolicy(network), load_checkpoint(run_dir / "agent.msgpack", target),
                            history, ctx.seeds)


def make_bc_agent(params: BCParams, registry=None) -> BCAgent:
    return BCAgent(params, registry)
