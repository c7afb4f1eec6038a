"""The stages dataset → world_models → agent → evaluate, and the run directory.

Each finished stage leaves its output in the run directory (dataset.npz, ensemble and
agent checkpoints) and is recorded in ``stages.json``; running the same manifest again
with ``--out`` on that directory resumes after the last finished stage.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import shutil
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from powerkit.cache import DEFAULT_CACHE, StageCache, stage_keys
from powerkit.errors import PowerkitError
from powerkit.manifest import ResolvedManifest
from powerkit.rundir import RunLogger, atomic_write_text, load_checkpoint, save_checkpoint, write_json

STAGES = ("dataset", "world_models", "agent", "evaluate")
console = Console(stderr=True)


@dataclass
class StageContext:
    """What a component's factory gets besides its params."""

    env: Any  # the real env adapter
    key: jax.Array
    run_dir: Path
    logger: RunLogger
    progress: Progress | None = None
    # Called by the agent after each chunk as ``agent_monitor(summary, params, network)``; it
    # may add what it measured to ``summary`` (logged with the chunk) and returns True to stop
    # training (hold-out early stopping). None when there is nothing to watch.
    agent_monitor: Callable[[dict, Any, Any], bool] | None = None
    seeds: int = 1  # agents the agent stage trains (evaluate.seeds)
    vmap_seeds: bool = True  # in one vmapped program, or one after another (evaluate.seed_parallelism)

    def progress_callback(self, stage: str, total: int | None) -> Callable[..., None]:
        """``fn(i, metrics, step=i)``: logs ``metrics`` and advances a progress bar to ``i + 1``."""
        task = self.progress.add_task(stage, total=total) if self.progress is not None else None

        def report(i: int, metrics: dict, step: int | None = None) -> None:
            self.logger.log(stage.split(":")[0], i + 1 if step is None else step, metrics)
            if task is not None:
                self.progress.update(task, completed=i + 1)

        return report


def vmap_seeds(parallelism: str) -> bool:
    """``auto``: vmap seeds on an accelerator; on a CPU run them one after another, which
    benchmarks/seeds.py measures 2.5x faster here (XLA:CPU's batched matmuls for per-seed
    GRU weights are slow)."""
    if parallelism == "auto":
        return jax.default_backend() != "cpu"
    return parallelism == "vmap"


def new_run_dir(name: str, root: Path = Path("runs")) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    run_dir = root / name / stamp
    n = 1
    while run_dir.exists():
        run_dir = root / name / f"{stamp}-{n}"
        n += 1
    return run_dir


def prepare_run_dir(resolved: ResolvedManifest, out: Path | None) -> Path:
    run_dir = Path(out) if out is not None else new_run_dir(resolved.manifest.name)
    manifest_text = resolved.to_yaml()
    existing = run_dir / "manifest.yaml"
    if run_dir.exists() and not run_dir.is_dir():
        raise PowerkitError(f"--out {run_dir}: is a file, not a directory; choose another --out")
    if existing.exists() and existing.read_text() != manifest_text:
        if StageRecord(run_dir).data:
            raise PowerkitError(
                f"{run_dir} holds a run of a different manifest; choose another --out, or delete it to start over"
            )
        # An attempt that failed before finishing any stage (a typo'd env id, a missing
        # dataset file) holds nothing to resume: its logs go, the fixed manifest starts over.
        (run_dir / "metrics.jsonl").unlink(missing_ok=True)
        shutil.rmtree(run_dir / "tensorboard", ignore_errors=True)
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(existing, manifest_text)
    return run_dir


class StageRecord:
    """``stages.json``: which stages finished and how long they took (for resume and timings)."""

    def __init__(self, run_dir: Path):
        self.path = run_dir / "stages.json"
        self.data: dict[str, dict] = json.loads(self.path.read_text()) if self.path.exists() else {}

    def done(self, stage: str) -> bool:
        return stage in self.data

    def finish(self, stage: str, seconds: float, **extra) -> None:
        self.data[stage] = {"seconds": seconds, **extra}
        write_json(self.path, self.data)

    def seconds(self, stage: str) -> float:
        return self.data[stage]["seconds"]


