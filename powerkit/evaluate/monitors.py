"""Agent monitors: called after every training chunk with ``(summary, params, policy)``.

They see only the ``Policy`` and its params, so they watch any agent that reports chunks.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from powerkit.rundir import RunLogger, save_checkpoint


class RealEnvCurve:
    """Plays ``episodes`` real-env episodes per seed after each chunk.

    For learning curves and the exploitation gap only: nothing is selected or stopped on
    it, so the agent stays trained on the world models alone. It acts with the same
    stochastic policy the agent trains with, so its return and the in-model return of the
    chunk's training episodes differ by the env alone.
    """

    def __init__(self, env, episodes: int, seeds: int, key: jax.Array):
        self.env, self.episodes, self.seeds = env, episodes, seeds
        self.key = jax.random.fold_in(key, 11)
        self._evaluate = None

    def __call__(self, summary: dict, params, policy) -> bool:
        from powerkit.evaluate.episodes import host_env_episodes
        from powerkit.evaluate.real_env import make_real_env_evaluator

        if self._evaluate is None and hasattr(self.env, "host_step"):
            # A pixel env draws its frames on the host: the host loop, between chunks.
            self._evaluate = lambda p, key: host_env_episodes(self.env, policy, p, key, self.episodes, False,
                                                              self.seeds)
        elif self._evaluate is None:
            self._evaluate = make_real_env_evaluator(self.env, policy, self.episodes, False, self.seeds)
        # Each chunk its own episodes: keyed by env steps, or by updates for an offline agent.
        step = summary.get("updates", summary["env_steps"])
        returns = np.asarray(self._evaluate(params, jax.random.fold_in(self.key, step)).returns)
        summary["real_return_mean"] = float(returns.mean())
        if self.seeds > 1:
            summary["real_return_mean_per_seed"] = returns.mean(1).tolist()
        return False


class HoldoutMonitor:
    """Hold-out members: evaluates the policy in each, checkpoints it, selects (§4.3).

    With ``seeds > 1`` the params carry a leading seed axis: each seed is evaluated and
    selected on its own (its own ``EarlyStopping``), one checkpoint file per chunk holds
    every seed, and training stops only when every seed's patience has run out (the seeds
    step chunk by chunk together, vmapped or in a loop).
    """

    def __init__(self, env, spec, run_dir: Path, logger: RunLogger, key: jax.Array, seeds: int = 1):
        from powerkit.evaluate.holdout import EarlyStopping

        self.env, self.spec, self.run_dir, self.logger, self.seeds = env, spec, run_dir, logger, seeds
        self.key = jax.random.fold_in(key, 7)
        self.stopping = [EarlyStopping(spec) for _ in range(seeds)]
        self._evaluate = None

    def __call__(self, summary: dict, params, policy) -> bool:
        from powerkit.evaluate.holdout import make_holdout_evaluator

        step = summary["env_steps"]
        if self._evaluate is None:
            self._evaluate = make_holdout_evaluator(self.env, policy, self.spec.episodes)
        key = jax.random.fold_in(self.key, step)
        # Every seed on the same key: the same hold-out start states, so seeds compare.
        per_seed = [params] if self.seeds == 1 else [jax.tree.map(lambda x, s=s: x[s], params)
                                                     for s in range(self.seeds)]
        returns = [np.asarray(self._evaluate(p, key)) for p in per_seed]
        save_checkpoint(self.run_dir / "checkpoints" / f"agent-{step}.msgpack", params)
        stops = [stopping.observe(step, r) for stopping, r in zip(self.stopping, returns)]
        last = [stopping.curve[-1] for stopping in self.stopping]
        means = [point["mean"] for point in last]
        logged = {"return_mean": float(np.mean(means)), "return_std": float(np.mean([p["std"] for p in last])),
                  "member_returns": np.mean([p["member_returns"] for p in last], 0).tolist()}
        if self.seeds > 1:
            logged["return_mean_per_seed"] = means
            summary["holdout_return_mean_per_seed"] = means
        self.logger.log("holdout", step, logged)
        summary["holdout_return_mean"] = logged["return_mean"]
        return all(stops)

    @property
    def selected_steps(self) -> list[int | None]:
        return [stopping.best_step for stopping in self.stopping]

    def result(self) -> dict:
        """What ``holdout.json`` holds: the selected step, why, and the curve; with several
        seeds ``selected_steps`` and, per seed, its own step, reason and curve."""
        out = {"members": self.env.num_members, "watch": self.spec.watch, "patience": self.spec.patience,
               "selected_steps": self.selected_steps}
        if self.seeds == 1:
            only = self.stopping[0]
            return {**out, "selected_step": only.best_step, "reason": only.reason, "curve": only.curve}
        return {**out, "seeds": self.seeds,
                "per_seed": [{"selected_step": s.best_step, "reason": s.reason, "curve": s.curve}
                             for s in self.stopping]}


def learning_curve(history: list[dict]) -> dict[str, list]:
    """Per-chunk env steps, in-model return (training episodes) and real-env return."""
    keys = {"env_steps": "env_steps", "updates": "updates", "in_model_return": "episode_return_mean",
            "real_return": "real_return_mean",
            "holdout_return": "holdout_return_mean", "holdout_return_per_seed": "holdout_return_mean_per_seed",
            "in_model_return_per_seed": "episode_return_mean_per_seed",
            "real_return_per_seed": "real_return_mean_per_seed"}
    return {out: [h.get(k) for h in history] for out, k in keys.items() if any(k in h for h in history)}
