"""The per-step regret scores and their per-level aggregation, against a numpy reference.

The rollout is fixed by hand; GAE advantages and returns-to-go are computed here with a
plain numpy loop (the same recursion PPO uses: reset at dones, bootstrap from the last
value at the rollout's end), and the aggregation is the env's own ``trajectory_scores``
(per level, the mean over the trajectories that ended in a rollout of each one's mean
per-step score, trajectories carried across rollouts), against a numpy loop too.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from powerkit.agents.ppo.batch_env import RolloutSummary
from powerkit.samplers.params import PLRParams
from powerkit.samplers.plr import make_plr
from powerkit.samplers.scores import (
    MAX_MC, Score, as_score, l1_value_loss, make_max_mc, max_mc_score, positive_value_loss,
)
from powerkit.worldmodels.env import EnsembleBatchEnv, TrajectoryScore, trajectory_scores

GAMMA, LAM = 0.99, 0.95
SCORES = ["l1_value_loss", "positive_value_loss", "max_mc"]


def max_mc_first_rollout(rollout, num_levels):
    """MaxMC on a first rollout: the Score's update from its initial state (no best yet)."""
    per_step, _ = MAX_MC.update(MAX_MC.init(num_levels), rollout, num_levels)
    return per_step


SCORE_FNS = {"l1_value_loss": l1_value_loss, "positive_value_loss": positive_value_loss,
             "max_mc": max_mc_first_rollout}


# --- numpy reference ----------------------------------------------------------------------


def np_gae_and_returns(reward, value, done, last_value, gamma=GAMMA, lam=LAM):
    """GAE(γ, λ) advantages and discounted returns-to-go, [T, N], float64."""
    T, N = reward.shape
    adv = np.zeros((T, N))
    ret = np.zeros((T, N))
    for n in range(N):
        next_adv, next_value, next_ret = 0.0, last_value[n], last_value[n]
        for t in reversed(range(T)):
            not_done = 1.0 - float(done[t, n])
            delta = reward[t, n] + gamma * next_value * not_done - value[t, n]
            next_adv = delta + gamma * lam * not_done * next_adv
            next_ret = reward[t, n] + gamma * not_done * next_ret
            adv[t, n], ret[t, n] = next_adv, next_ret
            next_value = value[t, n]
    return adv, ret


def np_max_mc(level, value, returns, num_levels):
    best = np.full(num_levels, -np.inf)
    for lvl in range(num_levels):
        mask = level == lvl
        if mask.any():
            best[lvl] = returns[mask].max()
    return best[level] - value


def np_per_step(name, rollout, num_levels):
    if name == "l1_value_loss":
        return np.abs(rollout["advantage"])
    if name == "positive_value_loss":
        return np.maximum(rollout["advantage"], 0.0)
    return np_max_mc(rollout["level"], rollout["value"], rollout["returns"], num_levels)


def np_trajectory_scores(per_step, level, done, num_levels, carried=None):
    """Per level: the mean over the trajectories that ended in this rollout of each one's
    mean per-step score, and how many ended; a trajectory is an env's steps in one level
    until its episode ends or the next step is in another level, carried across rollouts
    (``carried``: per env ``(total, steps, level)``). Returns (score, count, carry)."""
    T, N = per_step.shape
    carried = [(0.0, 0, -1)] * N if carried is None else carried
    sums, count, carry = np.zeros(num_levels), np.zeros(num_levels, int), []
    for n in range(N):
        total, steps, lvl = carried[n]
        for t in range(T):
            if level[t, n] != lvl:  # a trajectory carried in another level is not this one
                total, steps = 0.0, 0
            total, steps, lvl = total + per_step[t, n], steps + 1, level[t, n]
            if done[t, n] or (t + 1 < T and level[t + 1, n] != lvl):
                sums[lvl] += total / steps
                count[lvl] += 1
                total, steps, lvl = 0.0, 0, -1
        carry.append((total, steps, lvl))
    return np.where(count > 0, sums / np.maximum(count, 1), 0.0), count, carry


# --- the fixed rollout --------------------------------------------------------------------

