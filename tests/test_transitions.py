import numpy as np
import pytest

from powerkit.data.transitions import Transitions
from powerkit.errors import PowerkitError


def small(n=10, d=4):
    rng = np.random.default_rng(0)
    return Transitions(
        obs=rng.normal(size=(n, d)).astype(np.float32), action=rng.integers(0, 2, n).astype(np.int32),
        reward=np.ones(n, np.float32), next_obs=rng.normal(size=(n, d)).astype(np.float32),
        terminated=rng.random(n) < 0.1, start_obs=rng.normal(size=(3, d)).astype(np.float32),
        env_id="CartPole-v1", source="test", behavior_returns=[1.0, 2.0],
    )


def test_round_trip_keeps_every_array_and_field(tmp_path):
    data = small()
    path = data.save(tmp_path / "d.npz")
    back = Transitions.load(path)
    for key in ("obs", "action", "reward", "next_obs", "terminated", "start_obs"):
        np.testing.assert_array_equal(getattr(back, key), getattr(data, key))
    assert (back.env_id, back.source, back.behavior_returns) == ("CartPole-v1", "test", [1.0, 2.0])
    # No pickled objects: numpy reads it back with pickling disabled.
    with np.load(path, allow_pickle=False) as f:
        assert set(f.files) >= {"obs", "start_obs"}


def test_missing_file_names_the_path(tmp_path):
    with pytest.raises(PowerkitError, match="nope.npz: no such file"):
        Transitions.load(tmp_path / "nope.npz")


def test_corrupt_file_is_a_clear_error(tmp_path):
    path = tmp_path / "bad.npz"
    # Random bytes made numpy suggest unpickling ("allow_pickle=..."), which we never do.
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(PowerkitError, match="bad.npz: not an .npz file") as err:
        Transitions.load(path)
    assert "pickle" not in str(err.value)
    good = small().save(tmp_path / "good.npz")
    path.write_bytes(good.read_bytes()[:200])  # a truncated zip: numpy's own reason is kept
    with pytest.raises(PowerkitError, match="bad.npz: not a readable .npz"):
        Transitions.load(path)


def file_ctx(action_spec):
    from types import SimpleNamespace

    return SimpleNamespace(env=SimpleNamespace(env_id="CartPole-v1", obs_dim=4, action_spec=action_spec))


@pytest.mark.parametrize("action, message", [
    (np.arange(10) % 7, r"actions span 0\.\.6, but the env has 2 actions"),
    (np.zeros((10, 1), np.float32), r"actions are float32 \[10, 1\], but the env's are discrete"),
])
def test_file_dataset_whose_actions_do_not_fit_the_env_is_refused(tmp_path, action, message):
    import dataclasses

    from powerkit.config import FileDatasetParams
    from powerkit.data.files import load_dataset
    from powerkit.envs.spaces import ActionSpec

    path = dataclasses.replace(small(), action=action).save(tmp_path / "d.npz")
    ctx = file_ctx(ActionSpec(discrete=True, size=2))
    with pytest.raises(PowerkitError, match=message):
        load_dataset(FileDatasetParams(path=str(path)), ctx)
    ok = small().save(tmp_path / "ok.npz")
    assert len(load_dataset(FileDatasetParams(path=str(ok)), ctx)) == 10


def test_file_dataset_with_nan_rows_is_refused(tmp_path):
    import dataclasses

    from powerkit.config import FileDatasetParams
    from powerkit.data.files import load_dataset
    from powerkit.envs.spaces import ActionSpec

    data = small()
    next_obs = data.next_obs.copy()
    next_obs[[2, 5], 1] = np.nan
    path = dataclasses.replace(data, next_obs=next_obs).save(tmp_path / "d.npz")
    with pytest.raises(PowerkitError, match="'next_obs' has 2 rows with NaN or inf"):
        load_dataset(FileDatasetParams(path=str(path)), file_ctx(ActionSpec(discrete=True, size=2)))


def test_missing_arrays_are_named(tmp_path):
    path = tmp_path / "partial.npz"
    np.savez(path, obs=np.zeros((3, 4)))
    with pytest.raises(PowerkitError, match=r"missing arrays \['action'"):
        Transitions.load(path)


def test_mismatched_lengths_are_rejected():
    data = small()
    with pytest.raises(PowerkitError, match="'reward' has 9 rows"):
        Transitions(data.obs, data.action, data.reward[:-1], data.next_obs, data.terminated, data.start_obs)


def test_save_is_atomic_and_leaves_no_temp_files(tmp_path):
    import os
    import stat

    small().save(tmp_path / "d.npz")
    assert [p.name for p in tmp_path.iterdir()] == ["d.npz"]
    # Readable like any new file under the umask (the temp file's 0600 must not stick).
    umask = os.umask(0o022)
    os.umask(umask)
    assert stat.S_IMODE((tmp_path / "d.npz").stat().st_mode) == 0o666 & ~umask


def test_subsample_is_a_fixed_transition_level_part_that_keeps_start_states():
    data = small(n=200)
    part = data.subsample(5, seed=0)
    assert len(part) == 10
    again = data.subsample(5, seed=0)
    np.testing.assert_array_equal(part.obs, again.obs)  # the same seed, the same part
    assert not np.array_equal(part.obs, data.subsample(5, seed=1).obs)
    # Rows stay whole: each kept (obs, action, reward, next_obs) is one of the dataset's rows.
    rows = {tuple(o) + (a,) + tuple(n) for o, a, n in zip(data.obs, data.action, data.next_obs)}
    assert all(tuple(o) + (a,) + tuple(n) in rows for o, a, n in zip(part.obs, part.action, part.next_obs))
    np.testing.assert_array_equal(part.start_obs, data.start_obs)
    assert "5% of 200 transitions" in part.source
    assert data.subsample(100, seed=0) is data


def test_continuous_actions_round_trip_as_float_rows(tmp_path):
    data = small()
    cont = Transitions(**{**data.__dict__, "action": np.linspace(-2, 2, 10, dtype=np.float32)[:, None]})
    back = Transitions.load(cont.save(tmp_path / "c.npz"))
    assert back.action.dtype == np.float32 and back.action.shape == (10, 1)
    np.testing.assert_array_equal(back.action, cont.action)
