"""`dataset: file` — load a dataset a previous run wrote."""

from __future__ import annotations

from powerkit.config import FileDatasetParams
from powerkit.data.transitions import Transitions
from powerkit.errors import PowerkitError


def load_dataset(params: FileDatasetParams, ctx) -> Transitions:
    data = Transitions.load(params.path)
    if data.env_id and data.env_id != ctx.env.env_id:
        raise PowerkitError(f"dataset.params.path: {params.path} holds {data.env_id} data, but the "
                            f"manifest's env is {ctx.env.env_id}")
    if data.obs_dim != ctx.env.obs_dim:
        raise PowerkitError(f"dataset.params.path: {params.path} has obs_dim {data.obs_dim}, "
                            f"{ctx.env.env_id} has {ctx.env.obs_dim}")
    return data
