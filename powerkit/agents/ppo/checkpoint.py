"""Saving and restoring a trained agent: ``agent.msgpack`` plus ``agent.json``."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp

from powerkit.agents.ppo.train import PPOResult, make_network, plan_ppo
from powerkit.rundir import load_checkpoint, save_checkpoint, write_json


def save_agent(run_dir: Path, agent: PPOResult) -> None:
    save_checkpoint(run_dir / "agent.msgpack", agent.params)
    write_json(run_dir / "agent.json", {"env_steps": agent.env_steps, "history": agent.history})


def load_agent_params(path: Path, params, env, recurrent: bool = True, seeds: int = 1) -> PPOResult:
    """An agent checkpoint alone (e.g. one selected by early stopping), without its history.

    ``seeds > 1``: the checkpoint holds that many agents stacked along a leading axis."""
    network = make_network(params, env, recurrent)
    hidden = network.initial_hidden(1)

    def init(key):
        return network.init(key, hidden, (jnp.zeros((1, 1, env.obs_dim)), jnp.zeros((1, 1), bool)))

    key = jax.random.PRNGKey(0)
    target = init(key) if seeds == 1 else jax.vmap(init)(jax.random.split(key, seeds))
    return PPOResult(load_checkpoint(path, target), network, plan_ppo(params), [], None, seeds)


def load_agent(run_dir: Path, params, env, recurrent: bool = True, seeds: int = 1) -> PPOResult:
    agent = load_agent_params(run_dir / "agent.msgpack", params, env, recurrent, seeds)
    agent.history = json.loads((run_dir / "agent.json").read_text())["history"]
    return agent