def run_pipeline(
    resolved: ResolvedManifest,
    out: Path | None = None,
    show_progress: bool = True,
    cache: Path | None = DEFAULT_CACHE,
) -> Path:
    """Run every stage of ``resolved`` and return the run directory.

    ``cache`` is the stage cache's folder (None disables it): a dataset or ensemble made
    from identical inputs by an earlier run is reused instead of recomputed.
    """
    run_dir = prepare_run_dir(resolved, out)
    stage_cache = StageCache(cache)
    keys = stage_keys(resolved.data)
    record = StageRecord(run_dir)
    logger = RunLogger(run_dir)
    m = resolved.manifest
    root_key = jax.random.PRNGKey(m.seed)
    stage_key = {s: jax.random.fold_in(root_key, i) for i, s in enumerate(STAGES)}
    progress = Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        console=console, disable=not show_progress,
    )
    env = resolved.components["env"].load()(resolved.params_of("env"))
    ctx = StageContext(env=env, key=root_key, run_dir=run_dir, logger=logger, progress=progress)

    def timed(stage: str, fn: Callable[[StageContext], Any]) -> Any:
        start = time.perf_counter()
        result = fn(dataclasses.replace(ctx, key=stage_key[stage]))
        return result, time.perf_counter() - start

    with progress, contextlib.closing(logger):
        # --- dataset
        from powerkit.data.transitions import Transitions

        dataset_path = run_dir / "dataset.npz"  # the full dataset, as made (and cached)
        if record.done("dataset") and dataset_path.exists():
            full_dataset = Transitions.load(dataset_path)
        elif stage_cache.restore("dataset", keys["dataset"], run_dir):
            full_dataset = Transitions.load(dataset_path)
            record.finish("dataset", 0.0, cached=keys["dataset"])
        else:
            factory = resolved.components["dataset"].load()
            full_dataset, secs = timed("dataset", lambda c: factory(resolved.params_of("dataset"), c))
            full_dataset.save(dataset_path)
            stage_cache.store("dataset", keys["dataset"], run_dir)
            record.finish("dataset", secs)
        dataset_params = resolved.params_of("dataset")
        save_to = getattr(dataset_params, "save_to", None)
        if save_to and not Path(save_to).exists():  # a cache hit or a resume skipped the factory's save
            full_dataset.save(save_to)
        ratio = float(getattr(dataset_params, "ratio", 100))
        dataset = full_dataset.subsample(ratio, int(getattr(dataset_params, "subsample_seed", 0)))

        # --- world models
        from powerkit.worldmodels.checkpoint import load_ensemble, save_ensemble

        if record.done("world_models"):
            ensemble = load_ensemble(run_dir, env)
        elif stage_cache.restore("world_models", keys["world_models"], run_dir):
            ensemble = load_ensemble(run_dir, env)
            record.finish("world_models", 0.0, cached=keys["world_models"])
        else:
            factory = resolved.components["world_model"].load()
            ensemble, secs = timed("world_models", lambda c: factory(
                resolved.params_of("world_model"), m.world_model.ensemble, c, dataset))
            save_ensemble(run_dir, ensemble)
            stage_cache.store("world_models", keys["world_models"], run_dir)
            record.finish("world_models", secs)

        # --- agent
        from powerkit.worldmodels.env import EnsembleBatchEnv, WorldModelEnv, WorldModelEnvParams

        agent_params = resolved.params_of("agent")
        sampler = resolved.components["sampler"].load()(resolved.params_of("sampler"))
        start_obs = jax.numpy.asarray(dataset.start_obs)

        def model_env(params):
            return WorldModelEnv(ensemble.spec, WorldModelEnvParams(params, start_obs), env.termination_fn,
                                 env.max_steps, env.observation_space(), env.action_space())

        batch_env = EnsembleBatchEnv(model_env(ensemble.params), sampler, agent_params.num_envs,
                                     routing=m.world_model.ensemble.routing)
        holdout = HoldoutMonitor(model_env(ensemble.holdout_params), m.agent.early_stopping, run_dir, logger,
                                 stage_key["agent"]) if ensemble.holdout_params is not None else None
        from powerkit.agents.ppo.checkpoint import load_agent, load_agent_params, save_agent

        eval_params = resolved.params_of("evaluate")
        seeds = m.evaluate.seeds
        curve = (RealEnvCurve(env, m.evaluate.curve_episodes, seeds, stage_key["agent"])
                 if m.evaluate.curve_episodes else None)
        monitors = [mon for mon in (curve, holdout) if mon is not None]
        if record.done("agent"):
            agent = load_agent(run_dir, agent_params, env, seeds=seeds)
        else:
            factory = resolved.components["agent"].load()
            # Every monitor sees every chunk (no short-circuit), then any may stop training.
            ctx.agent_monitor = (lambda summary, params, network: any(
                [mon(summary, params, network) for mon in monitors])) if monitors else None
            ctx.seeds, ctx.vmap_seeds = seeds, vmap_seeds(m.evaluate.seed_parallelism)
            agent, secs = timed("agent", lambda c: factory(agent_params, c, batch_env))
            ctx.agent_monitor, ctx.seeds, ctx.vmap_seeds = None, 1, True
            save_agent(run_dir, agent)
            if holdout is not None:
                holdout.save()
            record.finish("agent", secs)

        # --- evaluate (the selected checkpoint; with hold-out members also the last one)
        factory = resolved.components["evaluate"].load()
        holdout_result = None
        if holdout is not None:
            holdout_result = HoldoutMonitor.load(run_dir)
            selected = load_agent_params(
                run_dir / "checkpoints" / f"agent-{holdout_result['selected_step']}.msgpack", agent_params, env)
            evaluation, secs = timed("evaluate", lambda c: factory(eval_params, c, selected))
            last_eval = factory(eval_params, dataclasses.replace(ctx, key=stage_key["evaluate"]), agent)
            evaluation["checkpoint"] = f"selected (step {holdout_result['selected_step']})"
            evaluation["last_checkpoint_return_mean"] = last_eval["return_mean"]
            evaluation["last_checkpoint_step"] = agent.env_steps
        else:
            evaluation, secs = timed("evaluate", lambda c: factory(eval_params, c, agent))
            evaluation["checkpoint"] = f"last (step {agent.env_steps})"
        record.finish("evaluate", secs)
        logger.log("evaluate", agent.env_steps, {
            "return_mean": evaluation["return_mean"], "random_return_mean": evaluation["random_return_mean"]})

    results = build_results(resolved, dataset, ensemble, agent, evaluation, record, holdout_result,
                            full_transitions=len(full_dataset), ratio=ratio)
    write_json(run_dir / "results.json", results)
    seeds_text = f" × {evaluation['seeds']} seeds" if evaluation.get("seeds", 1) > 1 else ""
    console.print(
        f"[bold]{m.name}[/bold]: real-env return {evaluation['return_mean']:.1f} ± {evaluation['return_std']:.1f} "
        f"over {evaluation['episodes']} episodes{seeds_text} (random policy {evaluation['random_return_mean']:.1f})"
    )
    return run_dir


