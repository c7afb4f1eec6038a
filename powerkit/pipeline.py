"""The pipeline: a loop over the stages the manifest's agent needs, and the run directory.

Each finished stage leaves its output in the run directory (dataset.npz, ensemble and
agent checkpoints) and is recorded in ``stages.json``; running the same manifest again
with ``--out`` on that directory resumes after the last finished stage; ``rerun`` names a
stage to compute again, with every stage after it. The stages themselves are in ``stages.py``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import shutil
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import jax
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from powerkit.cache import DEFAULT_CACHE, StageCache
from powerkit.errors import PowerkitError
from powerkit.manifest import ResolvedManifest
from powerkit.rundir import RunLogger, atomic_write_text, describe_host, write_json
from powerkit.stages import STAGE_ORDER, STAGES, Stage, StageContext

console = Console(stderr=True)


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

    def forget(self, names: list[str]) -> None:
        if any(name in self.data for name in names):
            for name in names:
                self.data.pop(name, None)
            write_json(self.path, self.data)


def run_pipeline(
    resolved: ResolvedManifest,
    out: Path | None = None,
    show_progress: bool = True,
    cache: Path | None = DEFAULT_CACHE,
    sweep: dict[str, Any] | None = None,
    rerun: str | None = None,
) -> Path:
    """Run the stages ``resolved``'s agent needs and return the run directory.

    ``cache`` is the stage cache's folder (None disables it): a dataset or ensemble made
    from identical inputs by an earlier run is reused instead of recomputed. ``sweep``: the
    sweep cell's values (override key -> value), recorded in ``results.json`` for reports.
    ``rerun``: a stage of this run to compute again (neither loaded nor taken from the stage
    cache, whose entry it replaces), and every stage after it — e.g. ``evaluate`` after an
    upgrade that records more; the earlier ``results.json`` is kept as ``results.previous.json``.
    """
    from powerkit.xla import configure_xla, use_compilation_cache

    configure_xla()
    if cache is not None:
        use_compilation_cache(Path(cache) / "xla")
    run_dir = prepare_run_dir(resolved, out)
    record, logger, stage_cache = StageRecord(run_dir), RunLogger(run_dir), StageCache(cache)
    root_key = jax.random.PRNGKey(resolved.manifest.seed)
    progress = Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        console=console, disable=not show_progress,
    )
    env = resolved.components["env"].build(resolved.params_of("env"))
    registry = resolved.components["agent"].registry
    ctx = StageContext(env=env, key=root_key, run_dir=run_dir, logger=logger, progress=progress, registry=registry)
    stages = [stage for stage in (cls(resolved) for cls in STAGES) if stage.needed()]
    recompute = stages_from(stages, rerun)
    if recompute and (run_dir / "results.json").exists():
        # Aside first: a rerun that fails is then resumed by the next command, not skipped as finished.
        (run_dir / "results.json").replace(run_dir / "results.previous.json")
    record.forget(recompute)
    artifacts: dict[str, Any] = {}
    # What identifies the physics (library, version, backend) keys the dataset it makes.
    keys: dict[str, Any] = {"physics": env.describe()}
    with progress, contextlib.closing(logger):
        for stage in stages:
            stage_ctx = dataclasses.replace(ctx, key=jax.random.fold_in(root_key, STAGE_ORDER.index(stage.name)))
            artifacts[stage.name] = run_stage(stage, stage_ctx, artifacts, keys, record, stage_cache,
                                              recompute=stage.name in recompute)
    results = assemble_results(resolved, stages, artifacts, record, sweep, physics=keys["physics"])
    write_json(run_dir / "results.json", results)
    evaluation = results["eval"]
    seeds_text = f" × {evaluation['seeds']} seeds" if evaluation.get("seeds", 1) > 1 else ""
    console.print(
        f"[bold]{resolved.manifest.name}[/bold]: real-env return {evaluation['return_mean']:.1f} ± "
        f"{evaluation['return_std']:.1f} over {evaluation['episodes']} episodes{seeds_text} "
        f"(random policy {evaluation['random_return_mean']:.1f})"
    )
    return run_dir


def stages_from(stages: list[Stage], rerun: str | None) -> list[str]:
    """The names of ``rerun`` and the stages after it (none without ``rerun``)."""
    if rerun is None:
        return []
    names = [stage.name for stage in stages]
    if rerun not in names:
        raise PowerkitError(f"--rerun {rerun}: this run has no such stage; its stages are {', '.join(names)}")
    return names[names.index(rerun):]


def run_stage(stage: Stage, ctx: StageContext, artifacts: dict[str, Any], keys: dict[str, str],
              record: StageRecord, cache: StageCache, recompute: bool = False) -> Any:
    """One stage: loaded if this run directory finished it, copied from the stage cache if
    an earlier run made it from the same inputs, else run, saved, cached and timed
    (``recompute``: run, whatever the run directory and the cache hold)."""
    key = stage.cache_key(keys)
    if key is not None:
        keys[stage.name] = key
    if stage.resumable and record.done(stage.name) and stage.saved(ctx.run_dir):
        return stage.load(ctx, artifacts)
    if key is not None and not recompute and cache.restore(stage.name, key, ctx.run_dir, stage.files):
        record.finish(stage.name, 0.0, cached=key)
        return stage.load(ctx, artifacts)
    start = time.perf_counter()
    artifact = stage.run(ctx, artifacts)
    stage.save(ctx.run_dir, artifact)
    if key is not None:
        cache.store(stage.name, key, ctx.run_dir, stage.files, replace=recompute)
    record.finish(stage.name, time.perf_counter() - start)
    return artifact


def assemble_results(resolved: ResolvedManifest, stages: list[Stage], artifacts: dict[str, Any],
                     record: StageRecord, sweep: dict[str, Any] | None = None,
                     physics: dict[str, Any] | None = None) -> dict:
    """``results.json``: each stage's own sections, and the run's timings."""
    # ``sweep``: what tells this cell from the others ({} outside a sweep), for reports to group by.
    results: dict[str, Any] = {"name": resolved.manifest.name, "seed": resolved.manifest.seed,
                               "sweep": dict(sweep or {}), "physics": physics, "host": describe_host()}
    for stage in stages:
        results.update(stage.results(artifacts[stage.name], artifacts))
    ran = [stage.name for stage in stages if record.done(stage.name)]
    results["timings_s"] = {name: record.seconds(name) for name in ran}
    results["cached_stages"] = [name for name in ran if record.data[name].get("cached")]
    return results
