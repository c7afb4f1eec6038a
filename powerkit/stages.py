"""The pipeline's stages as small objects: dataset → world_models → agent → evaluate.

A stage names the artifacts it reads, says when it runs (``needed``), keys its output for
the stage cache, runs, saves and loads, and contributes its section of ``results.json``.
The pipeline (``pipeline.py``) is a loop over the stages the agent needs; resume, the cache,
timings and progress live there once. A new kind of agent or world model is a component,
not a new stage: the stages ask the registry's components, never a built-in by name.
"""

from __future__ import annotations

import abc
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from powerkit.cache import dataset_key, world_models_key
from powerkit.errors import PowerkitError
from powerkit.manifest import ResolvedManifest
from powerkit.rundir import RunLogger, load_checkpoint, write_json

# Stage order; a stage's PRNG key is fold_in(root, its index here), whichever stages run.
STAGE_ORDER = ("dataset", "world_models", "agent", "evaluate")


@dataclass
class StageContext:
    """What a component's factory gets besides its params."""

    env: Any  # the real env adapter
    key: jax.Array
    run_dir: Path
    logger: RunLogger
    progress: Any = None  # a rich Progress, or None
    registry: Any = None  # the registry the manifest was validated against
    # Called by the agent after each chunk as ``agent_monitor(summary, params, policy)``; it
    # may add what it measured to ``summary`` (logged with the chunk) and returns True to stop
    # training (hold-out early stopping). None when there is nothing to watch.
    agent_monitor: Callable[[dict, Any, Any], bool] | None = None
    seeds: int = 1  # agents the agent stage trains (evaluate.seeds)
    first_seed: int = 0  # the first one's index in the run's seed sequence (evaluate.first_seed)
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


class Stage(abc.ABC):
    """One stage. ``files`` are what ``save`` writes (the stage cache copies them); a stage
    with ``resumable = False`` runs again on every resume (it writes nothing to reuse)."""

    name: str = ""
    files: tuple[str, ...] = ()
    resumable: bool = True
    version: int = 1  # bump when what ``save`` writes changes: old cache entries are not reused

    def __init__(self, resolved: ResolvedManifest):
        self.resolved = resolved
        self.m = resolved.manifest

    def needed(self) -> bool:
        return True

    def cache_key(self, keys: dict[str, str]) -> str | None:
        """The stage cache's key from the config and earlier stages' keys; None: not cached."""
        return None

    @abc.abstractmethod
    def run(self, ctx: StageContext, art: dict[str, Any]) -> Any:
        """Make the stage's artifact from the earlier stages' (``art``, by stage name)."""

    def save(self, run_dir: Path, artifact: Any) -> None:
        """Write ``files`` into the run directory (a stage that keeps nothing writes nothing)."""

    def load(self, ctx: StageContext, art: dict[str, Any]) -> Any:
        """Read back what ``save`` wrote; only resumable stages are ever loaded."""
        raise PowerkitError(f"stage {self.name} keeps nothing to load; it runs again on resume")

    def saved(self, run_dir: Path) -> bool:
        return all((run_dir / f).exists() for f in self.files[:1])

    def results(self, artifact: Any, art: dict[str, Any]) -> dict[str, Any]:
        """This stage's sections of ``results.json``."""
        return {}

    def component(self, stage: str):
        """The component of ``stage`` built from its params (``factory(params[, registry])``)."""
        return self.resolved.components[stage].build(self.resolved.params_of(stage))

    def call(self, stage: str, *args):
        """Stage functions (dataset, evaluate) are called as ``factory(params, ctx, ...)``."""
        return self.resolved.components[stage].load()(self.resolved.params_of(stage), *args)


def keyed_manifest(resolved: ResolvedManifest) -> dict[str, Any]:
    """The manifest as the stage cache keys it: the cached stages' params with every default
    filled in, so a changed default (a code change) is another key, not a stale hit."""
    data = json.loads(json.dumps(resolved.data, default=str))
    for stage in ("dataset", "world_model"):
        if data.get(stage) is not None:
            data[stage]["params"] = resolved.params_of(stage).model_dump(mode="json")
    if data.get("world_model") is not None:
        data["world_model"]["ensemble"] = resolved.manifest.world_model.ensemble.model_dump(mode="json")
    return data


@dataclass
class Dataset:
    full: Any  # Transitions as made (and cached)
    train: Any  # the part the world models (or an offline agent) learn from: dataset.params.ratio
    ratio: float
    left_out: Any = None  # the rows the subsample left out (None at 100%): the world models' test rows