M = 3
# T = 6, N = 3.
#   env 0: two episodes, done at t=2 and t=5; level 0 for the first, level 1 for the second.
#   env 1: no done at all (its episode is longer than the rollout); level 2 throughout.
#   env 2: a new level every step, as with dr_step: [1, 0, 1, 0, 0, 1]; done at t=3.
LEVEL = np.array([
    [0, 2, 1],
    [0, 2, 0],
    [0, 2, 1],
    [1, 2, 0],
    [1, 2, 0],
    [1, 2, 1],
], np.int32)
DONE = np.array([
    [0, 0, 0],
    [0, 0, 0],
    [1, 0, 0],
    [0, 0, 1],
    [0, 0, 0],
    [1, 0, 0],
], bool)
REWARD = np.array([
    [1.0, 0.5, 0.0],
    [1.0, 0.0, 1.0],
    [0.0, 2.0, -1.0],
    [1.0, 0.5, 0.5],
    [3.0, 0.0, 1.0],
    [1.0, 1.0, 0.0],
])
VALUE = np.array([
    [2.0, 3.0, 0.5],
    [1.5, 2.5, 1.0],
    [0.3, 2.0, -0.5],
    [4.0, 1.0, 1.2],
    [3.5, 0.8, 0.4],
    [0.9, 1.5, 0.1],
])
LAST_VALUE = np.array([0.4, 1.5, -0.2])


def rollout_dict(level, done, reward, value, last_value):
    adv, ret = np_gae_and_returns(reward, value, done, last_value)
    return dict(level=level, value=value, reward=reward, done=done, advantage=adv, returns=ret)


def to_summary(r: dict) -> RolloutSummary:
    return RolloutSummary(
        level=jnp.asarray(r["level"], jnp.int32), value=jnp.asarray(r["value"], jnp.float32),
        reward=jnp.asarray(r["reward"], jnp.float32), done=jnp.asarray(r["done"], bool),
        advantage=jnp.asarray(r["advantage"], jnp.float32), returns=jnp.asarray(r["returns"], jnp.float32),
    )


FIXED = rollout_dict(LEVEL, DONE, REWARD, VALUE, LAST_VALUE)


def bare_env(score: str, num_levels: int) -> EnsembleBatchEnv:
    """A bare EnsembleBatchEnv (no world model) whose PLR sampler scores with ``score``."""
    env = EnsembleBatchEnv.__new__(EnsembleBatchEnv)
    env.sampler = make_plr(PLRParams(score=score))
    env.score = as_score(env.sampler.score)
    env.num_levels = num_levels
    return env


@functools.lru_cache(maxsize=None)
def level_scores_fn(score: str, num_levels: int):
    """The sampler's score on a first rollout (the Score's initial state), aggregated by the
    env's own ``trajectory_scores`` from ``carried`` (default: no trajectory in progress),
    jitted once per (score, M). Returns (LevelScores, TrajectoryScore)."""
    env = bare_env(score, num_levels)

    def level_scores(rollout, carried):
        per_step, _ = env.score.update(env.score.init(num_levels), rollout, num_levels)
        return trajectory_scores(per_step, rollout, carried, num_levels)

    jitted = jax.jit(level_scores)
    return lambda rollout, carried=None: jitted(
        rollout, TrajectoryScore.empty(rollout.level.shape[1]) if carried is None else carried)


@functools.lru_cache(maxsize=None)
def aggregate_fn(num_levels: int):
    """``trajectory_scores`` of a given per-step score, jitted once per M."""
    return jax.jit(functools.partial(trajectory_scores, num_levels=num_levels))


@functools.lru_cache(maxsize=None)
def per_step_fn(score: str, num_levels: int):
    return jax.jit(functools.partial(SCORE_FNS[score], num_levels=num_levels))


def close(actual, expected, rtol=1e-5, atol=1e-5):
    np.testing.assert_allclose(np.asarray(actual, np.float64), np.asarray(expected, np.float64), rtol=rtol, atol=atol)


# --- the reference itself, spot-checked by hand ------------------------------------------


