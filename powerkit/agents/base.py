"""The agent contract: what an `agent` component's factory returns, and what it is given.

An agent declares at registration what it needs (``registry.add("agent", ..., requires=
{...})``, a subset of ``dataset``, ``world_models``, ``sampler``, ``real_env``); the
pipeline runs exactly the stages that provide those and hands them over as ``AgentInputs``.
Whatever it trains, it returns a ``TrainedAgent`` (a ``Policy`` and its params), which is
all that evaluation and the monitors use.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Protocol

from powerkit.agents.policy import TrainedAgent


@dataclass
class AgentInputs:
    """What the pipeline provides; a field is None when the agent did not require it."""

    env: Any  # the real env (an ``Env``): its spaces always; stepping it only with `real_env`
    dataset: Any = None  # ``Transitions`` the world models trained on (``dataset``)
    world_models: Any = None  # ``TrainedEnsemble`` (``world_models``)
    sampler: Any = None  # ``Sampler`` choosing members (``sampler``)
    # ``batch_env(num_envs) -> BatchEnv``: what an on-policy agent trains in — the ensemble
    # under the sampler (``world_models``), else the real env (``real_env``).
    batch_env: Callable[[int], Any] | None = None


class Agent(Protocol):
    def train(self, ctx, inputs: AgentInputs) -> TrainedAgent:
        """Train ``ctx.seeds`` agents (``ctx.vmap_seeds``: in one vmapped program). After each
        chunk of training call ``ctx.agent_monitor(summary, params, policy)`` when it is set
        and stop if it returns True; log with ``ctx.progress_callback``."""

    def save(self, run_dir: Path, agent: TrainedAgent) -> None:
        """Write the trained agent into ``run_dir`` (no pickle)."""

    def load(self, run_dir: Path, ctx, inputs: AgentInputs) -> TrainedAgent:
        """Read back what ``save`` wrote (``ctx.seeds`` agents)."""
