import dataclasses

import numpy as np
import pytest

from powerkit.data.transitions import FORMAT_VERSION, Transitions, frames_once
from powerkit.errors import PowerkitError


def small(n=10, d=4):
    rng = np.random.default_rng(0)
    return Transitions.from_arrays(
        obs=rng.normal(size=(n, d)).astype(np.float32), action=rng.integers(0, 2, n).astype(np.int32),
        reward=np.ones(n, np.float32), next_obs=rng.normal(size=(n, d)).astype(np.float32),
        terminated=rng.random(n) < 0.1, start_obs=rng.normal(size=(3, d)).astype(np.float32),
        env_id="CartPole-v1", source="test", behavior_returns=[1.0, 2.0],
    )


def test_round_trip_keeps_every_array_and_field(tmp_path):
    data = small()
    path = data.save(tmp_path / "d.npz")
    back = Transitions.load(path)
    for key in ("obs", "action", "reward", "next_obs", "terminated", "start_obs",
                "frames", "obs_index", "next_index", "timeout", "episode_id", "start_index"):
        np.testing.assert_array_equal(getattr(back, key), getattr(data, key))
    assert (back.env_id, back.source, back.behavior_returns) == ("CartPole-v1", "test", [1.0, 2.0])
    assert back.obs_shape == data.obs_shape == (4,)
    # No pickled objects: numpy reads it back with pickling disabled.
    with np.load(path, allow_pickle=False) as f:
        assert set(f.files) >= {"frames", "obs_index", "next_index", "start_index", "episode_id", "timeout"}
        assert int(f["format_version"]) == FORMAT_VERSION == 2


def test_version_1_files_still_load(tmp_path):
    """A file of the first format (obs and next_obs stored apart, no episodes) reads back
    with every row's arrays, no timeouts and one episode id per row."""
    data = small()
    path = tmp_path / "v1.npz"
    np.savez(path, obs=data.obs, action=data.action, reward=data.reward, next_obs=data.next_obs,
             terminated=data.terminated, start_obs=data.start_obs, env_id=np.str_("CartPole-v1"),
             source=np.str_("old"), behavior_returns=np.asarray([3.0]))
    back = Transitions.load(path)
    for key in ("obs", "action", "reward", "next_obs", "terminated", "start_obs"):
        np.testing.assert_array_equal(getattr(back, key), getattr(data, key))
    assert not back.timeout.any() and len(np.unique(back.episode_id)) == len(back)
    assert (back.env_id, back.source, back.behavior_returns) == ("CartPole-v1", "old", [3.0])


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

    return SimpleNamespace(env=SimpleNamespace(env_id="CartPole-v1", obs_shape=(4,), action_spec=action_spec))


@pytest.mark.parametrize("action, message", [
    (np.arange(10) % 7, r"actions span 0\.\.6, but the env has 2 actions"),
    (np.zeros((10, 1), np.float32), r"actions are float32 \[10, 1\], but the env's are discrete"),
])
def test_file_dataset_whose_actions_do_not_fit_the_env_is_refused(tmp_path, action, message):
    import dataclasses

    from powerkit.data.files import load_dataset
    from powerkit.data.params import FileDatasetParams
    from powerkit.envs.spaces import ActionSpec

    path = dataclasses.replace(small(), action=action).save(tmp_path / "d.npz")
    ctx = file_ctx(ActionSpec(discrete=True, size=2))
    with pytest.raises(PowerkitError, match=message):
        load_dataset(FileDatasetParams(path=str(path)), ctx)
    ok = small().save(tmp_path / "ok.npz")
    assert len(load_dataset(FileDatasetParams(path=str(ok)), ctx)) == 10


def hopper_like(obs_width=11, action=None, n=10):
    rng = np.random.default_rng(0)
    return Transitions.from_arrays(
        obs=rng.normal(size=(n, obs_width)).astype(np.float32),
        action=rng.uniform(-1, 1, (n, 3)).astype(np.float32) if action is None else action,
        reward=np.ones(n, np.float32), next_obs=rng.normal(size=(n, obs_width)).astype(np.float32),
        terminated=rng.random(n) < 0.1, start_obs=rng.normal(size=(3, obs_width)).astype(np.float32),
        env_id="hopper", source="test")


