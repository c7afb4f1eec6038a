"""Stage caching: a stage's output is keyed by the hash of the config that made it.

The dataset depends on the env, the dataset section and the seed; the world models on
that plus the world-model section. A second run (another sampler, another agent setting)
whose inputs to a stage are identical copies the stage's files instead of recomputing
them. Entries are written to a temporary folder and renamed, so a crash never leaves half
of one.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

from powerkit import __version__

DEFAULT_CACHE = Path("runs") / ".cache"
SUBSAMPLE_KEYS = ("ratio", "subsample_seed")  # dataset params that only pick a subsample
NOT_THE_DATA_KEYS = ("save_to",)  # dataset params that change where a copy goes, not the data


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:20]


def dataset_key(data: dict, version: int = 1, physics: dict | None = None) -> str:
    """The full dataset's key (the ratio picks the world models' part of it later).
    ``physics``: the env's ``describe()`` (library, version, backend), so a dataset made
    by another Brax or gymnax version is made again rather than served from the cache."""
    full = dict(data["dataset"])
    full["params"] = {k: _with_file_content(v) for k, v in dict(full.get("params") or {}).items()
                      if k not in SUBSAMPLE_KEYS + NOT_THE_DATA_KEYS}
    key = {"powerkit": __version__, "seed": data.get("seed", 0), "env": data["env"], "dataset": full}
    if physics is not None:
        key["physics"] = physics
    return _digest(key if version == 1 else {**key, "format": version})


# world_model.params keys added after ensembles were cached, with the value that trains as
# before they existed (conv_latent's reward head on the transition).
PARAMS_ADDED_LATER = {"reward_input": "transition"}


def world_models_key(data: dict, dataset: str, version: int = 1) -> str:
    """The ensemble's key: its dataset's key, the subsample it trains on, its own section."""
    params = dict(data["dataset"].get("params") or {})
    ratio = params.get("ratio", 100)
    subsample = {} if ratio >= 100 else {"ratio": ratio, "subsample_seed": params.get("subsample_seed", 0)}
    # routing and projection change how the agent's envs step, not what is trained.
    world_model = {k: v for k, v in dict(data["world_model"]).items()
                   if k not in ("project_observations", "data_bounds_margin", "start_states", "episode_steps")}
    if not world_model.get("known_reward"):  # off: the keys of ensembles trained before it existed
        world_model.pop("known_reward", None)
    # Params added later, at the value that behaves as before they existed: the old keys.
    params = {k: v for k, v in dict(world_model.get("params") or {}).items()
              if PARAMS_ADDED_LATER.get(k, object()) != v}
    if world_model.get("params") is not None:
        world_model["params"] = params
    ensemble = {k: v for k, v in dict(world_model.get("ensemble") or {}).items() if k != "routing"}
    world_model["ensemble"] = ensemble
    key = {"dataset": dataset, "subsample": subsample, "world_model": world_model}
    return _digest(key if version == 1 else {**key, "format": version})


def stage_keys(data: dict) -> dict[str, str]:
    """Cache keys of the cacheable stages for manifest ``data`` (the pipeline passes
    ``stages.keyed_manifest``: defaults filled in; a manifest without a world_model section
    has no world_models key)."""
    from powerkit.stages import DatasetStage, WorldModelsStage

    if data.get("dataset") is None:
        return {}
    keys = {"dataset": dataset_key(data, DatasetStage.version)}
    if data.get("world_model") is not None:
        keys["world_models"] = world_models_key(data, keys["dataset"], WorldModelsStage.version)
    return keys


def _with_file_content(value):
    """A param naming an existing file is keyed by the file's contents too, so a dataset file
    replaced at the same path is read again instead of served stale from the cache."""
    if not isinstance(value, str) or not value:
        return value
    try:
        path = Path(value).expanduser()
        if not path.is_file():
            return value  # the loader reports a missing file; nothing to fingerprint
        digest = hashlib.sha256()
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    except OSError:
        return value
    return {"path": value, "sha256": digest.hexdigest()}


class StageCache:
    def __init__(self, root: Path | None):
        self.root = Path(root) if root is not None else None

    def _entry(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def restore(self, stage: str, key: str, run_dir: Path, files: tuple[str, ...]) -> bool:
        """Copy a cached stage's files into ``run_dir``; False when there is no entry."""
        if self.root is None:
            return False
        entry = self._entry(stage, key)
        if not (entry / "complete").exists():
            return False
        for name in files:
            if (entry / name).exists():
                shutil.copy2(entry / name, run_dir / name)
        return True

    def store(self, stage: str, key: str, run_dir: Path, files: tuple[str, ...], replace: bool = False) -> None:
        """Copy ``files`` from ``run_dir`` into the entry; an entry already complete is kept
        unless ``replace`` (a stage computed again on purpose: ``run --rerun``)."""
        if self.root is None:
            return
        entry = self._entry(stage, key)
        if (entry / "complete").exists() and not replace:
            return
        entry.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=entry.parent, prefix=f".{key}."))
        try:
            for name in files:
                if (run_dir / name).exists():
                    shutil.copy2(run_dir / name, tmp / name)
            (tmp / "complete").write_text(str(run_dir) + "\n")
            if entry.exists():  # a directory cannot be replaced in one rename: move the old one aside
                stale = Path(tempfile.mkdtemp(dir=entry.parent, prefix=f".{key}.stale.")) / key
                os.replace(entry, stale)
                shutil.rmtree(stale.parent, ignore_errors=True)
            os.replace(tmp, entry)
        except OSError:
            # Another run stored the same entry first; theirs is as good as ours.
            shutil.rmtree(tmp, ignore_errors=True)
