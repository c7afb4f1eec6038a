"""`dataset: vd4rl` — V-D4RL's published pixel datasets, read from a local folder.

V-D4RL (Lu et al., 2022) stores one ``.npz`` per episode, written by DreamerV2's replay
buffer: ``image`` uint8 ``[T, 64, 64, 3]`` (channels last), ``action`` ``[T, A]``,
``reward`` ``[T]``, ``discount`` ``[T]``, ``is_first``, ``is_last``, ``is_terminal``. Row
``t`` holds the action that *led to* ``image[t]`` (row 0 is the reset, its action zeros),
so a transition is ``image[t-1], action[t], reward[t], image[t]``. Its frames come from
dm_control's renderer with action repeat 2, not from powerkit's side view: an agent trained
in models of them is evaluated in dm_control, not in a powerkit env (docs/architecture.md).

Every image is kept once, uint8, in ``Transitions.frames``; a transition names its two
frames by index, as curated datasets do.
"""

from __future__ import annotations

import dataclasses
import zipfile
from pathlib import Path

import numpy as np

from powerkit.data.params import VD4RLDatasetParams
from powerkit.data.transitions import Transitions
from powerkit.errors import PowerkitError

KEYS = ("image", "action", "reward", "is_first", "is_last", "is_terminal")


def read_vd4rl(folder: str | Path) -> Transitions:
    """Every episode file in ``folder`` (its own ``*.npz``, sorted by name) as one dataset."""
    folder = Path(folder).expanduser()
    if not folder.is_dir():
        raise PowerkitError(f"dataset.params.path: {folder} is not a folder (point it at the folder that "
                            "holds V-D4RL's episode .npz files, e.g. .../cheetah_run/medium/64px)")
    files = sorted(folder.glob("*.npz"))
    if not files:
        below = sorted({p.parent for p in folder.rglob("*.npz")})
        hint = f"; folders below it that have some: {', '.join(str(p) for p in below[:5])}" if below else ""
        raise PowerkitError(f"dataset.params.path: {folder} holds no episode .npz files{hint}")
    frames, obs_index, next_index, start_index = [], [], [], []
    action, reward, terminated, timeout, episode_id = [], [], [], [], []
    first_shapes: tuple[Path, tuple, tuple] | None = None
    base = episodes = 0
    for file in files:
        ep = _read_episode(file)
        shapes = (ep["image"].shape[1:], ep["action"].shape[1:])
        if first_shapes is None:
            first_shapes = (file, *shapes)
        elif shapes != first_shapes[1:]:
            raise PowerkitError(
                f"dataset.params.path: episodes of mixed shapes: {first_shapes[0].name} has images "
                f"{list(first_shapes[1])} and actions {list(first_shapes[2])}, {file.name} has "
                f"{list(shapes[0])} and {list(shapes[1])}; keep one task and resolution per folder")
        # A file normally holds one episode; split on is_first in case it holds several.
        starts = np.flatnonzero(ep["is_first"])
        if len(starts) == 0 or starts[0] != 0:
            raise PowerkitError(f"dataset.params.path: {file.name}: its first step is not marked is_first "
                                "(not V-D4RL's layout, or a truncated file)")
        ends = np.append(starts[1:], len(ep["image"]))
        for s, e in zip(starts, ends):
            if e - s < 2:
                continue  # a reset with no step after it holds no transition
            t = np.arange(s + 1, e)
            obs_index.append(base + t - 1)
            next_index.append(base + t)
            start_index.append(base + s)
            action.append(ep["action"][t])
            reward.append(ep["reward"][t])
            term = ep["is_terminal"][t].astype(bool)
            # The episode's last row: a timeout unless the env ended it (the file may stop
            # before an is_last, e.g. a cut collection).
            cut = ep["is_last"][t].astype(bool) & ~term
            cut[-1] |= not term[-1]
            terminated.append(term)
            timeout.append(cut)
            episode_id.append(np.full(len(t), episodes, np.int64))
            episodes += 1
        frames.append(ep["image"])
        base += len(ep["image"])
    if not obs_index:
        raise PowerkitError(f"dataset.params.path: {folder}: its episodes hold no transitions (each is a reset only)")
    return Transitions(
        frames=np.concatenate(frames), obs_index=np.concatenate(obs_index), next_index=np.concatenate(next_index),
        action=np.concatenate(action).astype(np.float32), reward=np.concatenate(reward).astype(np.float32),
        terminated=np.concatenate(terminated), timeout=np.concatenate(timeout),
        episode_id=np.concatenate(episode_id), start_index=np.asarray(start_index, np.int64),
        source=f"V-D4RL {folder} ({len(files)} files, {episodes} episodes)",
    )


def _read_episode(file: Path) -> dict[str, np.ndarray]:
    """One file's arrays, checked against V-D4RL's layout; an error names the file and the problem."""
    try:
        with np.load(file, allow_pickle=False) as data:
            missing = [k for k in KEYS if k not in data.files]
            if missing:
                raise PowerkitError(f"dataset.params.path: {file.name}: missing {missing} (V-D4RL episodes "
                                    f"have {list(KEYS)} and discount)")
            ep = {k: data[k] for k in KEYS}
    except PowerkitError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise PowerkitError(f"dataset.params.path: {file.name}: not a readable .npz "
                            f"({type(exc).__name__}: {exc})") from exc
    image, act = ep["image"], ep["action"]
    if image.dtype != np.uint8 or image.ndim != 4 or image.shape[-1] != 3:
        raise PowerkitError(f"dataset.params.path: {file.name}: 'image' is {image.dtype} {list(image.shape)}; "
                            "V-D4RL's are uint8 [T, H, W, 3] (channels last)")
    ep["reward"] = ep["reward"].reshape(len(ep["reward"]), -1)[:, 0] if ep["reward"].ndim > 1 else ep["reward"]
    if act.ndim != 2 or not np.issubdtype(act.dtype, np.floating):
        raise PowerkitError(f"dataset.params.path: {file.name}: 'action' is {act.dtype} {list(act.shape)}; "
                            "V-D4RL's are float [T, action_dim]")
    lengths = {k: len(v) for k, v in ep.items()}
    if len(set(lengths.values())) != 1:
        raise PowerkitError(f"dataset.params.path: {file.name}: arrays of different lengths {lengths}")
    for key in ("action", "reward"):
        if not np.isfinite(ep[key]).all():
            raise PowerkitError(f"dataset.params.path: {file.name}: '{key}' has NaN or inf; drop or repair "
                                "this episode")
    return ep


def load_vd4rl(params: VD4RLDatasetParams, ctx) -> Transitions:
    """The plugin's factory: the folder's episodes, refused when they do not fit the env."""
    data = read_vd4rl(params.path)
    env = ctx.env
    frame, observed = data.obs_shape, tuple(env.obs_shape)
    if len(observed) == 3 and observed[:2] == frame[:2] and observed[2] % frame[2] == 0:
        data = dataclasses.replace(data, frame_stack=observed[2] // frame[2])  # the env's stack of frames
    if data.obs_shape != observed:
        raise PowerkitError(
            f"dataset.params.path: {params.path} holds frames of shape {list(frame)}, but "
            f"{env.env_id}'s observations are {list(env.obs_shape)} (V-D4RL is pixels: the env needs a "
            "pixel view of the same size, and the world model must be one over pixels)")
    if env.action_spec.discrete or data.action.shape[1] != env.action_spec.size:
        raise PowerkitError(f"dataset.params.path: {params.path} has actions [N, {data.action.shape[1]}], "
                            f"{env.env_id} takes {env.action_spec.size}")
    return data
