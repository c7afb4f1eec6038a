"""World models train to convergence: per-member early stopping on the validation
objective, best-validation params kept, hold-out members trained the median kept step, the
split by episode, and the reported errors (``split_metrics``) against numpy."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from powerkit.errors import PowerkitError
from powerkit.worldmodels import train as wm_train
from powerkit.worldmodels.params import MLPWorldModelParams


def val_objective(run, params):
    """The training objective of every member's ``params`` on the whole validation split."""
    first = jax.tree.map(lambda x: x[0], params)
    rows = wm_train.training_rows(run.member, first, run.val)
    return np.asarray(jax.jit(wm_train.make_eval(run.member))(params, rows))


# --- stopping ---------------------------------------------------------------------------


def test_stopping_rule_by_hand():
    """StoppingRule: relative improvement, per-member patience, a stopped member's best frozen."""
    rule = wm_train.StoppingRule(2, patience=20, min_improvement=0.1)  # 20 steps: two measurements here
    # An improvement is a value below best × 0.9.
    np.testing.assert_array_equal(rule.observe(10, np.array([1.0, 1.0])), [True, True])
    np.testing.assert_array_equal(rule.observe(20, np.array([0.95, 0.5])), [False, True])  # 0.95 > 0.9
    np.testing.assert_array_equal(rule.observe(30, np.array([0.85, 0.46])), [True, False])  # 0.46 > 0.45
    np.testing.assert_array_equal(rule.observe(40, np.array([0.80, 0.40])), [False, True])  # 0.80 > 0.765
    np.testing.assert_array_equal(rule.observe(50, np.array([0.10, 0.39])), [True, False])
    np.testing.assert_array_equal(rule.observe(60, np.array([0.20, 0.50])), [False, False])  # member 1 stops
    assert list(rule.stopped_at) == [0, 60] and not rule.all_stopped
    # A stopped member keeps its best even when a later value is better.
    np.testing.assert_array_equal(rule.observe(70, np.array([0.01, 0.01])), [True, False])
    np.testing.assert_allclose(rule.best, [0.01, 0.40])
    assert rule.summary(70) == {"steps": [70, 60], "best_step": [70, 40], "stop_reason": ["cap", "patience"]}


def test_stopping_needs_both_patience_steps_and_measurements():
    """Patience shorter than one measurement interval (a large split measured once an epoch)
    still waits ``patience_measurements`` stale measurements: one noisy epoch does not stop it."""
    rule = wm_train.StoppingRule(1, patience=5, min_improvement=0.0, patience_measurements=3)
    rule.observe(100, np.array([1.0]))
    for step in (200, 300):  # 100+ steps past the best, but only 1 and 2 stale measurements
        rule.observe(step, np.array([1.5]))
        assert not rule.all_stopped
    rule.observe(400, np.array([0.5]))  # an improvement resets the count
    rule.observe(500, np.array([0.6]))
    rule.observe(600, np.array([0.6]))
    assert not rule.all_stopped
    rule.observe(700, np.array([0.6]))
    assert list(rule.stopped_at) == [700] and list(rule.best_step) == [400]