def test_numpy_reference_by_hand():
    # env 1, last step (no done): δ = r + γ·last_value − V = 1 + 0.99·1.5 − 1.5 = 0.985 = A;
    # return-to-go = 1 + 0.99·1.5 = 2.485
    assert FIXED["advantage"][5, 1] == pytest.approx(0.985)
    assert FIXED["returns"][5, 1] == pytest.approx(2.485)
    # env 0, t=2 (done): δ = 0 − 0.3 = −0.3 = A; return = 0 (no bootstrap across the done)
    assert FIXED["advantage"][2, 0] == pytest.approx(-0.3)
    assert FIXED["returns"][2, 0] == pytest.approx(0.0)
    # env 0, t=1: δ = 1 + 0.99·0.3 − 1.5 = −0.203; A = −0.203 + 0.99·0.95·(−0.3) = −0.48515
    assert FIXED["advantage"][1, 0] == pytest.approx(-0.48515)
    # env 0, t=5 (done, last step): A = 1 − 0.9 = 0.1; return 1
    assert FIXED["advantage"][5, 0] == pytest.approx(0.1)
    assert FIXED["returns"][5, 0] == pytest.approx(1.0)


# --- per-step scores ----------------------------------------------------------------------


@pytest.mark.parametrize("score", SCORES)
def test_per_step_score_matches_numpy(score):
    out = per_step_fn(score, M)(to_summary(FIXED))
    assert out.shape == (6, 3)
    close(out, np_per_step(score, FIXED, M))


def test_max_mc_is_level_max_return_minus_value():
    out = np.asarray(per_step_fn("max_mc", M)(to_summary(FIXED)))
    ret = FIXED["returns"]
    for t in range(6):
        for n in range(3):
            lvl = LEVEL[t, n]
            best = max(ret[s, m] for s in range(6) for m in range(3) if LEVEL[s, m] == lvl)
            assert out[t, n] == pytest.approx(best - VALUE[t, n], rel=1e-5, abs=1e-5)


def test_max_mc_is_a_stateful_score_and_plain_scores_are_wrapped():
    assert isinstance(MAX_MC, Score) and make_max_mc(None) is MAX_MC and as_score(MAX_MC) is MAX_MC
    assert np.isneginf(np.asarray(MAX_MC.init(M))).all() and MAX_MC.init(M).shape == (M,)
    # A plain function becomes a Score without state whose update is the function itself.
    wrapped = as_score(l1_value_loss)
    assert wrapped.init(M) == ()
    s = to_summary(FIXED)
    per_step, state = wrapped.update(wrapped.init(M), s, M)
    assert state == ()
    close(per_step, np.abs(FIXED["advantage"]))
    # With no best return yet, MaxMC is scored from this rollout's best return-to-go per level.
    close(max_mc_score(s, jnp.full(M, -jnp.inf), M), np_per_step("max_mc", FIXED, M))


def test_l1_and_positive_value_loss_relation():
    s = to_summary(FIXED)
    l1 = np.asarray(per_step_fn("l1_value_loss", M)(s))
    pvl = np.asarray(per_step_fn("positive_value_loss", M)(s))
    adv = FIXED["advantage"]
    assert (adv < 0).any() and (adv > 0).any()  # the fixed rollout exercises both signs
    close(pvl, np.where(adv > 0, l1, 0.0))


# --- per-level aggregation: whole trajectories, through trajectory_scores ------------------


def carry_tuples(carry: TrajectoryScore):
    return [(float(t), int(s), int(lvl)) for t, s, lvl in zip(carry.total, carry.steps, carry.level)]


@pytest.mark.parametrize("score", SCORES)
def test_trajectory_scores_match_numpy(score):
    out, carry = level_scores_fn(score, M)(to_summary(FIXED))
    per_step = np_per_step(score, FIXED, M)
    exp_score, exp_count, exp_carry = np_trajectory_scores(per_step, LEVEL, DONE, M)
    # Ended trajectories: level 0: env 0's first episode (t=0..2) and env 2's t=1, t=3 (done)
    # and t=4; level 1: env 0's second episode (t=3..5) and env 2's t=0 and t=2; env 2's t=5
    # (level 1) and env 1's whole rollout (level 2, no done) go on past the rollout's end.
    np.testing.assert_array_equal(exp_count, [4, 3, 0])
    np.testing.assert_array_equal(np.asarray(out.count), exp_count)
    close(out.score, exp_score)
    # by hand for level 0: mean of the trajectory means [mean(t0..2, env 0), t1, t3, t4 (env 2)]
    close(out.score[0], np.mean([per_step[:3, 0].mean(), per_step[1, 2], per_step[3, 2], per_step[4, 2]]))
    got = carry_tuples(carry)
    assert [(s, lvl) for _, s, lvl in got] == [(0, -1), (6, 2), (1, 1)]
    close([t for t, _, _ in got], [0.0, per_step[:, 1].sum(), per_step[5, 2]])
    close([t for t, _, _ in got], [t for t, _, _ in exp_carry])