class RealEnvCurve:
    """An agent monitor that plays ``episodes`` real-env episodes per seed after each chunk.

    For learning curves and the exploitation gap only: nothing is selected or stopped on
    it, so the agent stays trained on the world models alone. It acts with the same
    stochastic policy the agent trains with, so its return and the in-model return of the
    chunk's training episodes differ by the env alone.
    """

    def __init__(self, env, episodes: int, seeds: int, key: jax.Array):
        self.env, self.episodes, self.seeds = env, episodes, seeds
        self.key = jax.random.fold_in(key, 11)
        self._evaluate = None

    def __call__(self, summary: dict, params, network) -> bool:
        from powerkit.evaluate.real_env import make_real_env_evaluator

        if self._evaluate is None:
            self._evaluate = make_real_env_evaluator(self.env, network, self.episodes, False, self.seeds)
        returns = np.asarray(self._evaluate(params, jax.random.fold_in(self.key, summary["env_steps"]))[0])
        summary["real_return_mean"] = float(returns.mean())
        if self.seeds > 1:
            summary["real_return_mean_per_seed"] = returns.mean(1).tolist()
        return False


class HoldoutMonitor:
    """The agent monitor for hold-out members: evaluates, checkpoints and selects."""

    def __init__(self, env, spec, run_dir: Path, logger: RunLogger, key: jax.Array):
        from powerkit.evaluate.holdout import EarlyStopping

        self.env, self.spec, self.run_dir, self.logger = env, spec, run_dir, logger
        self.key = jax.random.fold_in(key, 7)
        self.stopping = EarlyStopping(spec)
        self._evaluate = None

    def __call__(self, summary: dict, params, network) -> bool:
        from powerkit.evaluate.holdout import make_holdout_evaluator

        step = summary["env_steps"]
        if self._evaluate is None:
            self._evaluate = make_holdout_evaluator(self.env, network, self.spec.episodes)
        returns = np.asarray(self._evaluate(params, jax.random.fold_in(self.key, step)))
        save_checkpoint(self.run_dir / "checkpoints" / f"agent-{step}.msgpack", params)
        stop = self.stopping.observe(step, returns)
        last = self.stopping.curve[-1]
        self.logger.log("holdout", step, {"return_mean": last["mean"], "return_std": last["std"],
                                          "member_returns": last["member_returns"]})
        summary["holdout_return_mean"] = last["mean"]
        return stop

    def save(self) -> None:
        write_json(self.run_dir / "holdout.json", {
            "members": self.env.num_members, "watch": self.spec.watch, "patience": self.spec.patience,
            "selected_step": self.stopping.best_step, "reason": self.stopping.reason,
            "curve": self.stopping.curve,
        })

    @staticmethod
    def load(run_dir: Path) -> dict:
        return json.loads((run_dir / "holdout.json").read_text())