def test_members_stop_by_patience_when_the_validation_loss_stalls(small_cartpole_split):
    """A stalled validation loss stops every member by patience, keeping its first measurement."""
    # A learning rate too small to move the loss: with patience below one epoch, every member stops
    # `patience_measurements` measurements (three epochs here) after its first one, keeping its params.
    from powerkit.envs.spaces import ActionSpec
    from powerkit.worldmodels.mlp import MLPMember

    train, val = small_cartpole_split
    member = MLPMember((4,), ActionSpec(discrete=True, size=2), (16,))
    epoch = len(train) // 256
    cfg = MLPWorldModelParams(hidden_sizes=[16], batch_size=256, lr=1e-9, max_steps=100_000, eval_every=1,
                              patience=epoch // 2, patience_measurements=3)
    init_keys, data_keys = wm_train.member_keys_for(jax.random.PRNGKey(0), 2)
    _, history, summary = wm_train.train_members(member, cfg, train, val, train.batch(np.arange(len(train))),
                                                 init_keys, data_keys)
    assert [r["step"] for r in history] == [epoch, 2 * epoch, 3 * epoch, 4 * epoch]
    assert summary == {"steps": [4 * epoch] * 2, "best_step": [epoch] * 2, "stop_reason": ["patience"] * 2}


def test_a_small_cap_stops_members_that_still_improve(small_cartpole_split):
    """A small cap (not patience) stops improving members at the first measurement past it."""
    # With a cap of two epochs the cap, not patience, stops every member, at the first measurement at or
    # past it.
    from powerkit.envs.spaces import ActionSpec
    from powerkit.worldmodels.mlp import MLPMember

    train, val = small_cartpole_split
    member = MLPMember((4,), ActionSpec(discrete=True, size=2), (16,))
    epoch = len(train) // 256
    cfg = MLPWorldModelParams(hidden_sizes=[16], batch_size=256, max_steps=2 * epoch - 1, eval_every=1)
    init_keys, data_keys = wm_train.member_keys_for(jax.random.PRNGKey(0), 2)
    _, history, summary = wm_train.train_members(member, cfg, train, val, train.batch(np.arange(len(train))),
                                                 init_keys, data_keys)
    assert [r["step"] for r in history] == [epoch, 2 * epoch]
    assert summary == {"steps": [2 * epoch] * 2, "best_step": [2 * epoch] * 2, "stop_reason": ["cap"] * 2}
    assert all(set(r) == {"step", "train_minibatch_loss", "val_loss"} for r in history)


def test_bootstrap_gives_each_member_its_own_resample_for_every_epoch():
    """Without bootstrap an epoch is a permutation of the split per member; with it, a
    permutation of the member's own resample (with replacement), the same one every epoch."""
    n, batch = 1000, 100
    keys = wm_train.member_keys_for(jax.random.PRNGKey(3), 3)[1]
    plain = np.asarray(wm_train._epoch_batches(keys, 0, n, batch))  # [10, 3, 100]
    assert plain.shape == (10, 3, 100)
    for m in range(3):
        assert sorted(plain[:, m].ravel()) == list(range(n))
    epochs = [np.asarray(wm_train._epoch_batches(keys, e, n, batch, bootstrap=True)) for e in (0, 1)]
    resamples = np.asarray(wm_train.bootstrap_rows(keys, n))
    for m in range(3):
        first, second = (np.sort(e[:, m].ravel()) for e in epochs)
        np.testing.assert_array_equal(first, np.sort(resamples[m]))  # the member's resample, all of it
        np.testing.assert_array_equal(first, second)  # the same resample in every epoch
        assert not np.array_equal(epochs[0][:, m], epochs[1][:, m])  # in a new order
        assert 0.55 < len(np.unique(first)) / n < 0.71  # ~63% of the rows: 1 - 1/e
    assert len({tuple(np.sort(r)) for r in resamples}) == 3  # every member its own


def test_bootstrap_is_a_training_param_that_changes_the_members(small_cartpole_split):
    """``bootstrap`` reaches training: the same keys train other members with it than without."""
    from powerkit.envs.spaces import ActionSpec
    from powerkit.worldmodels.mlp import MLPMember

    train, val = small_cartpole_split
    member = MLPMember((4,), ActionSpec(discrete=True, size=2), (16,))
    init_keys, data_keys = wm_train.member_keys_for(jax.random.PRNGKey(0), 2)
    example = train.batch(np.arange(len(train)))
    trained = {}
    for bootstrap in (False, True):
        cfg = MLPWorldModelParams(hidden_sizes=[16], batch_size=256, max_steps=1, eval_every=1, bootstrap=bootstrap)
        trained[bootstrap] = wm_train.train_members(member, cfg, train, val, example, init_keys, data_keys)[0]
    w = {b: np.asarray(p.layers[0]["w"]) for b, p in trained.items()}
    assert np.all(np.isfinite(w[True]))
    assert not np.allclose(w[True], w[False])


def test_eval_every_is_rounded_to_whole_epochs(small_cartpole_split):
    """eval_every is rounded to whole epochs of the training split."""
    # eval_every = 2.6 epochs of minibatches: a measurement every 3 epochs.
    from powerkit.envs.spaces import ActionSpec
    from powerkit.worldmodels.mlp import MLPMember

    train = small_cartpole_split[0]
    member = MLPMember((4,), ActionSpec(discrete=True, size=2), (16,))
    epoch = len(train) // 256
    cfg = MLPWorldModelParams(hidden_sizes=[16], batch_size=256, eval_every=int(2.6 * epoch))
    rows = wm_train.training_rows(member, member.init(jax.random.PRNGKey(0), train.batch(np.arange(8))), train)
    import optax

    _, epochs, steps = wm_train.make_segment(member, optax.adam(1e-3), cfg, rows, host=False)
    assert (epochs, steps) == (3, 3 * epoch)


def test_each_member_keeps_its_best_validation_params(patience_run):
    """Each member keeps its best-validation params (before it stopped), not its last ones."""
    # The kept params of each member are those of its best measurement before it stopped: their validation
    # objective is that measurement's (the minimum of its curve up to its stop), not the last row's, even
    # though the members went on training.
    run = patience_run
    kept_val = val_objective(run, run.kept)
    curves = np.array([r["val_loss"] for r in run.history])  # [measurements, M]
    steps = np.array([r["step"] for r in run.history])
    for i in range(3):
        until_stop = curves[steps <= run.summary["steps"][i], i]
        np.testing.assert_allclose(kept_val[i], until_stop.min(), rtol=1e-5)
        np.testing.assert_allclose(kept_val[i], curves[steps == run.summary["best_step"][i], i], rtol=1e-5)
        assert run.summary["stop_reason"][i] == "patience"
    # Not vacuous: the final rows differ from the kept ones (training went on for all members
    # until the last stopped, and a noisy curve rose after its best).
    assert (np.abs(curves[-1] - kept_val) > 1e-3 * kept_val).any()


def test_lr_schedule_is_a_cosine_to_the_final_fraction():
    """The LR is a cosine from lr to lr x lr_final_fraction over max_steps, flat after."""
    # Cosine from lr to lr × lr_final_fraction over max_steps, flat after.
    schedule = wm_train.lr_schedule(MLPWorldModelParams(lr=1e-3, max_steps=1000, lr_final_fraction=0.1))
    np.testing.assert_allclose([schedule(s) for s in (0, 500, 1000, 5000)], [1e-3, 5.5e-4, 1e-4, 1e-4], rtol=1e-5)


def test_epochs_is_refused_with_a_clear_error():
    """The removed `epochs` key is refused with an error naming what replaced it."""
    # The removed `epochs` key says what replaced it.
    with pytest.raises(ValueError, match="epochs: world models now train until .* max_steps"):
        MLPWorldModelParams(epochs=5)


# --- the ensemble: hold-out members and reported errors ---------------------------------


@pytest.fixture(scope="module")
def holdout_ensemble(random_cartpole_data, cartpole_env):
    """3 members + 2 hold-out members on 4000 rows (patience stops them), and the splits."""
    from powerkit.manifest import EnsembleSpec
    from powerkit.worldmodels.mlp import make_mlp_world_model
    from tests.conftest import StubContext

    data = random_cartpole_data.rows(np.arange(4000))
    params = MLPWorldModelParams(hidden_sizes=[32], batch_size=128, lr=3e-2, lr_final_fraction=1.0, max_steps=2000,
                                 eval_every=1, patience=50, min_improvement=0.0, val_fraction=0.2)
    key = jax.random.PRNGKey(5)
    trained = make_mlp_world_model(params).train(StubContext(cartpole_env, key), data,
                                                 EnsembleSpec(members=3, holdout=2))
    train, val = wm_train.split_dataset(data, 0.2, jax.random.split(key)[0])  # the split train_ensemble made
    return trained, train, val


def test_holdout_members_train_the_median_kept_step_in_whole_epochs_of_their_split(holdout_ensemble):
    """Hold-out members train median(best_step) steps, in whole epochs of their split, no early stop."""
    # Hold-out members (trained on the validation split) take as many steps as the median member's kept
    # params had, rounded to whole epochs of their own split; no early stopping.
    trained, _, val = holdout_ensemble
    assert trained.training["stop_reason"] == ["patience"] * 3
    target = float(np.median(trained.training["best_step"]))
    val_epoch = len(val) // 128
    steps = trained.holdout_training["steps"]
    assert steps[0] == steps[1] and steps[0] % val_epoch == 0
    assert abs(steps[0] - target) <= val_epoch / 2
    assert trained.holdout_training["stop_reason"] == ["steps"] * 2
    assert len(trained.holdout_history) == 1 and trained.holdout_history[0]["step"] == steps[0]
    assert trained.holdout_members == 2


def np_split_errors(member, params, data, target_var):
    """Per member: the MSE over rows and [next_obs, reward] dims, and per dim, with numpy."""
    obs, act = np.asarray(data.obs, np.float32), np.asarray(data.action)
    target = np.concatenate([data.next_obs, data.reward[:, None]], 1).astype(np.float64)
    mse, per_dim = [], []
    for m in range(jax.tree.leaves(params)[0].shape[0]):
        next_obs, reward, _ = member.apply(jax.tree.map(lambda x, m=m: x[m], params), obs, act)
        err = np.concatenate([np.asarray(next_obs), np.asarray(reward)[:, None]], 1) - target
        per_dim.append((err**2).mean(0))
        mse.append((err**2).mean())
    return np.array(mse), np.array(per_dim)


def test_split_metrics_are_the_kept_params_errors_on_each_whole_split(holdout_ensemble):
    """split_metrics (mse, half_mse, normalised_mse) equal a numpy computation on each whole split."""
    # train_loss / val_loss are the kept params' raw MSE on the whole splits (checked with numpy);
    # half_mse is half of it; normalised_mse divides each varying dim by its variance.
    trained, train, val = holdout_ensemble
    delta = np.concatenate([train.next_obs - train.obs, train.reward[:, None]], 1).astype(np.float64)
    var = delta.var(0)
    np.testing.assert_allclose(wm_train.target_variance(train), var, rtol=1e-4, atol=1e-10)
    assert var[-1] < 1e-12  # CartPole's reward is always 1: not a dimension to normalise by
    for split, data in (("train", train), ("val", val)):
        m = trained.metrics[split]
        mse, per_dim = np_split_errors(trained.member, trained.params, data, var)
        np.testing.assert_allclose(m["mse"], mse, rtol=1e-4)
        np.testing.assert_allclose(m["mse_per_dim"], per_dim, rtol=1e-4, atol=1e-12)
        np.testing.assert_allclose(m["half_mse"], 0.5 * np.asarray(m["mse"]), rtol=1e-12)
        np.testing.assert_allclose(m["normalised_mse"], (per_dim[:, :4] / var[:4]).mean(1), rtol=1e-4)
        assert all(row[-1] is None for row in m["normalised_mse_per_dim"])
    assert trained.train_loss == trained.metrics["train"]["mse"] and trained.val_loss == trained.metrics["val"]["mse"]
    # The hold-out members: the same metrics of their own params.
    mse, _ = np_split_errors(trained.member, trained.holdout_params, val, var)
    np.testing.assert_allclose(trained.holdout_metrics["val"]["mse"], mse, rtol=1e-4)


def test_flag_diverged_flags_a_tenfold_outlier():
    """flag_diverged flags only members above 10x the median validation loss."""
    # A member whose validation loss is above 10× the members' median is flagged, only it.
    assert wm_train.flag_diverged([1.0, 1.2, 0.9, 12.5]) == [False, False, False, True]
    assert wm_train.flag_diverged([1.0, 1.0, 9.9]) == [False, False, False]
    assert wm_train.flag_diverged([1.0, 1.0, 10.0]) == [False, False, False]  # above 10×, not at it
    assert wm_train.flag_diverged([2.0, 1.0, 30.0, 1.0, 25.0]) == [False, False, True, False, True]


# --- the split -------------------------------------------------------------------------


@pytest.mark.parametrize("val_fraction", [0.1, 0.3])
def test_split_is_by_episode_and_holds_out_about_val_fraction(random_cartpole_data, val_fraction):
    """split_dataset puts no episode on both sides and holds out about val_fraction of the rows."""
    # No episode has rows on both sides; the held-out rows are val_fraction of the rows up to the last
    # held-out episode (kept whole); another key holds out other episodes.
    data = random_cartpole_data
    train, val = wm_train.split_dataset(data, val_fraction, jax.random.PRNGKey(0))
    assert len(train) + len(val) == len(data)
    assert not set(train.episode_id) & set(val.episode_id)
    n_val = round(len(data) * val_fraction)
    longest = np.bincount(data.episode_id - data.episode_id.min()).max()
    assert n_val <= len(val) < n_val + longest
    # Every row is on exactly one side.
    assert sorted(np.concatenate([train.obs_index, val.obs_index])) == sorted(data.obs_index)
    _, other = wm_train.split_dataset(data, val_fraction, jax.random.PRNGKey(1))
    assert set(other.episode_id) != set(val.episode_id)


def test_split_of_a_single_episode_is_refused(random_cartpole_data):
    """A single episode cannot be split by episode: a clear error."""
    # One episode cannot be split by episode: a clear error, not an empty training split.
    data = random_cartpole_data
    one = data.rows(np.flatnonzero(data.episode_id == data.episode_id[0]))
    with pytest.raises(PowerkitError, match="too few to hold"):
        wm_train.split_dataset(one, 0.1, jax.random.PRNGKey(0))


# --- open-loop error ----------------------------------------------------------------------


def linear_episodes(episodes: int, length: int, seed: int = 0):
    """Episodes of x' = 0.9·x + a (2 dims, actions in [-1, 1]), as a file loader hands them over
    (rows in time order within each episode, each row its own copy of obs and next_obs)."""
    from powerkit.data.transitions import Transitions

    rng = np.random.default_rng(seed)
    obs, act, nxt, ep = [], [], [], []
    for e in range(episodes):
        x = rng.normal(size=2)
        for _ in range(length):
            a = rng.uniform(-1, 1, size=2)
            obs.append(x), act.append(a), nxt.append(0.9 * x + a), ep.append(e)
            x = 0.9 * x + a
    obs, act, nxt = (np.asarray(v, np.float32) for v in (obs, act, nxt))
    n = len(obs)
    return Transitions.from_arrays(obs, act, np.zeros(n, np.float32), nxt, np.zeros(n, bool), obs[:1],
                                   episode_id=np.asarray(ep))


@dataclass(frozen=True)
class LinearMember:
    """x' = params["a"]·x + action (params stacked over members)."""

    obs_shape: tuple = (2,)

    def apply(self, params, obs, action):
        return params["a"] * obs + action, jnp.zeros(obs.shape[:-1]), {}


def test_open_loop_error_is_zero_for_the_true_dynamics_and_grows_for_a_biased_member():
    """The true dynamics have no error at any horizon; a member 5% off compounds it step by step;
    a horizon longer than every episode is dropped (none left: None)."""
    data = linear_episodes(episodes=6, length=60)
    params = {"a": jnp.asarray([0.9, 0.95])}  # member 0: exact; member 1: 5% off
    out = wm_train.open_loop_error(LinearMember(), params, data, horizons=(1, 10, 50), episodes=4)
    assert out["episodes"] == 4 and out["horizons"] == [1, 10, 50]
    exact, biased = np.asarray(out["per_member"])
    np.testing.assert_allclose(exact, 0.0, atol=1e-10)
    assert 0 < biased[0] < biased[1] < biased[2]
    assert wm_train.open_loop_error(LinearMember(), params, data, horizons=(61,)) is None
    assert wm_train.open_loop_error(LinearMember(), params, data, horizons=(1, 61))["horizons"] == [1]


def test_episode_windows_follow_time_order_and_skip_broken_chains():
    """Rows come out in time order per episode even when the dataset's rows are shuffled; a
    window starts after a break in the chain, and an episode with no unbroken window is left out."""
    data = linear_episodes(episodes=3, length=20)
    perm = np.random.default_rng(1).permutation(len(data))
    shuffled = dataclasses.replace(data, obs_index=data.obs_index[perm], next_index=data.next_index[perm],
                                   action=data.action[perm], reward=data.reward[perm],
                                   terminated=data.terminated[perm], timeout=data.timeout[perm],
                                   episode_id=data.episode_id[perm])
    rows = wm_train.episode_windows(shuffled, 20)
    assert rows.shape == (3, 20)
    np.testing.assert_array_equal(shuffled.frames[shuffled.next_index[rows[:, :-1]]],
                                  shuffled.frames[shuffled.obs_index[rows[:, 1:]]])
    gap = dataclasses.replace(data, episode_id=np.where(np.arange(len(data)) == 5, 1, data.episode_id))
    # Episode 0 lost its row 5 (no 19 chained rows left); episode 1 gained it before its own first
    # row, so its window starts at its own first row; episode 2 is whole.
    rows = wm_train.episode_windows(gap, 19)
    np.testing.assert_array_equal(gap.episode_id[rows[:, 0]], [1, 2])
    np.testing.assert_array_equal(rows[:, 0], [20, 40])
    np.testing.assert_array_equal(wm_train.episode_windows(gap, 5)[0], np.arange(5))  # before the gap