def test_a_level_touched_at_a_rollouts_end_is_scored_when_its_trajectory_ends_later():
    """A trajectory crossing a rollout's end is scored once it ends, over both rollouts' steps."""
    # A trajectory that runs past a rollout's end is scored once, when it ends, with the mean over all its
    # steps in both rollouts; a level change mid-rollout (dr_step-like) ends one.
    agg = aggregate_fn(3)

    def rollout(level, done):
        level = jnp.asarray(level, jnp.int32)
        return RolloutSummary(level, *(jnp.zeros(level.shape),) * 2, jnp.asarray(done, bool),
                              *(jnp.zeros(level.shape),) * 2)

    # Rollout 1 (T = 4, two envs). Env 0: level 0 for an episode that ends at t=2, then its
    # next episode's first step in level 1 at the rollout's last step. Env 1: levels change
    # every so often without any episode ending: [2, 1, 1, 2].
    per_step = jnp.array([[1.0, 5.0], [2.0, 20.0], [3.0, 40.0], [10.0, 8.0]])
    out, carry = agg(per_step, rollout([[0, 2], [0, 1], [0, 1], [1, 2]], [[0, 0], [0, 0], [1, 0], [0, 0]]),
                     TrajectoryScore.empty(2))
    # level 0: mean(1, 2, 3) = 2; level 1 (env 1, t=1..2, ended by the change to 2): mean(20, 40) = 30;
    # level 2: env 1's t=0 (ended by the change to 1): 5; env 1's t=3 and env 0's t=3 go on.
    np.testing.assert_array_equal(np.asarray(out.count), [1, 1, 1])
    close(out.score, [2.0, 30.0, 5.0])
    assert carry_tuples(carry) == [(10.0, 1, 1), (8.0, 1, 2)]
    # Rollout 2: env 0 stays in level 1 and ends its episode at t=1; env 1 stays in level 2 for
    # one step then moves to level 0 (its level-2 trajectory ends: t=3 of rollout 1 and t=0).
    per_step = jnp.array([[4.0, 2.0], [7.0, 100.0], [100.0, 100.0], [100.0, 100.0]])
    out, carry = agg(per_step, rollout([[1, 2], [1, 0], [0, 0], [0, 0]], [[0, 0], [1, 0], [0, 0], [0, 0]]), carry)
    # level 1: env 0's whole trajectory (10, 4, 7) -> 7, not 5.5 (this rollout's steps alone)
    # nor 10 (its one step in rollout 1); level 2: mean(8, 2) = 5; level 0: env 1's t=1..3 go on,
    # and env 0's t=2..3 too.
    np.testing.assert_array_equal(np.asarray(out.count), [0, 1, 1])
    close(out.score[1:], [7.0, 5.0])
    assert carry_tuples(carry) == [(200.0, 2, 0), (300.0, 3, 0)]
    # The numpy reference agrees on both rollouts.
    _, count, ref_carry = np_trajectory_scores(np.asarray(per_step), np.array([[1, 2], [1, 0], [0, 0], [0, 0]]),
                                               np.array([[0, 0], [1, 0], [0, 0], [0, 0]], bool), 3,
                                               [(10.0, 1, 1), (8.0, 1, 2)])
    np.testing.assert_array_equal(count, [0, 1, 1])
    assert ref_carry == [(200.0, 2, 0), (300.0, 3, 0)]


