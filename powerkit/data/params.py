"""Params of the dataset components (no JAX: `powerkit validate` imports this)."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from pydantic import Field, field_validator

from powerkit.agents.ppo.params import CurationPPOParams
from powerkit.config import Observes, Params


class DatasetParams(Params):
    """Keys every dataset plugin accepts: what part of its data the world models see."""

    ratio: float = Field(
        100, gt=0, le=100, description="Percent of the dataset the world models train on (the paper "
        "uses 1, 5, 10, 20, 50, 70, 100), subsampled at transition level; the full dataset is made "
        "(and cached) once for all ratios.",
    )
    subsample_seed: int = Field(0, description="Seed of the transition-level subsample, fixed across runs.")


class CuratedDatasetParams(DatasetParams):
    """Paper §4.1: PPO in the real env, checkpoints from random to converged, whole episodes
    from each (every recorded episode runs to its termination or time limit). A checkpoint's
    behaviour return (``behavior_returns``) is the mean of each collecting env's first
    episode, with sampled actions as collected."""

    transitions: int = Field(
        100_000, ge=100, description="Transitions to collect: each checkpoint's equal share is filled with "
        "whole episodes, the one crossing the share kept whole, so the dataset holds slightly more.")
    checkpoints: int = Field(
        10, ge=1, description="Behaviour policies: the random init plus checkpoints along training."
    )
    collect_envs: int = Field(
        64, ge=1, description="Envs collecting episodes in parallel. Where a checkpoint's share holds fewer "
        "full-length episodes than this, envs whose episodes run to the time limit need several rounds and "
        "most of what they collect is dropped unfinished: set it to the share's full-length episodes "
        "(HalfCheetah, 10,000 rows a checkpoint: 10 envs for one round of 1,000 steps).")
    ppo: CurationPPOParams = Field(CurationPPOParams(), description="The behaviour PPO (feed-forward).")
    save_to: str | None = Field(
        None, description="Also write the dataset to this .npz path, for reuse with `dataset: file`."
    )


class FileDatasetParams(DatasetParams):
    path: str = Field(..., description="A .npz written by powerkit (dataset: curated, save_to).")

    @field_validator("path")
    @classmethod
    def _path_is_a_file(cls, path: str) -> str:
        # Checked at validation (no JAX), so a study does not find out only when a cell's turn comes.
        file = Path(path).expanduser()
        if not file.is_file():
            what = "is a directory" if file.is_dir() else "no such file"
            raise ValueError(f"{path}: {what} (make a dataset file with `dataset: curated` and `save_to`, "
                             "or check the path; relative paths are from the working directory)")
        return path


class VD4RLDatasetParams(DatasetParams):
    """V-D4RL's pixel datasets (one .npz per episode, DreamerV2's layout), from a local folder."""

    observes: ClassVar[Observes] = "frames"

    path: str = Field(..., description="The folder holding the episode .npz files, e.g. "
                      "vd4rl/main/cheetah_run/medium/64px (nothing is downloaded).")

    @field_validator("path")
    @classmethod
    def _path_is_a_folder(cls, path: str) -> str:
        folder = Path(path).expanduser()
        if not folder.is_dir():
            what = "is a file, not a folder" if folder.is_file() else "no such folder"
            raise ValueError(f"{path}: {what} (point it at the folder of V-D4RL's episode .npz files; "
                             "relative paths are from the working directory)")
        return path
