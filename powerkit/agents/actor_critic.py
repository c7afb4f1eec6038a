"""What the agents whose policy is an ``ActorCriticPolicy`` (PPO, bc) share: building their
registered network, and saving and restoring it as ``agent.msgpack`` (params) plus
``agent.json`` (history). Each subclass of ``ActorCriticAgent`` writes only ``train``."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp

from powerkit.agents.policy import ActorCriticPolicy, TrainedAgent
from powerkit.agents.ppo.networks import build_network
from powerkit.rundir import load_checkpoint, save_checkpoint, write_json


def init_actor_critic(network, obs_shape: tuple[int, ...], key: jax.Array):
    """The network's params for one env and one step (their structure does not depend on either)."""
    return network.init(key, network.initial_hidden(1),
                        (jnp.zeros((1, 1, *obs_shape)), jnp.zeros((1, 1), bool)))


def save_agent(run_dir: Path, agent: TrainedAgent) -> None:
    save_checkpoint(run_dir / "agent.msgpack", agent.params)
    write_json(run_dir / "agent.json", {"env_steps": agent.env_steps, "history": agent.history})


def load_agent(run_dir: Path, network, obs_shape: tuple[int, ...], seeds: int) -> TrainedAgent:
    """What ``save_agent`` wrote, for ``seeds`` agents of ``network``."""
    key = jax.random.PRNGKey(0)
    target = (init_actor_critic(network, obs_shape, key) if seeds == 1 else
              jax.vmap(lambda k: init_actor_critic(network, obs_shape, k))(jax.random.split(key, seeds)))
    history = json.loads((run_dir / "agent.json").read_text())["history"]
    return TrainedAgent(ActorCriticPolicy(network), load_checkpoint(run_dir / "agent.msgpack", target), history, seeds)


class ActorCriticAgent:
    """An ``Agent`` over ``build_network(params, env)``; subclasses implement ``train``."""

    def __init__(self, params, registry=None):
        self.params, self.registry = params, registry

    def network(self, env):
        return build_network(self.params, env, self.registry)

    def save(self, run_dir: Path, agent: TrainedAgent) -> None:
        save_agent(run_dir, agent)

    def load(self, run_dir: Path, ctx, inputs) -> TrainedAgent:
        return load_agent(run_dir, self.network(inputs.env), inputs.env.obs_shape, ctx.seeds)