@pytest.mark.parametrize("data, message", [
    (lambda: hopper_like(obs_width=17), r"observations of shape \[17\], hopper has \[11\]"),
    (lambda: hopper_like(action=np.zeros((10, 6), np.float32)),
     r"actions are float32 \[10, 6\], but the env's are continuous: floats \[N, 3\]"),
])
def test_continuous_file_dataset_of_the_wrong_width_is_refused_naming_both_shapes(tmp_path, data, message):
    """A Brax dataset file written for another env (HalfCheetah's 17-wide observations or
    6-wide actions for Hopper's 11 and 3) is refused, naming the file's shape and the env's."""
    from types import SimpleNamespace

    from powerkit.data.files import load_dataset
    from powerkit.data.params import FileDatasetParams
    from powerkit.envs.spaces import ActionSpec

    ctx = SimpleNamespace(env=SimpleNamespace(env_id="hopper", obs_shape=(11,), action_spec=ActionSpec(
        discrete=False, size=3, low=(-1.0,) * 3, high=(1.0,) * 3)))
    with pytest.raises(PowerkitError, match=message):
        load_dataset(FileDatasetParams(path=str(data().save(tmp_path / "d.npz"))), ctx)
    assert len(load_dataset(FileDatasetParams(path=str(hopper_like().save(tmp_path / "ok.npz"))), ctx)) == 10


def test_file_dataset_with_nan_rows_is_refused(tmp_path):
    import dataclasses

    from powerkit.data.files import load_dataset
    from powerkit.data.params import FileDatasetParams
    from powerkit.envs.spaces import ActionSpec

    data = small()
    frames = data.frames.copy()
    frames[data.next_index[[2, 5]], 1] = np.nan  # the s' of rows 2 and 5 (frames of their own here)
    path = dataclasses.replace(data, frames=frames).save(tmp_path / "d.npz")
    with pytest.raises(PowerkitError, match="'next_obs' has 2 rows with NaN or inf"):
        load_dataset(FileDatasetParams(path=str(path)), file_ctx(ActionSpec(discrete=True, size=2)))


def test_missing_arrays_are_named(tmp_path):
    path = tmp_path / "partial.npz"
    np.savez(path, obs=np.zeros((3, 4)))
    with pytest.raises(PowerkitError, match=r"missing arrays \['action'"):
        Transitions.load(path)


def test_mismatched_lengths_are_rejected():
    import dataclasses

    data = small()
    with pytest.raises(PowerkitError, match="'reward' has 9 rows"):
        Transitions.from_arrays(data.obs, data.action, data.reward[:-1], data.next_obs, data.terminated,
                                data.start_obs)
    with pytest.raises(PowerkitError, match="'episode_id' has 9 rows"):
        dataclasses.replace(data, episode_id=data.episode_id[:-1])
    with pytest.raises(PowerkitError, match="'next_index' points outside the 23 stored observations"):
        dataclasses.replace(data, next_index=data.next_index + 5)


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
    assert part.frames is data.frames  # rows over the same frames: no observation copied
    assert "5% of 200 transitions" in part.source
    assert data.subsample(100, seed=0) is data


def test_best_episodes_keeps_the_whole_episodes_with_the_highest_returns():
    """Guards ``best_episodes`` (what ``agent.params.bc_episodes`` imitates): whole episodes,
    ranked by the sum of their rewards, not by their length or their ids; at least one."""
    rng = np.random.default_rng(0)
    lengths = [5, 3, 8, 2, 6]  # episode 2 is the longest and not the best
    per_step = [1.0, 4.0, 0.5, 3.0, 2.0]  # returns 5, 12, 4, 6, 12
    episode_id = np.repeat(np.arange(5), lengths)
    n = len(episode_id)
    data = Transitions.from_arrays(
        obs=rng.normal(size=(n, 2)).astype(np.float32), action=np.zeros(n, np.int32),
        reward=np.repeat(per_step, lengths).astype(np.float32), next_obs=rng.normal(size=(n, 2)).astype(np.float32),
        terminated=np.zeros(n, bool), start_obs=np.zeros((1, 2), np.float32), episode_id=episode_id)
    best = data.best_episodes(0.4)
    assert sorted(set(best.episode_id.tolist())) == [1, 4]
    assert len(best) == 3 + 6 and best.frames is data.frames  # whole episodes, over the same frames
    assert set(data.best_episodes(0.01).episode_id.tolist()) <= {1, 4} and len(data.best_episodes(0.01)) > 0
    assert len(data.best_episodes(1.0)) == n