@pytest.mark.parametrize("score", SCORES)
def test_trap_partial_episode_is_scored_over_its_whole_length_when_it_ends(score):
    """An unfinished episode gives no score until it ends, then the mean over all its steps."""
    # Env 1 never finishes an episode in the fixed rollout; level 2 is only ever stepped there. It has no
    # score after that rollout, and when the episode ends in the next one its score is the mean over all
    # of its steps, both rollouts'.
    first, carry = level_scores_fn(score, M)(to_summary(FIXED))
    assert int(first.count[2]) == 0
    per_step_1 = np_per_step(score, FIXED, M)
    # Next rollout: env 1 stays in level 2 and ends at t=1; the other envs just go on.
    level = np.array([[1, 2, 1], [1, 2, 1], [1, 2, 1]], np.int32)
    done = np.array([[0, 0, 0], [0, 1, 0], [0, 0, 0]], bool)
    second = rollout_dict(level, done, np.ones((3, 3)), np.full((3, 3), 0.5), np.zeros(3))
    out, _ = level_scores_fn(score, M)(to_summary(second), carry)
    per_step_2 = np_per_step(score, second, M)
    assert int(out.count[2]) == 1
    expected = (per_step_1[:, 1].sum() + per_step_2[:2, 1].sum()) / 8
    close(out.score[2], expected)
    assert abs(expected - per_step_2[:2, 1].mean()) > 1e-3  # the first rollout's steps count


def test_trap_partial_episode_single_env_no_done():
    # One env, 4 steps, no done, level 0 of 2. Rewards 1, values 0, last value 2:
    # returns-to-go: R3 = 1 + 0.99·2 = 2.98, R2 = 1 + 0.99·2.98 = 3.9502,
    #   R1 = 1 + 0.99·3.9502 = 4.910698, R0 = 1 + 0.99·4.910698 = 5.86159102
    # max_mc (V = 0): max R − V_t = 5.86159102 at every step: the trajectory so far has
    # 4 steps of 5.86159102, but no level is scored until it ends.
    r = rollout_dict(np.zeros((4, 1), np.int32), np.zeros((4, 1), bool), np.ones((4, 1)), np.zeros((4, 1)), np.array([2.0]))
    close(r["returns"][:, 0], [5.86159102, 4.910698, 3.9502, 2.98])
    out, carry = level_scores_fn("max_mc", 2)(to_summary(r))
    np.testing.assert_array_equal(np.asarray(out.count), [0, 0])
    close(carry.total, [4 * 5.86159102])
    np.testing.assert_array_equal(np.asarray(carry.steps), [4])
    np.testing.assert_array_equal(np.asarray(carry.level), [0])
    # l1: |A| > 0 on every step, carried the same way
    out, carry = level_scores_fn("l1_value_loss", 2)(to_summary(r))
    assert int(out.count[0]) == 0 and float(carry.total[0]) > 0 and int(carry.steps[0]) == 4


# One env whose level changes mid-episode (dr_step-like), no done. The per-step inputs are set
# so that any leak between levels would change the number: level-0 steps carry advantage 2 and
# small returns, level-1 steps advantage −5 and large returns.
SWITCH_LEVEL = np.array([[0], [1], [0], [1], [1], [0]], np.int32)
SWITCH = dict(
    level=SWITCH_LEVEL,
    value=np.array([[0.5], [7.0], [1.0], [9.0], [8.0], [1.5]]),
    reward=np.zeros((6, 1)),
    done=np.zeros((6, 1), bool),
    advantage=np.where(SWITCH_LEVEL == 0, 2.0, -5.0),
    returns=np.array([[3.0], [100.0], [2.0], [90.0], [80.0], [1.0]]),
)


def test_trap_level_score_uses_only_its_own_steps():
    # Trajectories ended by a level change: level 0: [t0], [t2]; level 1: [t1], [t3, t4];
    # level 0's t5 goes on past the rollout's end.
    s = to_summary(SWITCH)
    out, carry = level_scores_fn("l1_value_loss", 3)(s)
    np.testing.assert_array_equal(np.asarray(out.count), [2, 2, 0])
    close(out.score, [2.0, 5.0, 0.0])  # |2| on level 0's steps, |−5| on level 1's
    assert carry_tuples(carry) == [(2.0, 1, 0)]
    out, _ = level_scores_fn("positive_value_loss", 3)(s)
    close(out.score, [2.0, 0.0, 0.0])  # max(−5, 0) = 0: level 0's positive steps must not leak in
    out, _ = level_scores_fn("max_mc", 3)(s)
    # level 0: best return among its steps (t=0,2,5) is 3 -> trajectories 3 − 0.5 = 2.5 and
    #   3 − 1 = 2 -> mean 2.25 (t5 not ended)
    # level 1: best among t=1,3,4 is 100 -> trajectories 100 − 7 = 93 and mean(91, 92) = 91.5
    #   -> mean 92.25
    close(out.score, [2.25, 92.25, 0.0])


