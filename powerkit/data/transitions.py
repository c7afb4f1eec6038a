"""The dataset container: transitions plus the episode start observations.

Stored as a plain ``.npz`` (``allow_pickle=False`` on load): a dataset is made once and
reused, and a corrupt or foreign file is an error that names the file and the problem.
"""

from __future__ import annotations

import os
import tempfile
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from powerkit.errors import PowerkitError
from powerkit.rundir import new_file_mode

FORMAT_VERSION = 1
ARRAY_KEYS = ("obs", "action", "reward", "next_obs", "terminated", "start_obs")


def _action_array(action: np.ndarray) -> np.ndarray:
    """Discrete actions as int32 [N]; continuous ones (float, [N, d]) as float32."""
    if np.issubdtype(action.dtype, np.floating):
        return action.astype(np.float32).reshape(len(action), -1)
    return action.astype(np.int32)


@dataclass(frozen=True)
class Transitions:
    """``(s, a, r, s', terminated)`` rows, shuffled at transition level, and start states."""

    obs: np.ndarray  # [N, obs_dim] float32
    action: np.ndarray  # [N] int32 (discrete) or [N, action_dim] float32 (continuous)
    reward: np.ndarray  # [N] float32
    next_obs: np.ndarray  # [N, obs_dim] float32
    terminated: np.ndarray  # [N] bool — true termination, not a time limit
    start_obs: np.ndarray  # [S, obs_dim] float32 — observations at episode starts
    env_id: str = ""
    source: str = ""
    behavior_returns: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        n = len(self.obs)
        for key in ("action", "reward", "next_obs", "terminated"):
            if len(getattr(self, key)) != n:
                raise PowerkitError(f"dataset: '{key}' has {len(getattr(self, key))} rows, 'obs' has {n}")
        if self.obs.ndim != 2 or self.next_obs.shape != self.obs.shape:
            raise PowerkitError(f"dataset: 'obs' and 'next_obs' must both be [N, obs_dim], got "
                                f"{self.obs.shape} and {self.next_obs.shape}")
        if self.start_obs.ndim != 2 or self.start_obs.shape[1] != self.obs.shape[1] or len(self.start_obs) == 0:
            raise PowerkitError(f"dataset: 'start_obs' must be a non-empty [S, {self.obs.shape[1]}] array, "
                                f"got {self.start_obs.shape}")

    def subsample(self, percent: float, seed: int) -> "Transitions":
        """``percent`` % of the rows, chosen at transition level by a fixed seed.

        Start states are kept whole: they are where episodes begin, not data the world
        models learn from, and the smallest ratios would otherwise leave none.
        """
        if percent >= 100:
            return self
        n = max(1, int(round(len(self) * percent / 100)))
        idx = np.sort(np.random.default_rng(seed).permutation(len(self))[:n])
        return dataclasses.replace(
            self, obs=self.obs[idx], action=self.action[idx], reward=self.reward[idx],
            next_obs=self.next_obs[idx], terminated=self.terminated[idx],
            source=f"{self.source} ({percent:g}% of {len(self)} transitions, seed {seed})",
        )

    def __len__(self) -> int:
        return len(self.obs)

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    def save(self, path: str | Path) -> Path:
        """Write atomically (temp file, then rename) so a crash never leaves half a dataset."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
        os.close(fd)
        try:
            with open(tmp, "wb") as f:
                np.savez_compressed(
                    f,
                    format_version=np.int64(FORMAT_VERSION),
                    env_id=np.str_(self.env_id),
                    source=np.str_(self.source),
                    behavior_returns=np.asarray(self.behavior_returns, np.float64),
                    **{k: getattr(self, k) for k in ARRAY_KEYS},
                )
            os.chmod(tmp, new_file_mode())
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Transitions":
        path = Path(path)
        if not path.is_file():
            raise PowerkitError(f"dataset file {path}: no such file (make one with `dataset: curated` "
                                "and `save_to`, or check the path)")
        with path.open("rb") as f:
            magic = f.read(4)
        if magic != b"PK\x03\x04":  # every .npz is a zip archive; anything else is not one
            raise PowerkitError(f"dataset file {path}: not an .npz file (it does not start like a zip archive); "
                                "point dataset.params.path at a file that `dataset: curated` with `save_to` wrote")
        try:
            with np.load(path, allow_pickle=False) as data:
                contents = {k: data[k] for k in data.files}
        except Exception as exc:  # zipfile/numpy raise many types for a corrupt file
            raise PowerkitError(f"dataset file {path}: not a readable .npz ({type(exc).__name__}: {exc})") from exc
        missing = [k for k in ARRAY_KEYS if k not in contents]
        if missing:
            raise PowerkitError(f"dataset file {path}: missing arrays {missing} (expected {list(ARRAY_KEYS)})")
        version = int(contents.get("format_version", FORMAT_VERSION))
        if version > FORMAT_VERSION:
            raise PowerkitError(f"dataset file {path}: format version {version} is newer than this "
                                f"powerkit reads ({FORMAT_VERSION}); upgrade powerkit")
        try:
            return cls(
                obs=contents["obs"].astype(np.float32),
                action=_action_array(contents["action"]),
                reward=contents["reward"].astype(np.float32),
                next_obs=contents["next_obs"].astype(np.float32),
                terminated=contents["terminated"].astype(bool),
                start_obs=contents["start_obs"].astype(np.float32),
                env_id=str(contents.get("env_id", "")),
                source=str(contents.get("source", str(path))),
                behavior_returns=[float(x) for x in contents.get("behavior_returns", [])],
            )
        except PowerkitError as exc:
            raise PowerkitError(f"dataset file {path}: {exc}") from exc