def test_subsample_split_leaves_out_exactly_the_rows_it_did_not_keep():
    data = small(n=200)
    kept, left = data.subsample_split(5, seed=0)
    np.testing.assert_array_equal(kept.obs_index, data.subsample(5, seed=0).obs_index)
    assert len(kept) + len(left) == len(data)
    # Each row of the dataset is on exactly one side (rows are told apart by their frames).
    assert sorted(np.r_[kept.obs_index, left.obs_index].tolist()) == sorted(data.obs_index.tolist())
    whole, none = data.subsample_split(100, seed=0)
    assert whole is data and none is None
    few = left.at_most(20, seed=0)
    assert len(few) == 20 and set(few.obs_index.tolist()) <= set(left.obs_index.tolist())
    assert left.at_most(10_000) is left


def test_continuous_actions_round_trip_as_float_rows(tmp_path):
    data = small()
    cont = Transitions(**{**data.__dict__, "action": np.linspace(-2, 2, 10, dtype=np.float32)[:, None]})
    back = Transitions.load(cont.save(tmp_path / "c.npz"))
    assert back.action.dtype == np.float32 and back.action.shape == (10, 1)
    np.testing.assert_array_equal(back.action, cont.action)


def test_frames_once_stores_a_linked_next_observation_as_the_next_rows_frame():
    """Two episodes (3 and 2 rows) in collection order: within an episode s' of a row is s of
    the next, so it is stored once; each episode's last s' has a frame of its own."""
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(5, 4)).astype(np.float32)
    next_obs = np.concatenate([obs[1:3], rng.normal(size=(1, 4)), obs[4:5], rng.normal(size=(1, 4))]).astype(np.float32)
    links = np.array([True, True, False, True, False])
    frames, obs_index, next_index = frames_once(obs, next_obs, links)
    assert len(frames) == 5 + 2  # every s once, plus the two episode ends' s'
    np.testing.assert_array_equal(obs_index, np.arange(5))
    np.testing.assert_array_equal(next_index[links], obs_index[1:][links[:-1]])  # no copy
    assert len({*next_index[~links]} & {*obs_index}) == 0
    np.testing.assert_array_equal(frames[obs_index], obs)
    np.testing.assert_array_equal(frames[next_index], next_obs)
    # A link whose two observations differ is dropped: s' keeps its own value.
    broken = next_obs.copy()
    broken[0] += 1.0
    frames, obs_index, next_index = frames_once(obs, broken, links)
    assert len(frames) == 5 + 3 and next_index[0] >= 5
    np.testing.assert_array_equal(frames[next_index], broken)


def assert_each_observation_stored_once(data: Transitions) -> None:
    """Collection order is the order of ``obs_index`` (curation lays ``s`` frames out in it
    before shuffling the rows): a row that does not end its episode has as ``s'`` the very
    frame of the next row's ``s``, so the frames are the rows' ``s`` plus one ``s'`` per episode."""
    order = np.argsort(data.obs_index, kind="stable")
    np.testing.assert_array_equal(data.obs_index[order], np.arange(len(data)))
    ends = (data.terminated | data.timeout)[order]
    same_episode = data.episode_id[order][1:] == data.episode_id[order][:-1]
    np.testing.assert_array_equal(same_episode, ~ends[:-1])  # an episode goes on exactly until its end
    linked = order[:-1][~ends[:-1]]
    np.testing.assert_array_equal(data.next_index[linked], data.obs_index[order[1:][~ends[:-1]]])
    assert len(data.frames) == len(data) + len(np.unique(data.episode_id))


def assert_episodes_consistent(data: Transitions) -> None:
    """Every row has an episode; the rows of an episode are consecutive in collection order,
    and at most one of them is terminated or a timeout: the last one."""
    assert data.episode_id.shape == data.timeout.shape == (len(data),)
    assert data.episode_id.dtype == np.int64 and data.timeout.dtype == bool
    order = np.argsort(data.obs_index, kind="stable")  # collection order
    episode = data.episode_id[order]
    assert (np.diff(episode) >= 0).all()  # an episode's rows are not interleaved with another's
    ends = (data.terminated | data.timeout)[order]
    per_episode = np.bincount(episode - episode.min(), weights=ends)
    assert per_episode.max() <= 1
    last_of_episode = np.r_[episode[1:] != episode[:-1], True]
    assert not (ends & ~last_of_episode).any()  # an end is its episode's last row