def test_eq5_positive_value_loss_single_full_episode():
    # One episode of T=6 steps in level 1 (of 2), ending exactly at the rollout's end.
    T = 6
    reward = np.array([1.0, 0.0, 2.0, -1.0, 0.5, 3.0])
    value = np.array([2.0, 2.5, 5.0, 1.0, 3.0, 5.0])
    done = np.zeros(T, bool)
    done[-1] = True
    r = rollout_dict(np.ones((T, 1), np.int32), done[:, None], reward[:, None], value[:, None], np.array([7.0]))
    # TD errors directly: δ_t = r_t + γ V_{t+1} − V_t, and δ_{T−1} = r_{T−1} − V_{T−1} (terminal;
    # last_value = 7 must not be used)
    next_value = np.append(value[1:], 0.0)
    delta = reward + GAMMA * next_value - value
    gae = np.array([sum((GAMMA * LAM) ** (k - t) * delta[k] for k in range(t, T)) for t in range(T)])
    close(r["advantage"][:, 0], gae, rtol=1e-12, atol=1e-12)
    assert (gae < 0).any() and (gae > 0).any()  # the max(·, 0) matters
    expected = np.maximum(gae, 0.0).sum() / T  # eq. 5: (1/T) Σ_t max(Σ_k (γλ)^{k−t} δ_k, 0)
    out, carry = level_scores_fn("positive_value_loss", 2)(to_summary(r))
    np.testing.assert_array_equal(np.asarray(out.count), [0, 1])  # one trajectory ended
    close(out.score, [0.0, expected])
    assert carry_tuples(carry) == [(0.0, 0, -1)]  # nothing goes on


# --- MaxMC: the best finished episode return per level, kept across rollouts ---------------


def maxmc_env(num_levels: int):
    return bare_env("max_mc", num_levels)


def test_max_mc_uses_best_episode_return_across_rollouts():
    from powerkit.worldmodels.env import EnsembleEnvState

    env = maxmc_env(2)
    on_rollout = jax.jit(env.on_rollout)
    state = EnsembleEnvState(None, env.sampler.init(jax.random.PRNGKey(0), 2), env.score.init(2),
                             jnp.zeros(2, jnp.int32), TrajectoryScore.empty(1))

    def summary(value, done, episode_return, level):
        value = np.asarray(value, np.float32)[:, None]
        done = np.asarray(done, bool)[:, None]
        r = rollout_dict(np.asarray(level, np.int32)[:, None], done, -np.ones_like(value), value, np.array([0.0]))
        return to_summary(r)._replace(episode_return=jnp.asarray(np.asarray(episode_return, np.float32)[:, None]))

    # Rollout 1: a 3-step episode in level 0, rewards −1 (return −3), V = [−2.5, −1.8, −0.9]:
    # MaxMC = mean(−3 − V) = −3 + 1.7333 = −1.26667 (Robust PLR's score; the old per-rollout
    # return-to-go rule gave +0.733 here). Level 1 unvisited.
    state, _ = on_rollout(state, summary([-2.5, -1.8, -0.9], [0, 0, 1], [0, 0, -3.0], [0, 0, 0]))
    close(state.score[0], -3.0)  # MaxMC's state: the best finished return per level
    assert np.isneginf(float(state.score[1]))
    close(state.sampler.scores[0], -3.0 + (2.5 + 1.8 + 0.9) / 3)
    # Rollout 2: a worse episode (return −5) in level 0 keeps the best at −3: mean(−3 − (−1)) = −2.
    # Level 1 (t=3 only) finishes no episode and its trajectory goes on: not scored yet. Its
    # step's MaxMC is from its best return-to-go this rollout, −1 + 0.99·0 (bootstrapped from
    # the last value 0) = −1, minus V = −1 -> 0, carried.
    state, _ = on_rollout(state, summary([-1, -1, -1, -1], [0, 0, 1, 0], [0, 0, -5.0, 0], [0, 0, 0, 1]))
    close(state.score, [-3.0, -np.inf])
    close(state.sampler.scores, [-2.0, 0.0])
    np.testing.assert_array_equal(np.asarray(state.sampler.seen), [True, False])
    assert carry_tuples(state.trajectory) == [(0.0, 1, 1)]
    # Rollout 3: level 1's episode ends at its first step with return −2 (the best for level 1):
    # that step's MaxMC is −2 − V = −2 + 1.5 = −0.5; the trajectory's score mean(0, −0.5) = −0.25.
    state, _ = on_rollout(state, summary([-1.5], [1], [-2.0], [1]))
    close(state.score, [-3.0, -2.0])
    close(state.sampler.scores, [-2.0, -0.25])
    np.testing.assert_array_equal(np.asarray(state.sampler.seen), [True, True])


