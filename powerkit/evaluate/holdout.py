"""Hold-out members as an early-stopping signal that never touches the real env (§4.3).

At every evaluation interval the agent is rolled out in each hold-out member; the mean and
the spread of the per-member returns are recorded, and ``EarlyStopping`` picks the
checkpoint to keep: a rising spread across hold-out members is the paper's sign that the
policy is overfitting the training members.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import jax
import numpy as np

from powerkit.agents.policy import Policy
from powerkit.evaluate.imagined import make_members_episodes
from powerkit.manifest import EarlyStoppingSpec
from powerkit.worldmodels.env import WorldModelEnv


def make_holdout_evaluator(env: WorldModelEnv, policy: Policy, episodes: int) -> Callable[[Any, jax.Array], jax.Array]:
    """``(agent_params, key) -> [K]``: mean return of ``episodes`` whole episodes in each of
    the env's K members (no level changes), acting deterministically."""
    evaluate = make_members_episodes(env, policy, episodes, True)
    return lambda agent_params, key: evaluate(agent_params, key)[0]


@dataclass
class EarlyStopping:
    """Host-side checkpoint selection; ``observe`` returns True when training should stop."""

    spec: EarlyStoppingSpec
    curve: list[dict] = field(default_factory=list)
    best_value: float = -np.inf
    best_step: int | None = None
    since_best: int = 0
    stopped_early: bool = False

    def observe(self, step: int, member_returns: np.ndarray) -> bool:
        mean, std = float(np.mean(member_returns)), float(np.std(member_returns))
        value = mean - std if self.spec.watch == "holdout_lcb" else mean
        self.curve.append({"step": step, "mean": mean, "std": std, self.spec.watch: value,
                           "member_returns": [float(r) for r in member_returns]})
        if self.stopped_early:
            # Other seeds train on (HoldoutMonitor); this one's choice stands as when it stopped.
            return True
        if value > self.best_value:
            self.best_value, self.best_step, self.since_best = value, step, 0
        else:
            self.since_best += 1
        if self.spec.patience is not None and self.since_best >= self.spec.patience:
            self.stopped_early = True
        return self.stopped_early

    @property
    def reason(self) -> str:
        if self.best_step is None:
            return "no evaluation interval was reached"
        how = f"best {self.spec.watch} = {self.best_value:.2f} at step {self.best_step}"
        if self.stopped_early:
            return f"{how}; stopped after {self.spec.patience} intervals without improvement"
        return f"{how}; trained to the end"