class DatasetStage(Stage):
    # 3: curation records whole episodes; 4: more envs where the quota holds full-length episodes
    name, files, version = "dataset", ("dataset.npz",), 4

    def needed(self):
        return "dataset" in self.resolved.requires

    def cache_key(self, keys):
        return dataset_key(keyed_manifest(self.resolved), self.version, keys.get("physics"))

    def _split(self, full) -> Dataset:
        params = self.resolved.params_of("dataset")
        save_to = getattr(params, "save_to", None)
        if save_to and not Path(save_to).exists():  # a cache hit or a resume skipped the factory's save
            full.save(save_to)
        ratio = float(getattr(params, "ratio", 100))
        train, left_out = full.subsample_split(ratio, int(getattr(params, "subsample_seed", 0)))
        return Dataset(full, train, ratio, left_out)

    def run(self, ctx, art):
        return self._split(self.call("dataset", ctx))

    def save(self, run_dir, artifact: Dataset):
        artifact.full.save(run_dir / "dataset.npz")

    def load(self, ctx, art):
        from powerkit.data.transitions import Transitions

        return self._split(Transitions.load(ctx.run_dir / "dataset.npz"))

    def results(self, d: Dataset, art):
        return {"dataset": {
            "ratio": d.ratio, "full_transitions": len(d.full), "transitions": len(d.train),
            "start_states": int(len(d.train.start_index)), "source": d.train.source,
            "behavior_returns": d.train.behavior_returns,
        }}


class WorldModelsStage(Stage):
    # 3: trained to convergence, episode split, per-split metrics; 4: a test split (rows left out)
    name, version = "world_models", 4
    files = ("world_models.json", "ensemble.msgpack", "ensemble_holdout.msgpack", "open_loop.png")

    def needed(self):
        return "world_models" in self.resolved.requires

    def cache_key(self, keys):
        return world_models_key(keyed_manifest(self.resolved), keys["dataset"], self.version)

    def run(self, ctx, art):
        world_model, data = self.component("world_model"), art["dataset"]
        if self.m.world_model.known_reward:
            # The members learn the reward less its known part; the model env adds it back.
            from powerkit.envs.reward_terms import without_reward_term

            term = known_reward_term(ctx.env)
            data = dataclasses.replace(data, train=without_reward_term(data.train, term),
                                       left_out=without_reward_term(data.left_out, term))
        ensemble = world_model.train(ctx, data.train, self.m.world_model.ensemble)
        if self.m.world_model.known_reward:
            ensemble.training["reward_modelled"] = "the reward less the env's reward_term (known_reward)"
        # A world model whose params have no test_max_transitions (a plugin's own) gets no test split.
        test_rows = int(getattr(getattr(world_model, "params", None), "test_max_transitions", 0))
        if data.left_out is not None and len(data.left_out) and test_rows:
            ensemble.measure("test", data.left_out.at_most(test_rows))
            # Below 100% the subsample keeps single rows, so its validation split has no episodes
            # to step open loop; the rows it left out still hold most of every episode.
            ensemble.measure_open_loop("test", data.left_out)
        if len(ensemble.member.obs_shape) == 3:  # frames: a picture of what the members predict
            from powerkit.pictures import open_loop_frames, write_open_loop_strip

            shown = data.left_out if data.left_out is not None and len(data.left_out) else data.train
            frames = open_loop_frames(ensemble.member, ensemble.params, shown)
            if frames is not None:
                write_open_loop_strip(ctx.run_dir / "open_loop.png", *frames)
                ensemble.training["open_loop_picture"] = "open_loop.png"
        return ensemble

    def save(self, run_dir, ensemble):
        from powerkit.worldmodels.checkpoint import save_ensemble

        save_ensemble(run_dir, ensemble)

    def load(self, ctx, art):
        from powerkit.worldmodels.checkpoint import load_ensemble

        return load_ensemble(ctx.run_dir, self.component("world_model"))

    def results(self, ensemble, art):
        return {"world_models": world_models_results(ensemble)}