# --- the advantages and returns scores see: cut where an env changes level -----------------


def np_level_cut(reward, value, done, level, last_value, gamma=GAMMA, lam=LAM):
    """GAE and returns-to-go whose recursion also stops where the next step is in another
    level (bootstrapping from V there), as the per-level scores need."""
    T, N = reward.shape
    adv, ret = np.zeros((T, N)), np.zeros((T, N))
    for n in range(N):
        next_adv, next_value, next_ret = 0.0, last_value[n], last_value[n]
        for t in reversed(range(T)):
            not_done = 1.0 - float(done[t, n])
            same = t == T - 1 or level[t + 1, n] == level[t, n]
            delta = reward[t, n] + gamma * next_value * not_done - value[t, n]
            next_adv = delta + gamma * lam * not_done * (next_adv if same else 0.0)
            next_ret = reward[t, n] + gamma * not_done * (next_ret if same else next_value)
            adv[t, n], ret[t, n] = next_adv, next_ret
            next_value = value[t, n]
    return adv, ret


def test_scoring_advantages_are_cut_at_level_changes():
    from powerkit.agents.ppo.train import gae_advantages, returns_to_go, same_level_next

    # By hand: levels [0, 1], rewards [0, 10], V = 0, no done, last value 0. PPO's advantage
    # at t=0 is γλ·10 = 9.405, all of it earned in level 1; cut at the level change it is 0.
    level, reward = jnp.array([[0], [1]]), jnp.array([[0.0], [10.0]])
    zeros, no_done = jnp.zeros((2, 1)), jnp.zeros((2, 1), bool)
    ppo_adv, _ = gae_advantages(reward, zeros, no_done, jnp.zeros(1), GAMMA, LAM)
    close(ppo_adv[:, 0], [0.99 * 0.95 * 10, 10.0])
    cont = same_level_next(level)
    cut_adv, _ = gae_advantages(reward, zeros, no_done, jnp.zeros(1), GAMMA, LAM, cont)
    close(cut_adv[:, 0], [0.0, 10.0])
    close(returns_to_go(reward, zeros, no_done, jnp.zeros(1), GAMMA, cont)[:, 0], [0.0, 10.0])

    # The fixed rollout (env 2 changes level every step) against the numpy reference...
    args = [jnp.asarray(a, jnp.float32) for a in (REWARD, VALUE)] + [jnp.asarray(DONE), jnp.asarray(LAST_VALUE, jnp.float32)]
    cont = same_level_next(jnp.asarray(LEVEL))
    exp_adv, exp_ret = np_level_cut(REWARD, VALUE, DONE, LEVEL, LAST_VALUE)
    close(gae_advantages(*args, GAMMA, LAM, cont)[0], exp_adv)
    close(returns_to_go(*args, GAMMA, cont), exp_ret)
    # ...and where levels change only at episode ends (envs 0 and 1), the cut changes nothing.
    close(gae_advantages(*args, GAMMA, LAM, cont)[0][:, :2], FIXED["advantage"][:, :2])
    close(returns_to_go(*args, GAMMA, cont)[:, :2], FIXED["returns"][:, :2])
    assert not np.allclose(exp_adv[:, 2], FIXED["advantage"][:, 2])  # env 2's did change
