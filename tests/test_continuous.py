"""Continuous actions end to end, on experiments/tiny/pendulum.yaml: a Gaussian PPO that
learns Pendulum's swing-up in the real env (curation), float actions in the dataset, the
world models fed scaled actions, and the agent evaluated zero-shot.

The manifest's agent run (16k steps) is too short to learn anything (measured: -1218 against
a random policy's -1175), so these tests give the agent 64k steps: it then learns in the
world models (the agent stage takes a few seconds longer)."""

import json
from pathlib import Path

import numpy as np
import pytest

from powerkit.cache import stage_keys
from powerkit.data.transitions import Transitions
from powerkit.manifest import load_manifest
from powerkit.pipeline import run_pipeline

TINY = Path(__file__).parents[1] / "experiments" / "tiny" / "pendulum.yaml"
AGENT_STEPS = ["agent.params.total_timesteps=65536"]


@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory, stage_cache) -> Path:
    return run_pipeline(load_manifest(TINY, AGENT_STEPS), out=tmp_path_factory.mktemp("runs") / "pendulum",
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


def test_agent_trained_in_the_world_models_beats_random_pendulum_play(pendulum_run):
    """Guards that the Gaussian agent learns in the world models and transfers: a random
    policy scores about -1200 (the eval's own random reference: -1175 at seed 0), so -800
    is out of its reach. Measured with 64k agent steps: -320 (seeds 1, 2: -504, -482;
    random -1295, -1422); with the manifest's 16k steps: -1218, which fails."""
    r = json.loads((pendulum_run / "results.json").read_text())
    assert r["env"] == "Pendulum-v1" and r["eval"]["episodes"] == 10
    ev = r["eval"]
    assert np.isfinite(ev["return_mean"]) and ev["return_mean"] <= 0
    assert ev["random_return_mean"] < -1000, ev["random_return_mean"]
    assert ev["return_mean"] > -800 and ev["return_mean"] > ev["random_return_mean"] + 400, ev["return_mean"]
    # It learned inside the models: the in-model return rose over training (measured +210..+370).
    curve = r["agent"]["curve"]
    assert len(curve["real_return"]) == 2
    assert curve["in_model_return"][-1] > curve["in_model_return"][0] + 100, curve
    assert np.isfinite(r["world_models"]["val_mse_mean"])


def test_ratio_is_not_part_of_the_dataset_key_but_of_the_ensemble_key():
    base = load_manifest(TINY).data
    part = load_manifest(TINY, ["dataset.params.ratio=5"]).data
    explicit = load_manifest(TINY, ["dataset.params.ratio=100"]).data
    assert stage_keys(base)["dataset"] == stage_keys(part)["dataset"]
    assert stage_keys(base)["world_models"] != stage_keys(part)["world_models"]
    assert stage_keys(base) == stage_keys(explicit)  # 100% is the whole dataset, however written