def world_models_results(ensemble) -> dict[str, Any]:
    """results.json's world_models section: each number named for what it is. ``*_mse``:
    the kept params' MSE over [next_obs, reward] in the env's units on a whole split;
    ``half_mse`` the paper prototype's ½·MSE; ``normalised_mse`` per dimension over its
    variance; ``train_minibatch_loss`` is not here (it is the history's running objective).
    Splits: ``train`` and ``val`` (the episodes held out for early stopping) of the
    subsample, and ``test`` (rows of the full dataset the subsample left out, below 100%)."""
    out: dict[str, Any] = {"members": ensemble.members, **ensemble.training}
    for split, metrics in ensemble.metrics.items():
        out.update({f"{split}_{name}": value for name, value in metrics.items()})
    for split in ensemble.metrics:
        mse = np.asarray(ensemble.metrics[split]["mse"], np.float64)
        out.update({f"{split}_mse_mean": float(mse.mean()), f"{split}_mse_median": float(np.median(mse))})
    if ensemble.holdout_members:
        out.update({"holdout_members": ensemble.holdout_members,
                    **{f"holdout_{k}": v for k, v in ensemble.holdout_training.items()},
                    # Hold-out members train on the validation split: "on_val" is their own data.
                    "holdout_mse_on_val_split": ensemble.holdout_metrics["val"]["mse"],
                    "holdout_mse_on_train_split": ensemble.holdout_metrics["train"]["mse"]})
    return out


@dataclass
class Agent:
    trained: Any  # TrainedAgent
    holdout: dict | None = None  # holdout.json: the selected checkpoint and the curve


class AgentStage(Stage):
    name, files = "agent", ("agent.json",)

    def inputs(self, ctx, art):
        from powerkit.agents.base import AgentInputs

        ensemble, needs = art.get("world_models"), self.resolved.requires
        sampler = self.component("sampler") if "sampler" in needs else None
        return AgentInputs(env=ctx.env, dataset=art["dataset"].train if "dataset" in art else None,
                           world_models=ensemble, sampler=sampler,
                           batch_env=lambda n: self._batch_env(ctx, art, sampler, n))

    def _batch_env(self, ctx, art, sampler, num_envs: int):
        if "world_models" in self.resolved.requires:
            from powerkit.samplers.dr import make_dr
            from powerkit.worldmodels.env import EnsembleBatchEnv

            # An agent that steps in the ensemble without asking for a sampler gets DR.
            sampler = sampler if sampler is not None else make_dr(None)
            env = agent_model_env(self.m, ctx, art, holdout=False)
            return EnsembleBatchEnv(env, sampler, num_envs, routing=self.m.world_model.ensemble.routing)
        if "real_env" in self.resolved.requires:
            from powerkit.agents.ppo.batch_env import GymnaxBatchEnv

            return GymnaxBatchEnv(ctx.env, num_envs)
        raise PowerkitError(f"agent '{self.m.agent.plugin}' asked for an env to step but requires neither "
                         "world_models nor real_env")

    def _monitors(self, ctx, art) -> list:
        from powerkit.evaluate.monitors import HoldoutMonitor, RealEnvCurve

        ensemble, monitors = art.get("world_models"), []
        if self.m.evaluate.curve_episodes:
            monitors.append(RealEnvCurve(ctx.env, self.m.evaluate.curve_episodes, self.m.evaluate.seeds, ctx.key))
        if ensemble is not None and ensemble.holdout_params is not None:
            # Hold-out returns stand in for real ones (selection, the gap): whole episodes.
            env = agent_model_env(self.m, ctx, art, holdout=True, whole_episodes=True)
            monitors.append(HoldoutMonitor(env, self.m.agent.early_stopping, ctx.run_dir, ctx.logger, ctx.key,
                                           self.m.evaluate.seeds))
        return monitors

    def run(self, ctx, art):
        monitors = self._monitors(ctx, art)
        # Every monitor sees every chunk (no short-circuit), then any may stop training.
        monitor = (lambda summary, params, policy: any([mon(summary, params, policy) for mon in monitors])) \
            if monitors else None
        ctx = dataclasses.replace(ctx, agent_monitor=monitor, seeds=self.m.evaluate.seeds,
                                  first_seed=self.m.evaluate.first_seed, vmap_seeds=vmap_seeds(self.m.evaluate.seed_parallelism))
        trained = self.component("agent").train(ctx, self.inputs(ctx, art))
        holdout = next((mon.result() for mon in monitors if hasattr(mon, "result")), None)
        return Agent(trained, holdout)

    def save(self, run_dir, agent: Agent):
        self.component("agent").save(run_dir, agent.trained)
        if agent.holdout is not None:
            write_json(run_dir / "holdout.json", agent.holdout)

    def load(self, ctx, art):
        ctx = dataclasses.replace(ctx, seeds=self.m.evaluate.seeds)
        trained = self.component("agent").load(ctx.run_dir, ctx, self.inputs(ctx, art))
        holdout_file = ctx.run_dir / "holdout.json"
        return Agent(trained, json.loads(holdout_file.read_text()) if holdout_file.exists() else None)

    def results(self, agent: Agent, art):
        from powerkit.evaluate.monitors import learning_curve

        trained = agent.trained
        last = trained.history[-1] if trained.history else {}
        sampler = self.m.sampler.plugin if self.m.sampler is not None and "sampler" in self.resolved.requires else None
        # Episodes started in each level over the whole run: the chunks' counts added up (a
        # seed mean with several seeds); None where the agent stepped no level-sampled env.
        started = [h["sampler/episodes_started"] for h in trained.history if "sampler/episodes_started" in h]
        return {
            **({"holdout": agent.holdout} if agent.holdout is not None else {}),
            "agent": {
                "plugin": self.m.agent.plugin,
                "trained_in": trained_in(self.resolved.requires),
                "env_steps": trained.env_steps,
                "in_model_return_mean": last.get("episode_return_mean"),
                "sampler": sampler,
                "seeds": trained.seeds,
                "first_seed": self.m.evaluate.first_seed,
                "level_visit_fraction": last.get("sampler/visit_fraction"),
                "episodes_started_per_level": np.sum(np.asarray(started, np.float64), 0).tolist() if started else None,
                "sampler_weights_last": last.get("sampler/weights_last"),
                "curve": learning_curve(trained.history),
            },
        }


