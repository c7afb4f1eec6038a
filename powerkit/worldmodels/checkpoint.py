"""Saving and restoring a trained ensemble: ``ensemble.msgpack`` plus ``world_models.json``."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp

from powerkit.envs.spaces import ActionSpec
from powerkit.errors import PowerkitError
from powerkit.rundir import load_checkpoint, save_checkpoint, write_json
from powerkit.worldmodels.mlp import EnsembleParams, MLPSpec, Normalizer, init_layers
from powerkit.worldmodels.train import TrainedEnsemble


def save_ensemble(run_dir: Path, ensemble: TrainedEnsemble) -> None:
    save_checkpoint(run_dir / "ensemble.msgpack", ensemble.params)
    if ensemble.holdout_params is not None:
        save_checkpoint(run_dir / "ensemble_holdout.msgpack", ensemble.holdout_params)
    spec = ensemble.spec
    write_json(run_dir / "world_models.json", {
        "spec": {"obs_dim": spec.obs_dim, "action": spec.action.to_json(),
                 "hidden_sizes": list(spec.hidden_sizes), "activation": spec.activation},
        "members": ensemble.members,
        "history": ensemble.history,
        "holdout_members": ensemble.holdout_members,
        "holdout_history": ensemble.holdout_history,
    })


def load_ensemble(run_dir: Path, env) -> TrainedEnsemble:
    meta_path = run_dir / "world_models.json"
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise PowerkitError(f"{meta_path}: cannot be read ({exc}); delete the run's world_models entry "
                            "in stages.json to retrain") from exc
    s = meta["spec"]
    spec = MLPSpec(s["obs_dim"], ActionSpec.from_json(s["action"]), tuple(s["hidden_sizes"]), s["activation"])
    members = int(meta["members"])

    def target(n):
        return EnsembleParams(
            init_layers(spec, jax.random.split(jax.random.PRNGKey(0), n)),
            Normalizer(jnp.zeros(spec.obs_dim), jnp.ones(spec.obs_dim)),
            Normalizer(jnp.zeros(spec.out_dim), jnp.ones(spec.out_dim)),
        )

    params = load_checkpoint(run_dir / "ensemble.msgpack", target(members))
    ensemble = TrainedEnsemble(spec, params, members, meta["history"])
    k = int(meta.get("holdout_members", 0))
    if k:
        ensemble.holdout_params = load_checkpoint(run_dir / "ensemble_holdout.msgpack", target(k))
        ensemble.holdout_history = meta["holdout_history"]
    return ensemble
