"""Saving and restoring a trained ensemble: ``ensemble.msgpack`` plus ``world_models.json``."""

from __future__ import annotations

import json
from pathlib import Path

from powerkit.errors import PowerkitError
from powerkit.rundir import load_checkpoint, save_checkpoint, write_json
from powerkit.worldmodels.train import EnsembleWorldModel, TrainedEnsemble

FILES = ("ensemble.msgpack", "ensemble_holdout.msgpack", "world_models.json")


def save_ensemble(run_dir: Path, ensemble: TrainedEnsemble) -> None:
    save_checkpoint(run_dir / "ensemble.msgpack", ensemble.params)
    if ensemble.holdout_params is not None:
        save_checkpoint(run_dir / "ensemble_holdout.msgpack", ensemble.holdout_params)
    write_json(run_dir / "world_models.json", {
        "member": ensemble.member.to_json(),
        "members": ensemble.members,
        "history": ensemble.history,
        "training": ensemble.training,
        "metrics": ensemble.metrics,
        "holdout_members": ensemble.holdout_members,
        "holdout_history": ensemble.holdout_history,
        "holdout_training": ensemble.holdout_training,
        "holdout_metrics": ensemble.holdout_metrics,
    })


def load_ensemble(run_dir: Path, world_model: EnsembleWorldModel) -> TrainedEnsemble:
    meta_path = run_dir / "world_models.json"
    try:
        meta = json.loads(meta_path.read_text())
        member = world_model.member_from_json(meta["member"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise PowerkitError(f"{meta_path}: cannot be read ({type(exc).__name__}: {exc}); delete the run's "
                            "world_models entry in stages.json to retrain") from exc
    members = int(meta["members"])
    params = load_checkpoint(run_dir / "ensemble.msgpack", world_model.restore_target(member, members))
    if "metrics" not in meta:
        raise PowerkitError(f"{meta_path}: written by an older powerkit (no per-split metrics); delete the "
                            "run's world_models entry in stages.json to retrain")
    ensemble = TrainedEnsemble(member, params, members, meta["history"], meta["training"], meta["metrics"])
    k = int(meta.get("holdout_members", 0))
    if k:
        ensemble.holdout_params = load_checkpoint(run_dir / "ensemble_holdout.msgpack",
                                                  world_model.restore_target(member, k))
        ensemble.holdout_history = meta["holdout_history"]
        ensemble.holdout_training, ensemble.holdout_metrics = meta["holdout_training"], meta["holdout_metrics"]
    return ensemble
