"""`dataset: vd4rl`: V-D4RL's episode files (DreamerV2's replay layout), written here small."""

from types import SimpleNamespace

import numpy as np
import pytest

from powerkit.data.vd4rl import load_vd4rl, read_vd4rl
from powerkit.envs.spaces import ActionSpec
from powerkit.errors import PowerkitError


def _episode(length: int, seed: int, terminal: bool = False, size: int = 64, action_dim: int = 6) -> dict:
    """One episode as V-D4RL writes it: row 0 is the reset (zero action, zero reward)."""
    rng = np.random.default_rng(seed)
    action = rng.uniform(-1, 1, (length, action_dim)).astype(np.float32)
    action[0] = 0
    reward = rng.normal(size=length).astype(np.float32)
    reward[0] = 0
    is_last = np.zeros(length, bool)
    is_last[-1] = True
    is_terminal = np.zeros(length, bool)
    is_terminal[-1] = terminal
    return dict(image=rng.integers(0, 256, (length, size, size, 3), dtype=np.uint8), action=action,
                reward=reward, discount=(~is_terminal).astype(np.float32),
                is_first=np.arange(length) == 0, is_last=is_last, is_terminal=is_terminal)


def _write(folder, name, episode):
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / name, "wb") as f:
        np.savez_compressed(f, **episode)


def test_a_transition_is_the_previous_image_the_action_that_led_on_and_the_next_image(tmp_path):
    a, b = _episode(5, seed=0), _episode(4, seed=1, terminal=True)
    _write(tmp_path, "20220101T000000-aaa-5.npz", a)
    _write(tmp_path, "20220101T000001-bbb-4.npz", b)
    data = read_vd4rl(tmp_path)
    assert len(data) == 4 + 3 and data.frames.dtype == np.uint8
    assert len(data.frames) == 5 + 4  # every image once
    np.testing.assert_array_equal(data.obs[:4], a["image"][:4])
    np.testing.assert_array_equal(data.next_obs[:4], a["image"][1:])
    np.testing.assert_array_equal(data.action[:4], a["action"][1:])
    np.testing.assert_array_equal(data.reward[4:], b["reward"][1:])
    np.testing.assert_array_equal(data.start_obs, np.stack([a["image"][0], b["image"][0]]))
    assert data.episode_id.tolist() == [0] * 4 + [1] * 3
    # The first episode ran out of time (is_last, not terminal); the second ended by the env.
    assert data.timeout.tolist() == [False, False, False, True, False, False, False]
    assert data.terminated.tolist() == [False] * 6 + [True]
    # Stacks of the last 3 images are indices into the episode; the second starts afresh.
    stacks = data.stack_index(3)
    np.testing.assert_array_equal(data.frames[stacks[data.next_index[2]]], a["image"][1:4])
    np.testing.assert_array_equal(data.frames[stacks[data.obs_index[4]]], b["image"][[0, 0, 0]])


def test_a_file_holding_two_episodes_is_split_at_is_first(tmp_path):
    a, b = _episode(4, seed=0), _episode(3, seed=1)
    both = {k: np.concatenate([a[k], b[k]]) for k in a}
    _write(tmp_path, "both.npz", both)
    data = read_vd4rl(tmp_path)
    assert data.episode_id.tolist() == [0, 0, 0, 1, 1]
    np.testing.assert_array_equal(data.start_obs[1], b["image"][0])
    np.testing.assert_array_equal(data.obs[3], b["image"][0])  # no transition across the boundary


def test_an_empty_folder_points_at_folders_below_that_have_episodes(tmp_path):
    _write(tmp_path / "64px", "ep.npz", _episode(3, seed=0))
    with pytest.raises(PowerkitError, match="holds no episode .npz files.*64px"):
        read_vd4rl(tmp_path)


def test_episodes_of_mixed_shapes_are_refused_naming_both_files(tmp_path):
    _write(tmp_path, "a.npz", _episode(3, seed=0, size=64))
    _write(tmp_path, "b.npz", _episode(3, seed=1, size=84))
    with pytest.raises(PowerkitError, match=r"mixed shapes: a.npz has images \[64, 64, 3\].*b.npz has \[84, 84, 3\]"):
        read_vd4rl(tmp_path)


def test_a_corrupt_or_foreign_file_is_named(tmp_path):
    _write(tmp_path, "a.npz", _episode(3, seed=0))
    (tmp_path / "b.npz").write_bytes(b"not a zip at all")
    with pytest.raises(PowerkitError, match="b.npz: not a readable .npz"):
        read_vd4rl(tmp_path)
    missing = _episode(3, seed=0)
    del missing["is_terminal"]
    _write(tmp_path / "m", "c.npz", missing)
    with pytest.raises(PowerkitError, match=r"c.npz: missing \['is_terminal'\]"):
        read_vd4rl(tmp_path / "m")
    float_images = _episode(3, seed=0)
    float_images["image"] = float_images["image"].astype(np.float32)
    _write(tmp_path / "f", "d.npz", float_images)
    with pytest.raises(PowerkitError, match="d.npz: 'image' is float32"):
        read_vd4rl(tmp_path / "f")


def test_frames_that_do_not_fit_the_env_are_refused_naming_both_shapes(tmp_path):
    _write(tmp_path, "a.npz", _episode(3, seed=0))
    params = SimpleNamespace(path=str(tmp_path))
    state_env = SimpleNamespace(env_id="halfcheetah", obs_shape=(17,),
                                action_spec=ActionSpec(False, 6, (-1.0,) * 6, (1.0,) * 6))
    with pytest.raises(PowerkitError, match=r"frames of shape \[64, 64, 3\], but halfcheetah's observations are \[17\]"):
        load_vd4rl(params, SimpleNamespace(env=state_env))
    pixel_env = SimpleNamespace(env_id="cheetah", obs_shape=(64, 64, 3),
                                action_spec=ActionSpec(False, 4, (-1.0,) * 4, (1.0,) * 4))
    with pytest.raises(PowerkitError, match=r"actions \[N, 6\], cheetah takes 4"):
        load_vd4rl(params, SimpleNamespace(env=pixel_env))


def test_the_manifest_names_a_folder(tmp_path):
    from powerkit.data.params import VD4RLDatasetParams

    assert VD4RLDatasetParams(path=str(tmp_path)).path == str(tmp_path)
    with pytest.raises(ValueError, match="no such folder"):
        VD4RLDatasetParams(path=str(tmp_path / "nope"))