def trained_in(requires: frozenset[str]) -> str:
    """Where an agent learned: ``world_models`` (POWER), ``real_env`` (an online baseline,
    the report's reference line) or ``dataset`` (offline, e.g. bc)."""
    if "world_models" in requires:
        return "world_models"
    return "real_env" if "real_env" in requires else "dataset"


class EvaluateStage(Stage):
    """The selected checkpoint (with hold-out members; there also the last one), or the last."""

    name, resumable = "evaluate", False

    def run(self, ctx, art):
        def evaluate(trained):
            return self.call("evaluate", ctx, trained)

        agent: Agent = art["agent"]
        trained = agent.trained
        if agent.holdout is None:
            evaluation = evaluate(trained)
            evaluation["checkpoint"] = f"last (step {trained.env_steps})"
        else:
            steps = selected_steps(agent.holdout, trained)
            selected = dataclasses.replace(trained, params=selected_params(ctx.run_dir, trained, steps))
            evaluation = evaluate(selected)
            evaluation["checkpoint"] = (f"selected (step {steps[0]})" if len(steps) == 1 else
                                        f"selected (steps {', '.join(map(str, steps))})")
            last = evaluate(trained)
            evaluation["last_checkpoint_return_mean"] = last["return_mean"]
            # Per seed and aggregated too, so that selection and the last checkpoint compare with CIs.
            # An evaluate plugin need not report these (only return_mean is required).
            for key in ("return_mean_sampled", "seed_return_means", "aggregate", "seed_forward_velocity_means"):
                if key in last:
                    evaluation[f"last_checkpoint_{key}"] = last[key]
            evaluation["last_checkpoint_step"] = trained.env_steps
        episodes = self.m.evaluate.imagined_episodes
        if episodes and "world_models" in art and "dataset" in art:
            from powerkit.evaluate.imagined import imagined_references

            # The evaluated params in the members the agent trained in, beside the real returns.
            evaluated = selected if agent.holdout is not None else trained
            evaluation["imagined"] = imagined_references(
                agent_model_env(self.m, ctx, art, holdout=False, whole_episodes=True), evaluated, ctx.key, episodes,
                bool(evaluation.get("deterministic", True)), evaluation)
        logged = ("return_mean", "return_mean_sampled", "random_return_mean")
        ctx.logger.log("evaluate", trained.env_steps, {k: evaluation[k] for k in logged if k in evaluation})
        return evaluation

    def results(self, evaluation, art):
        return {"env": evaluation.get("env"), "eval": evaluation}


STAGES: tuple[type[Stage], ...] = (DatasetStage, WorldModelsStage, AgentStage, EvaluateStage)