def learning_curve(history: list[dict]) -> dict[str, list]:
    """Per-chunk env steps, in-model return (training episodes) and real-env return."""
    keys = {"env_steps": "env_steps", "in_model_return": "episode_return_mean", "real_return": "real_return_mean",
            "holdout_return": "holdout_return_mean", "in_model_return_per_seed": "episode_return_mean_per_seed",
            "real_return_per_seed": "real_return_mean_per_seed"}
    return {out: [h.get(k) for h in history] for out, k in keys.items() if any(k in h for h in history)}


def build_results(resolved, dataset, ensemble, agent, evaluation, record: StageRecord, holdout=None,
                  full_transitions: int | None = None, ratio: float = 100) -> dict:
    train_loss, val_loss = np.asarray(ensemble.train_loss), np.asarray(ensemble.val_loss)
    last = agent.history[-1] if agent.history else {}
    return {
        "name": resolved.manifest.name,
        "seed": resolved.manifest.seed,
        "env": evaluation.get("env"),
        "dataset": {
            "ratio": ratio,
            "full_transitions": len(dataset) if full_transitions is None else full_transitions,
            "transitions": len(dataset),
            "start_states": int(len(dataset.start_obs)),
            "source": dataset.source,
            "behavior_returns": dataset.behavior_returns,
        },
        "world_models": {
            "members": ensemble.members,
            "train_loss": train_loss.tolist(),
            "val_loss": val_loss.tolist(),
            "train_loss_mean": float(train_loss.mean()),
            "val_loss_mean": float(val_loss.mean()),
            "val_loss_median": float(np.median(val_loss)),
            **({"holdout_members": ensemble.holdout_members,
                "holdout_train_loss": ensemble.holdout_history[-1]["train_loss"],
                "holdout_val_loss": ensemble.holdout_history[-1]["val_loss"]} if ensemble.holdout_members else {}),
        },
        **({"holdout": holdout} if holdout is not None else {}),
        "agent": {
            "env_steps": agent.env_steps,
            "in_model_return_mean": last.get("episode_return_mean"),
            "sampler": resolved.manifest.sampler.plugin,
            "seeds": agent.seeds,
            "level_visit_fraction": last.get("sampler/visit_fraction"),
            "curve": learning_curve(agent.history),
        },
        "eval": evaluation,
        "timings_s": {s: record.seconds(s) for s in STAGES if record.done(s)},
        "cached_stages": [s for s in STAGES if record.done(s) and record.data[s].get("cached")],
    }
