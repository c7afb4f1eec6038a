"""Saving and restoring a trained agent: ``agent.msgpack`` plus ``agent.json``."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp

from powerkit.agents.ppo.train import PPOResult, make_network, plan_ppo
from powerkit.rundir import load_checkpoint, save_checkpoint, write_json


def save_agent(run_dir: Path, agent: PPOResult, name: str = "agent") -> None:
    save_checkpoint(run_dir / f"{name}.msgpack", agent.params)
    write_json(run_dir / f"{name}.json", {"env_steps": agent.plan.env_steps, "history": agent.history})


def load_agent(run_dir: Path, params, env, name: str = "agent", recurrent: bool = True) -> PPOResult:
    network = make_network(params, env.num_actions, recurrent)
    hidden = network.initial_hidden(1)
    target = network.init(jax.random.PRNGKey(0), hidden, (jnp.zeros((1, 1, env.obs_dim)), jnp.zeros((1, 1), bool)))
    restored = load_checkpoint(run_dir / f"{name}.msgpack", target)
    meta = json.loads((run_dir / f"{name}.json").read_text())
    return PPOResult(restored, network, plan_ppo(params), meta["history"], None)
