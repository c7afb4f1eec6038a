"""The dataset container: transitions with their episode structure, every observation once.

Observations live in one ``frames`` array, each distinct observation stored once; a row
``(s, a, r, s')`` names its two frames by index (``obs_index``, ``next_index``), so in an
episode ``s'`` of one row is ``s`` of the next without a copy. For vectors that halves the
memory; for pixels (uint8 ``64x64x3`` frames, 12 KB each) it is what lets 10^6 transitions
fit at all. Minibatches are gathered by index from the frames (``batch``), never by
materialising ``obs`` and ``next_obs`` for the whole dataset.

Each row also carries ``episode_id`` (one id per episode of a collecting env) and
``timeout``: the episode did not end here by the env's own rule but was cut (a time limit,
or the end of a collection window), so a learner bootstraps there.

Stored as a plain ``.npz`` (``allow_pickle=False`` on load): a dataset is made once and
reused, and a corrupt or foreign file is an error that names the file and the problem.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from powerkit.errors import PowerkitError
from powerkit.rundir import new_file_mode

FORMAT_VERSION = 2
ROW_KEYS = ("obs_index", "next_index", "action", "reward", "terminated", "timeout", "episode_id")
ARRAY_KEYS = ("frames", *ROW_KEYS, "start_index")
V1_ARRAY_KEYS = ("obs", "action", "reward", "next_obs", "terminated", "start_obs")


def _action_array(action: np.ndarray) -> np.ndarray:
    """Discrete actions as int32 [N]; continuous ones (float, [N, d]) as float32."""
    if np.issubdtype(action.dtype, np.floating):
        return action.astype(np.float32).reshape(len(action), -1)
    return action.astype(np.int32)


def _frame_array(frames: np.ndarray) -> np.ndarray:
    """Pixels stay uint8; anything else is float32."""
    return frames if frames.dtype == np.uint8 else frames.astype(np.float32)


class Batch(NamedTuple):
    """Rows ``(s, a, r, s')`` as a world model trains on them (numpy or jax arrays)."""

    obs: object  # [B, *obs_shape]
    action: object  # [B] int or [B, action_dim] float
    reward: object  # [B]
    next_obs: object  # [B, *obs_shape]

    def targets(self):
        """``[Δobs, reward]`` per row (observations flattened): what a dynamics model predicts.
        numpy or jax, as the rows are."""
        if isinstance(self.obs, np.ndarray):
            xp = np
        else:
            import jax.numpy as xp
        n = self.reward.shape[0]
        return xp.concatenate([(self.next_obs - self.obs).reshape(n, -1), self.reward[:, None]], axis=1)


@dataclass(frozen=True)
class Transitions:
    """Rows of ``(s, a, r, s', terminated, timeout, episode_id)`` over shared ``frames``."""

    frames: np.ndarray  # [F, *obs_shape] float32 vectors or uint8 pixels, each observation once
    obs_index: np.ndarray  # [N] int64: the frame of s
    next_index: np.ndarray  # [N] int64: the frame of s'
    action: np.ndarray  # [N] int32 (discrete) or [N, action_dim] float32 (continuous)
    reward: np.ndarray  # [N] float32
    terminated: np.ndarray  # [N] bool — the episode ended by the env's own rule
    timeout: np.ndarray  # [N] bool — the episode was cut here (time limit, end of collection)
    episode_id: np.ndarray  # [N] int64
    start_index: np.ndarray  # [S] int64: frames where episodes start (reset states)
    env_id: str = ""
    source: str = ""
    behavior_returns: list[float] = field(default_factory=list)
    # [F] int64: the frame before each frame in its episode (itself at a start): how a stack
    # of the last k frames is gathered by index. Derived from the rows when not given, and
    # kept through ``rows``/``subsample`` (which drop rows, not frames).
    frame_prev: np.ndarray | None = None
    # Observations as stacks of the last ``frame_stack`` frames, concatenated on the last
    # (channel) axis: ``[H, W, C]`` frames give ``[H, W, C·k]`` observations. A view: the
    # frames stay single; ``dataclasses.replace(data, frame_stack=k)`` asks for stacks.
    frame_stack: int = 1

    def __post_init__(self) -> None:
        n = len(self.obs_index)
        for key in ROW_KEYS[1:]:
            if len(getattr(self, key)) != n:
                raise PowerkitError(f"dataset: '{key}' has {len(getattr(self, key))} rows, 'obs' has {n}")
        if self.frames.ndim < 2:
            raise PowerkitError(f"dataset: observations must be [N, *obs_shape], got shape {self.frames.shape}")
        if len(self.start_index) == 0:
            raise PowerkitError("dataset: no episode start states ('start_obs' is empty)")
        f = len(self.frames)
        for key in ("obs_index", "next_index", "start_index"):
            idx = getattr(self, key)
            if len(idx) and (idx.min() < 0 or idx.max() >= f):
                raise PowerkitError(f"dataset: '{key}' points outside the {f} stored observations")
        if self.frame_prev is None:
            object.__setattr__(self, "frame_prev", previous_frames(f, self.obs_index, self.next_index))
        elif len(self.frame_prev) != f or (f and (self.frame_prev.min() < 0 or self.frame_prev.max() >= f)):
            raise PowerkitError(f"dataset: 'frame_prev' must point into the {f} stored observations, one per frame")

    @classmethod
    def from_arrays(
        cls,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        start_obs: np.ndarray,
        timeout: np.ndarray | None = None,
        episode_id: np.ndarray | None = None,
        **meta,
    ) -> "Transitions":
        """From separate ``obs`` and ``next_obs`` arrays (each row's own copy): how files of
        other formats, and tests, hand over data. ``timeout`` defaults to none; ``episode_id``
        to one id per row (episode structure unknown)."""
        obs, next_obs, start_obs = (np.asarray(x) for x in (obs, next_obs, start_obs))
        n = len(obs)
        if len(next_obs) != n:
            raise PowerkitError(f"dataset: 'next_obs' has {len(next_obs)} rows, 'obs' has {n}")
        if obs.ndim < 2 or next_obs.shape != obs.shape:
            raise PowerkitError(f"dataset: 'obs' and 'next_obs' must both be [N, *obs_shape], got "
                                f"{obs.shape} and {next_obs.shape}")
        if start_obs.ndim != obs.ndim or start_obs.shape[1:] != obs.shape[1:] or len(start_obs) == 0:
            raise PowerkitError(f"dataset: 'start_obs' must be a non-empty [S, {', '.join(map(str, obs.shape[1:]))}] "
                                f"array, got {start_obs.shape}")
        frames = _frame_array(np.concatenate([obs, next_obs, start_obs]))
        rows = np.arange(n, dtype=np.int64)
        return cls(
            frames=frames, obs_index=rows, next_index=rows + n,
            action=_action_array(np.asarray(action)), reward=np.asarray(reward, np.float32),
            terminated=np.asarray(terminated, bool),
            timeout=np.zeros(n, bool) if timeout is None else np.asarray(timeout, bool),
            episode_id=rows.copy() if episode_id is None else np.asarray(episode_id, np.int64),
            start_index=np.arange(2 * n, 2 * n + len(start_obs), dtype=np.int64), **meta,
        )

    # --- views -------------------------------------------------------------------------

    def observe(self, frame_index: np.ndarray) -> np.ndarray:
        """The observations of frames ``frame_index``: the frames themselves, or their stacks."""
        if self.frame_stack == 1:
            return self.frames[frame_index]
        return stack_channels(self.frames[self._stacks[frame_index]], self.frames.ndim - 1)

    @functools.cached_property
    def _stacks(self) -> np.ndarray:
        return self.stack_index(self.frame_stack)

    @property
    def obs(self) -> np.ndarray:
        return self.observe(self.obs_index)

    @property
    def next_obs(self) -> np.ndarray:
        return self.observe(self.next_index)

    @property
    def start_obs(self) -> np.ndarray:
        return self.observe(self.start_index)

    @property
    def obs_shape(self) -> tuple[int, ...]:
        shape = tuple(int(d) for d in self.frames.shape[1:])
        return shape if self.frame_stack == 1 else (*shape[:-1], shape[-1] * self.frame_stack)

    def __len__(self) -> int:
        return len(self.obs_index)

    def batch(self, idx: np.ndarray) -> Batch:
        """Rows ``idx``, gathered from the frames."""
        return Batch(self.observe(self.obs_index[idx]), self.action[idx], self.reward[idx],
                     self.observe(self.next_index[idx]))

    def stack_index(self, k: int) -> np.ndarray:
        """``[F, k]``: for each frame, the frames of its stack of the last ``k``, oldest first
        (an episode's first frame repeated before it has ``k - 1`` predecessors), as indices."""
        out = np.empty((len(self.frames), k), np.int64)
        out[:, k - 1] = np.arange(len(self.frames))
        for j in range(k - 2, -1, -1):
            out[:, j] = self.frame_prev[out[:, j + 1]]
        return out

    def rows(self, idx: np.ndarray, source: str | None = None) -> "Transitions":
        """The rows ``idx`` over the same frames (no observation is copied)."""
        return dataclasses.replace(
            self, **{k: getattr(self, k)[idx] for k in ROW_KEYS},
            **({"source": source} if source is not None else {}),
        )

    def best_episodes(self, fraction: float) -> "Transitions":
        """The rows of the ``fraction`` of episodes (at least one) with the highest returns,
        a return being the sum of an episode's rows' rewards (of the rows present, in a split)."""
        ids, inverse = np.unique(self.episode_id, return_inverse=True)
        returns = np.bincount(inverse, weights=self.reward.astype(np.float64), minlength=len(ids))
        keep = max(1, int(round(fraction * len(ids))))
        best = np.zeros(len(ids), bool)
        best[np.argsort(-returns, kind="stable")[:keep]] = True
        return self.rows(np.flatnonzero(best[inverse]))

    def subsample(self, percent: float, seed: int) -> "Transitions":
        """``percent`` % of the rows, chosen at transition level by a fixed seed.

        Start states are kept whole: they are where episodes begin, not data the world
        models learn from, and the smallest ratios would otherwise leave none.
        """
        return self.subsample_split(percent, seed)[0]

    def subsample_split(self, percent: float, seed: int) -> tuple["Transitions", "Transitions | None"]:
        """``subsample`` and the rows it left out (None at 100%): the rows no model trained on,
        which is what a test error is measured on."""
        if percent >= 100:
            return self, None
        n = max(1, int(round(len(self) * percent / 100)))
        order = np.random.default_rng(seed).permutation(len(self))
        kept = self.rows(np.sort(order[:n]), source=f"{self.source} ({percent:g}% of {len(self)} transitions, seed {seed})")
        left = self.rows(np.sort(order[n:]), source=f"{self.source} (the {100 - percent:g}% left out, seed {seed})")
        return kept, left

    def at_most(self, n: int, seed: int = 0) -> "Transitions":
        """All rows, or ``n`` of them chosen by a fixed seed (in their original order)."""
        if len(self) <= n:
            return self
        return self.rows(np.sort(np.random.default_rng(seed).choice(len(self), n, replace=False)))

    # --- files -------------------------------------------------------------------------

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
                    frame_prev=self.frame_prev,
                    frame_stack=np.int64(self.frame_stack),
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
        version = int(contents.get("format_version", 1))
        if version > FORMAT_VERSION:
            raise PowerkitError(f"dataset file {path}: format version {version} is newer than this "
                                f"powerkit reads ({FORMAT_VERSION}); upgrade powerkit")
        expected = V1_ARRAY_KEYS if version == 1 else ARRAY_KEYS
        missing = [k for k in expected if k not in contents]
        if missing:
            raise PowerkitError(f"dataset file {path}: missing arrays {missing} (expected {list(expected)})")
        meta = dict(env_id=str(contents.get("env_id", "")), source=str(contents.get("source", str(path))),
                    behavior_returns=[float(x) for x in contents.get("behavior_returns", [])])
        try:
            if version == 1:  # obs and next_obs stored apart, no episode structure
                return cls.from_arrays(
                    contents["obs"], contents["action"], contents["reward"], contents["next_obs"],
                    contents["terminated"], contents["start_obs"], **meta)
            return cls(
                frames=_frame_array(contents["frames"]),
                **{k: contents[k].astype(np.int64) for k in ("obs_index", "next_index", "episode_id", "start_index")},
                action=_action_array(contents["action"]), reward=contents["reward"].astype(np.float32),
                terminated=contents["terminated"].astype(bool), timeout=contents["timeout"].astype(bool),
                frame_prev=contents["frame_prev"].astype(np.int64) if "frame_prev" in contents else None,
                frame_stack=int(contents.get("frame_stack", 1)),
                **meta,
            )
        except PowerkitError as exc:
            raise PowerkitError(f"dataset file {path}: {exc}") from exc


def stack_channels(stacked, frame_ndim: int):
    """``[..., k, *frame]`` -> the frames concatenated on their last axis (``[..., H, W, k·C]``
    for images), oldest first; numpy or jax."""
    if isinstance(stacked, np.ndarray):
        xp = np
    else:
        import jax.numpy as xp
    moved = xp.moveaxis(stacked, -(frame_ndim + 1), -2)  # [..., H, W, k, C]
    return moved.reshape(*moved.shape[:-2], moved.shape[-2] * moved.shape[-1])


def previous_frames(num_frames: int, obs_index: np.ndarray, next_index: np.ndarray) -> np.ndarray:
    """``[F]``: each row's ``s'`` has its ``s`` as the frame before it; every other frame (an
    episode's start, or a frame no row leads to) is its own predecessor."""
    prev = np.arange(num_frames, dtype=np.int64)
    prev[next_index] = obs_index
    return prev


def frames_once(obs: np.ndarray, next_obs: np.ndarray, links: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``frames, obs_index, next_index`` for rows in collection order where ``links[r]``
    says that row ``r``'s ``s'`` is row ``r + 1``'s ``s`` (same env, episode not ended):
    such a ``s'`` is not stored again. A link whose two observations differ is dropped."""
    n = len(obs)
    links = np.asarray(links, bool).copy()
    links[-1:] = False
    linked = np.flatnonzero(links)
    same = np.all((next_obs[linked] == obs[linked + 1]).reshape(len(linked), -1), axis=1)
    links[linked[~same]] = False
    own = np.flatnonzero(~links)  # rows whose s' is a frame of its own
    frames = np.concatenate([obs, next_obs[own]])
    obs_index = np.arange(n, dtype=np.int64)
    next_index = obs_index + 1
    next_index[own] = n + np.arange(len(own), dtype=np.int64)
    return frames, obs_index, next_index