def assert_whole_episodes(data: Transitions) -> None:
    """Every episode is complete: exactly one end (termination or time limit) and it is the
    episode's last row, and every episode starts at one of the dataset's start states."""
    assert_episodes_consistent(data)
    order = np.argsort(data.obs_index, kind="stable")
    episode = data.episode_id[order]
    ends = (data.terminated | data.timeout)[order]
    np.testing.assert_array_equal(np.bincount(episode - episode.min(), weights=ends), 1)
    first_of_episode = np.r_[True, episode[1:] != episode[:-1]]
    np.testing.assert_array_equal(np.sort(data.obs_index[order][first_of_episode]), np.sort(data.start_index))


def test_collected_data_stores_each_observation_once_with_consistent_episodes(random_cartpole_data):
    """Random-policy CartPole collected and stored as curation does (``collect_episodes``,
    ``episodes_to_transitions``): whole episodes until 20k rows, each ending by the rule."""
    data = random_cartpole_data
    assert_each_observation_stored_once(data)
    assert_whole_episodes(data)
    # Random play ends every episode by the rule long before the 500-step limit; none is cut.
    assert data.terminated.sum() > 100 and data.timeout.sum() == 0
    assert 20_000 <= len(data) < 20_000 + 500  # the episode crossing the quota is kept whole
    assert len(data.frames) < 1.1 * len(data)  # not the 2x of obs and next_obs stored apart
    # The views equal the rows as collected: s' of a linked row is the next row's s.
    obs, next_obs = data.obs, data.next_obs
    order = np.argsort(data.obs_index)
    going_on = ~(data.terminated | data.timeout)[order][:-1]
    np.testing.assert_array_equal(next_obs[order[:-1]][going_on], obs[order[1:]][going_on])


def _two_episodes_of_frames() -> Transitions:
    """Episodes of 3 and 2 rows laid out by frames_once, rows shuffled as curation does."""
    obs = np.arange(5, dtype=np.float32)[:, None] * np.ones((1, 2), np.float32)
    next_obs = np.array([1, 2, 10, 4, 11], np.float32)[:, None] * np.ones((1, 2), np.float32)
    links = np.array([True, True, False, True, False])
    frames, obs_index, next_index = frames_once(obs, next_obs, links)
    perm = np.array([3, 0, 4, 2, 1])
    return Transitions(frames=frames, obs_index=obs_index[perm], next_index=next_index[perm],
                       action=np.zeros(5, np.int32), reward=np.zeros(5, np.float32),
                       terminated=np.zeros(5, bool), timeout=np.zeros(5, bool),
                       episode_id=np.array([0, 0, 0, 1, 1])[perm], start_index=np.array([0, 3]))


def test_frame_stacks_are_the_last_k_frames_of_the_episode_by_index():
    data = _two_episodes_of_frames()
    stacks = data.stack_index(3)
    values = data.frames[stacks][..., 0]  # each frame's value names it
    # frames: 0 1 2 3 4 (every s), then 10 (episode 0's last s'), 11 (episode 1's)
    np.testing.assert_array_equal(values, [[0, 0, 0], [0, 0, 1], [0, 1, 2], [3, 3, 3], [3, 3, 4],
                                           [1, 2, 10], [3, 4, 11]])
    stacked = dataclasses.replace(data, frame_stack=3)  # observations as stacks, concatenated
    assert stacked.obs_shape == (6,)
    batch = stacked.batch(np.arange(5))
    assert batch.obs.shape == (5, 6)
    for r in range(5):  # s' of a row is its s's stack moved on by one frame
        np.testing.assert_array_equal(batch.next_obs[r, :-2], batch.obs[r, 2:])
    np.testing.assert_array_equal(stacked.start_obs[:, ::2], [[0, 0, 0], [3, 3, 3]])


def test_frame_stacks_survive_a_subsample_and_a_file(tmp_path):
    data = _two_episodes_of_frames()
    few = data.rows(np.array([0]))  # one row left; its frames' predecessors are still known
    np.testing.assert_array_equal(few.stack_index(3), data.stack_index(3))
    back = Transitions.load(data.save(tmp_path / "d.npz"))
    np.testing.assert_array_equal(back.frame_prev, data.frame_prev)
    with pytest.raises(PowerkitError, match="frame_prev"):
        Transitions(**{**data.__dict__, "frame_prev": np.zeros(3, np.int64)})
