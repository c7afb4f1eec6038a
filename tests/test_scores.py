"""The per-step regret scores and their per-level aggregation, against a numpy reference.

The rollout is fixed by hand; GAE advantages and returns-to-go are computed here with a
plain numpy loop (the same recursion PPO uses: reset at dones, bootstrap from the last
value at the rollout's end), and the aggregation is the env's own ``level_scores``, called
on a bare ``EnsembleBatchEnv`` (no world model needed).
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
from powerkit.worldmodels.env import EnsembleBatchEnv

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


def np_level_scores(per_step, level, num_levels):
    score, count = np.zeros(num_levels), np.zeros(num_levels, int)
    for lvl in range(num_levels):
        mask = level == lvl
        count[lvl] = mask.sum()
        score[lvl] = per_step[mask].mean() if mask.any() else 0.0
    return score, count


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
    """The sampler's score on a first rollout, aggregated by the env's own ``level_scores``
    on a bare EnsembleBatchEnv, jitted once per (score, M)."""
    env = bare_env(score, num_levels)

    def level_scores(rollout):
        per_step, _ = env.score.update(env.score.init(num_levels), rollout, num_levels)
        return env.level_scores(per_step, rollout)

    return jax.jit(level_scores)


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


# --- per-level aggregation through EnsembleBatchEnv.level_scores ------------------------


@pytest.mark.parametrize("score", SCORES)
def test_level_scores_match_numpy(score):
    out = level_scores_fn(score, M)(to_summary(FIXED))
    exp_score, exp_count = np_level_scores(np_per_step(score, FIXED, M), LEVEL, M)
    np.testing.assert_array_equal(np.asarray(out.count), exp_count)
    # level 0: env 0 t=0..2 + env 2 t=1,3,4 ; level 1: env 0 t=3..5 + env 2 t=0,2,5 ; level 2: env 1
    np.testing.assert_array_equal(exp_count, [6, 6, 6])
    close(out.score, exp_score)


@pytest.mark.parametrize("score", SCORES)
def test_trap_partial_episode_still_scores_its_level(score):
    """Env 1 never finishes an episode in this rollout; level 2 is only ever stepped there."""
    out = level_scores_fn(score, M)(to_summary(FIXED))
    assert int(out.count[2]) == 6
    per_step = np_per_step(score, FIXED, M)
    close(out.score[2], per_step[:, 1].mean())
    assert abs(float(out.score[2])) > 1e-3


def test_trap_partial_episode_single_env_no_done():
    # One env, 4 steps, no done, level 0 of 2. Rewards 1, values 0, last value 2:
    # returns-to-go: R3 = 1 + 0.99·2 = 2.98, R2 = 1 + 0.99·2.98 = 3.9502,
    #   R1 = 1 + 0.99·3.9502 = 4.910698, R0 = 1 + 0.99·4.910698 = 5.86159102
    # max_mc (V = 0): max R − V_t = 5.86159102 at every step -> level score 5.86159102
    r = rollout_dict(np.zeros((4, 1), np.int32), np.zeros((4, 1), bool), np.ones((4, 1)), np.zeros((4, 1)), np.array([2.0]))
    close(r["returns"][:, 0], [5.86159102, 4.910698, 3.9502, 2.98])
    out = level_scores_fn("max_mc", 2)(to_summary(r))
    np.testing.assert_array_equal(np.asarray(out.count), [4, 0])
    close(out.score, [5.86159102, 0.0])
    out = level_scores_fn("l1_value_loss", 2)(to_summary(r))
    assert float(out.score[0]) > 0 and int(out.count[0]) == 4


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
    s = to_summary(SWITCH)
    out = level_scores_fn("l1_value_loss", 3)(s)
    np.testing.assert_array_equal(np.asarray(out.count), [3, 3, 0])
    close(out.score, [2.0, 5.0, 0.0])  # |2| on level 0's steps, |−5| on level 1's
    out = level_scores_fn("positive_value_loss", 3)(s)
    close(out.score, [2.0, 0.0, 0.0])  # max(−5, 0) = 0: level 0's positive steps must not leak in
    out = level_scores_fn("max_mc", 3)(s)
    # level 0: best return among its steps (t=0,2,5) is 3 -> mean(3 − [0.5, 1, 1.5]) = 2
    # level 1: best among t=1,3,4 is 100 -> mean(100 − [7, 9, 8]) = 92
    close(out.score, [2.0, 92.0, 0.0])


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
    out = level_scores_fn("positive_value_loss", 2)(to_summary(r))
    np.testing.assert_array_equal(np.asarray(out.count), [0, T])
    close(out.score, [0.0, expected])


# --- MaxMC: the best finished episode return per level, kept across rollouts ---------------


def maxmc_env(num_levels: int):
    return bare_env("max_mc", num_levels)


def test_max_mc_uses_best_episode_return_across_rollouts():
    from powerkit.worldmodels.env import EnsembleEnvState

    env = maxmc_env(2)
    on_rollout = jax.jit(env.on_rollout)
    state = EnsembleEnvState(None, env.sampler.init(jax.random.PRNGKey(0), 2), env.score.init(2), jnp.zeros(2, jnp.int32))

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
    # Level 1 (t=3 only) finishes no episode: it is scored from its best return-to-go this
    # rollout, −1 + 0.99·0 (bootstrapped from the last value 0) = −1, minus V = −1 -> 0.
    state, _ = on_rollout(state, summary([-1, -1, -1, -1], [0, 0, 1, 0], [0, 0, -5.0, 0], [0, 0, 0, 1]))
    close(state.score, [-3.0, -np.inf])
    close(state.sampler.scores, [-2.0, 0.0])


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