def selected_steps(holdout: dict, trained) -> list[int]:
    """The checkpoint step hold-out selection chose for each seed (``holdout.json``; a run
    written before several seeds were allowed has ``selected_step`` alone). A seed that
    reached no evaluation interval keeps its last params."""
    steps = holdout.get("selected_steps") or [holdout["selected_step"]]
    return [trained.env_steps if step is None else int(step) for step in steps]


def selected_params(run_dir: Path, trained, steps: list[int]):
    """``trained.params`` with seed ``s`` taken from the checkpoint of ``steps[s]`` (each
    checkpoint holds every seed; the last params need no file)."""
    def at(step):
        if step == trained.env_steps and not (run_dir / "checkpoints" / f"agent-{step}.msgpack").exists():
            return trained.params
        return load_checkpoint(run_dir / "checkpoints" / f"agent-{step}.msgpack", trained.params)

    loaded = {step: at(step) for step in set(steps)}
    if trained.seeds == 1:
        return loaded[steps[0]]
    return jax.tree.map(lambda *leaves: jnp.stack([leaf[s] for s, leaf in enumerate(leaves)]),
                        *[loaded[step] for step in steps])


def agent_model_env(m, ctx, art, holdout: bool, whole_episodes: bool = False):
    """The ensemble's (or its hold-out members') env as the manifest ``m`` has the agent see it;
    ``whole_episodes``: without ``world_model.episode_steps``, for evaluators that set imagined
    returns beside real ones."""
    return model_env(ctx.env, art["world_models"], art["dataset"].train, holdout=holdout,
                     project=m.world_model.project_observations, data_bounds_margin=m.world_model.data_bounds_margin,
                     start_states=m.world_model.start_states,
                     episode_steps=None if whole_episodes else m.world_model.episode_steps,
                     known_reward=m.world_model.known_reward)


def known_reward_term(real_env):
    """The real env's ``reward_term`` (``world_model.known_reward``); an error if it has none
    (``validate`` reports it first for the built-in envs)."""
    term = getattr(real_env, "reward_term", None)
    if term is None:
        raise PowerkitError(f"world_model.known_reward: env {real_env.env_id} has no known reward term (a "
                            "reward_term component named by its env id): set world_model.known_reward: false")
    return term


def model_env(real_env, ensemble, dataset, holdout: bool, project: bool = True,
              data_bounds_margin: float | None = None, start_states: str = "episode_starts",
              episode_steps: int | None = None, known_reward: bool = False):
    """A ``WorldModelEnv`` over the ensemble's members (or its hold-out members), starting
    from the dataset's episode starts, ending by the real env's rules, its predictions kept
    inside the observation space (``project``) and, with ``data_bounds_margin``, inside
    the dataset's box widened by that fraction; ``start_states="all"``: episodes start from
    any observation of the dataset instead of its episode starts; ``episode_steps``: episodes
    truncated after that many steps (at most the real env's time limit); ``known_reward``:
    the members predict the reward less the env's ``reward_term``, which the env adds."""
    import jax.numpy as jnp

    from powerkit.envs.projection import ObservationProjection
    from powerkit.worldmodels.env import WorldModelEnv, WorldModelEnvParams

    params = ensemble.holdout_params if holdout else ensemble.params
    space = real_env.observation_space()
    projection = ObservationProjection.for_env(real_env.env_id, space) if project else None
    if projection is not None and data_bounds_margin is not None:
        if len(real_env.obs_shape) != 1:
            raise PowerkitError("world_model.data_bounds_margin: a box per observation dimension is for vector "
                                f"observations; {real_env.env_id}'s are frames {list(real_env.obs_shape)}")
        # The rows' own frames: a subsample shares the full dataset's frames, rows it left out included.
        seen = np.unique(np.concatenate([dataset.obs_index, dataset.next_index]))
        projection = projection.within_data(dataset.frames[seen], data_bounds_margin)
    # Observations as the rows see them (stacks of frames on a pixel env), uint8 pixels kept uint8.
    starts = dataset.start_obs if start_states == "episode_starts" else dataset.observe(np.unique(dataset.obs_index))
    return WorldModelEnv(ensemble.member, WorldModelEnvParams(params, jnp.asarray(starts)),
                         real_env.termination_fn, min(real_env.max_steps, episode_steps or real_env.max_steps),
                         space, real_env.action_space(),
                         projection=projection,
                         forward_velocity_index=getattr(real_env, "forward_velocity_index", None),
                         reward_term=known_reward_term(real_env) if known_reward else None)


