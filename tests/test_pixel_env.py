"""`env: brax` with `pixels`: curation draws the behaviour policy's episodes as frames."""

from types import SimpleNamespace

import jax
import numpy as np
import pytest

from powerkit.data.params import CuratedDatasetParams
from powerkit.data.transitions import Transitions
from powerkit.envs.brax_env import make_brax_env
from powerkit.envs.params import BraxEnvParams
from powerkit.errors import PowerkitError
from powerkit.registry import load_registry


@pytest.fixture(scope="module")
def pixel_cheetah():
    params = BraxEnvParams(env_id="halfcheetah", backend="spring", episode_length=24,
                           pixels={"size": 32, "frame_stack": 2})
    return make_brax_env(params, load_registry())


@pytest.fixture(scope="module")
def pixel_dataset(pixel_cheetah) -> Transitions:
    from powerkit.data.curation import curate_dataset

    # One checkpoint (the random policy): what is tested is the drawing, not the PPO.
    params = CuratedDatasetParams(transitions=192, checkpoints=1,
                                  ppo={"total_timesteps": 1024, "num_envs": 8, "num_steps": 16})
    ctx = SimpleNamespace(env=pixel_cheetah, key=jax.random.PRNGKey(0), registry=load_registry(),
                          progress_callback=lambda stage, total: (lambda *a, **k: None))
    return curate_dataset(params, ctx)


def test_the_env_observes_stacks_of_frames_and_names_its_view(pixel_cheetah):
    assert pixel_cheetah.obs_shape == (32, 32, 6)
    assert pixel_cheetah.describe()["pixels"]["size"] == 32
    with pytest.raises(PowerkitError, match="drawn on the host"):
        pixel_cheetah.reset(jax.random.PRNGKey(0))


def test_curated_episodes_are_stored_as_frames_each_once(pixel_dataset, tmp_path):
    data = pixel_dataset
    assert data.frames.dtype == np.uint8 and data.frames.shape[1:] == (32, 32, 3)
    assert data.obs_shape == (32, 32, 6) and len(data) >= 192
    episodes = len(np.unique(data.episode_id))
    assert len(data.frames) == len(data) + episodes  # each row's s, plus each episode's last s'
    batch = data.batch(np.arange(len(data)))
    np.testing.assert_array_equal(batch.next_obs[..., :3], batch.obs[..., 3:])  # stacks move on
    starts = data.start_obs
    np.testing.assert_array_equal(starts[..., :3], starts[..., 3:])  # a reset repeats its frame
    assert (batch.next_obs[..., 3:] != batch.obs[..., 3:]).any(axis=(1, 2, 3)).mean() > 0.9  # frames move
    back = Transitions.load(data.save(tmp_path / "pixels.npz"))
    assert back.frame_stack == 2 and back.obs_shape == data.obs_shape


def test_pixels_for_an_env_that_can_terminate_is_a_validation_error():
    with pytest.raises(ValueError, match="hopper can terminate"):
        BraxEnvParams(env_id="hopper", pixels={})
