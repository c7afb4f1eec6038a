"""Continuous actions end to end, on experiments/tiny/pendulum.yaml: a Gaussian PPO that
learns Pendulum's swing-up in the real env (curation), float actions in the dataset, the
world models fed scaled actions, and the agent evaluated zero-shot."""

import json
from pathlib import Path

import numpy as np
import pytest

from powerkit.cache import stage_keys
from powerkit.data.transitions import Transitions
from powerkit.manifest import load_manifest
from powerkit.pipeline import run_pipeline

TINY = Path(__file__).parents[1] / "experiments" / "tiny" / "pendulum.yaml"


@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory, stage_cache) -> Path:
    return run_pipeline(load_manifest(TINY), out=tmp_path_factory.mktemp("runs") / "pendulum",
                        show_progress=False, cache=stage_cache)


def test_gaussian_ppo_learns_the_swing_up_in_the_real_env(pendulum_run):
    behaviour = json.loads((pendulum_run / "results.json").read_text())["dataset"]["behavior_returns"]
    # A random policy scores about -1200; the last checkpoint must have learned to swing up.
    assert behaviour[0] < -1000
    assert behaviour[-1] > -700 and behaviour[-1] > behaviour[0] + 400, behaviour


def test_dataset_keeps_continuous_actions_inside_the_box(pendulum_run):
    data = Transitions.load(pendulum_run / "dataset.npz")
    assert data.action.dtype == np.float32 and data.action.shape == (len(data), 1)
    assert data.action.min() >= -2.0 and data.action.max() <= 2.0
    assert data.action.std() > 0.3  # behaviour policies explore, they are not stuck at one torque
    # Pendulum never terminates: every episode ends at the time limit or where collection cut it.
    from tests.test_transitions import assert_episodes_consistent

    assert_episodes_consistent(data)
    assert not data.terminated.any() and data.timeout.any()


def test_continuous_pipeline_reports_finite_returns(pendulum_run):
    r = json.loads((pendulum_run / "results.json").read_text())
    assert r["env"] == "Pendulum-v1" and r["eval"]["episodes"] == 10
    assert np.isfinite(r["eval"]["return_mean"]) and -1700 < r["eval"]["return_mean"] <= 0
    assert np.isfinite(r["world_models"]["val_loss_mean"])
    assert len(r["agent"]["curve"]["real_return"]) == 2


def test_ratio_is_not_part_of_the_dataset_key_but_of_the_ensemble_key():
    base = load_manifest(TINY).data
    part = load_manifest(TINY, ["dataset.params.ratio=5"]).data
    explicit = load_manifest(TINY, ["dataset.params.ratio=100"]).data
    assert stage_keys(base)["dataset"] == stage_keys(part)["dataset"]
    assert stage_keys(base)["world_models"] != stage_keys(part)["world_models"]
    assert stage_keys(base) == stage_keys(explicit)  # 100% is the whole dataset, however written
