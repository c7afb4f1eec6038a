"""`dataset: file` — load a dataset a previous run wrote."""

from __future__ import annotations

import numpy as np

from powerkit.data.params import FileDatasetParams
from powerkit.data.transitions import Transitions
from powerkit.envs.spaces import ActionSpec
from powerkit.errors import PowerkitError


def load_dataset(params: FileDatasetParams, ctx) -> Transitions:
    data = Transitions.load(params.path)
    if data.env_id and data.env_id != ctx.env.env_id:
        raise PowerkitError(f"dataset.params.path: {params.path} holds {data.env_id} data, but the "
                            f"manifest's env is {ctx.env.env_id}")
    if data.obs_shape != tuple(ctx.env.obs_shape):
        raise PowerkitError(f"dataset.params.path: {params.path} has observations of shape {list(data.obs_shape)}, "
                            f"{ctx.env.env_id} has {list(ctx.env.obs_shape)}")
    _check_actions(data, ctx.env.action_spec, f"dataset.params.path: {params.path}")
    for key in ("obs", "action", "reward", "next_obs", "start_obs"):
        values = getattr(data, key)  # obs views gather from the frames: checked as the rows see them
        if np.issubdtype(values.dtype, np.floating) and not np.isfinite(values).all():
            bad = int((~np.isfinite(values)).any(axis=tuple(range(1, values.ndim))).sum())
            raise PowerkitError(f"dataset.params.path: {params.path}: '{key}' has {bad} rows with NaN or "
                                "inf; drop or repair them before training on this file")
    return data


def _check_actions(data: Transitions, spec: ActionSpec, where: str) -> None:
    """The file's actions must be what the env takes: a world model trained on one-hot
    features of out-of-range indices (all zeros) would learn from nothing, silently."""
    action = data.action
    if spec.discrete:
        if action.ndim != 1 or not np.issubdtype(action.dtype, np.integer):
            raise PowerkitError(f"{where}: actions are {action.dtype} {list(action.shape)}, but the env's "
                                f"are discrete: integer indices [N] in 0..{spec.size - 1}")
        if len(action) and (action.min() < 0 or action.max() >= spec.size):
            raise PowerkitError(f"{where}: actions span {int(action.min())}..{int(action.max())}, but the env "
                                f"has {spec.size} actions (0..{spec.size - 1})")
    elif action.ndim != 2 or action.shape[1] != spec.size or not np.issubdtype(action.dtype, np.floating):
        raise PowerkitError(f"{where}: actions are {action.dtype} {list(action.shape)}, but the env's are "
                            f"continuous: floats [N, {spec.size}]")
