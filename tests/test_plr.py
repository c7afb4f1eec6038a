"""PLR's arithmetic pinned against hand-computed small cases.

Every expected number below is a literal worked out by hand (the arithmetic is in the
comment next to it), not recomputed with the code under test.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from powerkit.samplers.params import PLRParams
from powerkit.samplers.base import LevelScores
from powerkit.samplers.plr import (
    PLRState, make_plr, replay_weights, score_weights, should_replay, staleness_weights,
)

RTOL = 1e-6
ALL4 = jnp.array([True, True, True, True])
SCORES4 = jnp.array([0.5, 2.0, 1.0, 0.1])


def state_of(scores, seen, last_sampled, clock) -> PLRState:
    return PLRState(
        scores=jnp.asarray(scores, jnp.float32), last_sampled=jnp.asarray(last_sampled, jnp.int32),
        seen=jnp.asarray(seen, bool), clock=jnp.asarray(clock, jnp.int32),
    )


def close(actual, expected, rtol=RTOL, atol=1e-7):
    np.testing.assert_allclose(np.asarray(actual), np.asarray(expected, np.float64), rtol=rtol, atol=atol)


# --- P_S: rank ----------------------------------------------------------------------------


def test_rank_weights_temperature_1():
    # scores [0.5, 2.0, 1.0, 0.1] -> ranks [3, 1, 2, 4] -> h = [1/3, 1, 1/2, 1/4]
    # sum h = 4/12 + 12/12 + 6/12 + 3/12 = 25/12 -> P_S = [4, 12, 6, 3] / 25
    w = score_weights(SCORES4, ALL4, "rank", 1.0, 1)
    close(w, [0.16, 0.48, 0.24, 0.12])


def test_rank_weights_temperature_half_squares_h():
    # (1/rank)^(1/0.5) = h^2 = [1/9, 1, 1/4, 1/16] = [16, 144, 36, 9] / 144
    # sum = 205/144 -> P_S = [16, 144, 36, 9] / 205
    w = score_weights(SCORES4, ALL4, "rank", 0.5, 1)
    close(w, [16 / 205, 144 / 205, 36 / 205, 9 / 205])


def test_rank_weights_unseen_get_zero_and_ranks_are_among_seen_only():
    # level 1 (the highest score, 2.0) is unseen: it must not take rank 1.
    # seen scores: 0.5 (lvl 0), 1.0 (lvl 2), 0.1 (lvl 3) -> ranks 2, 1, 3
    # h = [1/2, 0, 1, 1/3], sum = 3/6 + 6/6 + 2/6 = 11/6 -> [3, 0, 6, 2] / 11
    w = score_weights(SCORES4, jnp.array([True, False, True, True]), "rank", 1.0, 1)
    close(w, [3 / 11, 0.0, 6 / 11, 2 / 11])


def test_rank_weights_are_float_not_integer_division():
    # seen levels 0, 1 with scores 3, 7 -> ranks [2, 1] -> h = [1/2, 1] -> [1/3, 2/3].
    # Integer 1 // rank would give h = [0, 1] -> [0, 1].
    w = score_weights(jnp.array([3.0, 7.0, 9.0, 9.0]), jnp.array([True, True, False, False]), "rank", 1.0, 1)
    close(w, [1 / 3, 2 / 3, 0.0, 0.0])
    assert float(w[0]) > 0


def test_rank_weights_ties_keep_index_order():
    # scores [1, 1, 0.5]: stable sort -> ranks [1, 2, 3] -> h = [1, 1/2, 1/3] = [6, 3, 2] / 6 -> /11
    w = score_weights(jnp.array([1.0, 1.0, 0.5]), jnp.array([True, True, True]), "rank", 1.0, 1)
    close(w, [6 / 11, 3 / 11, 2 / 11])


def test_rank_weights_none_seen_is_all_zero():
    w = score_weights(SCORES4, jnp.zeros(4, bool), "rank", 1.0, 1)
    close(w, [0.0, 0.0, 0.0, 0.0])


# --- P_S: topk ----------------------------------------------------------------------------


def test_topk_weights_k2_uniform_over_two_best_seen():
    # best two of [0.5, 2.0, 1.0, 0.1] are levels 1 (2.0) and 2 (1.0) -> 1/2 each
    close(score_weights(SCORES4, ALL4, "topk", 1.0, 2), [0.0, 0.5, 0.5, 0.0])
    # level 1 unseen -> best two seen are levels 2 (1.0) and 0 (0.5)
    close(score_weights(SCORES4, jnp.array([True, False, True, True]), "topk", 1.0, 2), [0.5, 0.0, 0.5, 0.0])
    # only one seen, k=2 -> all weight on it (an unseen level is never in the top k)
    close(score_weights(SCORES4, jnp.array([False, False, False, True]), "topk", 1.0, 2), [0.0, 0.0, 0.0, 1.0])


# --- P_C: staleness -----------------------------------------------------------------------


def test_staleness_weights():
    # clock 10, last_sampled [2, 9, 5, 10] -> staleness [8, 1, 5, 0], sum 14
    last = jnp.array([2, 9, 5, 10], jnp.int32)
    close(staleness_weights(last, ALL4, jnp.int32(10)), [8 / 14, 1 / 14, 5 / 14, 0.0])
    # level 0 unseen -> masked out: [0, 1, 5, 0] / 6
    close(staleness_weights(last, jnp.array([False, True, True, True]), jnp.int32(10)), [0.0, 1 / 6, 5 / 6, 0.0])


# --- the mix ------------------------------------------------------------------------------


def test_replay_weights_mix():
    params = PLRParams(prioritization="rank", temperature=1.0, staleness_coef=0.3)
    state = state_of(SCORES4, ALL4, [2, 9, 5, 10], 10)
    # P_S = [4, 12, 6, 3] / 25 (see above), P_C = [8, 1, 5, 0] / 14
    # 0.7 * P_S + 0.3 * P_C:
    #   lvl 0: 0.7 * 0.16 + 0.3 * 8/14 = 0.112 + 0.17142857 = 0.28342857
    #   lvl 1: 0.7 * 0.48 + 0.3 * 1/14 = 0.336 + 0.02142857 = 0.35742857
    #   lvl 2: 0.7 * 0.24 + 0.3 * 5/14 = 0.168 + 0.10714286 = 0.27514286
    #   lvl 3: 0.7 * 0.12 + 0.3 * 0    = 0.084
    w = replay_weights(state, params)
    close(w, [0.112 + 2.4 / 14, 0.336 + 0.3 / 14, 0.168 + 1.5 / 14, 0.084])
    close(w.sum(), 1.0, rtol=1e-6)


def test_replay_weights_no_staleness_mass_gives_all_weight_to_scores():
    params = PLRParams(prioritization="rank", temperature=1.0, staleness_coef=0.3)
    # one seen level, sampled at the current clock: P_C = 0 -> w = P_S = one-hot, not 0.7 * one-hot
    state = state_of(SCORES4, [False, True, False, False], [0, 3, 0, 0], 3)
    close(replay_weights(state, params), [0.0, 1.0, 0.0, 0.0])
    # all seen but none stale: w = P_S = [4, 12, 6, 3] / 25 exactly
    state = state_of(SCORES4, ALL4, [7, 7, 7, 7], 7)
    close(replay_weights(state, params), [0.16, 0.48, 0.24, 0.12])


# --- fill ratio and the replay decision ---------------------------------------------------


def test_should_replay_needs_minimum_fill():
    params = PLRParams(minimum_fill_ratio=0.5, replay_prob=0.7)
    one_seen = state_of(SCORES4, [False, True, False, False], [0, 1, 0, 0], 1)  # fill 1/4 < 0.5
    assert not bool(should_replay(one_seen, params, jnp.float32(0.0)))
    two_seen = state_of(SCORES4, [False, True, True, False], [0, 1, 2, 0], 2)  # fill 2/4 = 0.5 >= 0.5
    assert bool(should_replay(two_seen, params, jnp.float32(0.69)))  # 0.69 < 0.7
    assert not bool(should_replay(two_seen, params, jnp.float32(0.71)))  # 0.71 >= 0.7


def fill_boundary_replays(num_levels: int, num_seen: int) -> bool:
    """Does PLR replay when exactly ``num_seen / num_levels`` of the members are seen and
    ``minimum_fill_ratio`` is that same fraction (replay_prob 1)? It should: fill >= ratio."""
    params = PLRParams(minimum_fill_ratio=num_seen / num_levels, replay_prob=1.0)
    seen = jnp.arange(num_levels) < num_seen
    state = state_of(jnp.zeros(num_levels), seen, jnp.zeros(num_levels), num_seen)
    return bool(jax.jit(lambda s, c: should_replay(s, params, c))(state, jnp.float32(0.0)))


@pytest.mark.parametrize("num_levels", [3, 5, 10])
def test_should_replay_at_exact_fill_ratio_small_ensembles(num_levels):
    assert all(fill_boundary_replays(num_levels, n) for n in range(1, num_levels + 1))


# Float fill ratios such as 5/25 round below 0.2 in float32; the counts must not miss it.
@pytest.mark.parametrize("num_levels, num_seen", [(25, 5), (29, 3), (31, 17)])
def test_should_replay_at_exact_fill_ratio_boundary(num_levels, num_seen):
    assert fill_boundary_replays(num_levels, num_seen)


def test_should_replay_never_with_nothing_seen_even_at_zero_fill_ratio():
    params = PLRParams(minimum_fill_ratio=0.0, replay_prob=1.0)
    assert not bool(should_replay(state_of(SCORES4, jnp.zeros(4, bool), jnp.zeros(4), 0), params, jnp.float32(0.0)))


# --- sample -------------------------------------------------------------------------------

N_KEYS = 20000
KEYS = jax.random.split(jax.random.PRNGKey(0), N_KEYS)


@functools.lru_cache(maxsize=None)
def batched_sample(params: PLRParams):
    """``sample`` vmapped over keys from one state, jitted once per params."""
    sampler = make_plr(params)
    return jax.jit(jax.vmap(sampler.sample, in_axes=(None, 0)))


# PLRParams is frozen (hashable), so batched_sample compiles once per distinct params.
P_REPLAY = PLRParams(prioritization="rank", temperature=1.0, staleness_coef=0.3, replay_prob=1.0,
                     minimum_fill_ratio=1.0)


def test_sample_before_replay_picks_unseen_levels():
    # 2 of 4 seen, minimum_fill_ratio 1 -> no replay: every draw is an unseen level (1 or 3),
    # even with replay_prob = 1; each unseen level about half the time.
    state = state_of(SCORES4, [True, False, True, False], [1, 0, 2, 0], 2)
    levels, _ = batched_sample(P_REPLAY)(state, KEYS)
    levels = np.asarray(levels)
    assert set(np.unique(levels)) == {1, 3}
    np.testing.assert_allclose(np.bincount(levels, minlength=4)[[1, 3]] / N_KEYS, [0.5, 0.5], atol=0.01)


def test_sample_replay_frequencies_match_replay_weights():
    state = state_of(SCORES4, ALL4, [2, 9, 5, 10], 10)
    levels, _ = batched_sample(P_REPLAY)(state, KEYS)
    freq = np.bincount(np.asarray(levels), minlength=4) / N_KEYS
    # the hand-computed mix of test_replay_weights_mix
    expected = np.array([0.112 + 2.4 / 14, 0.336 + 0.3 / 14, 0.168 + 1.5 / 14, 0.084])
    np.testing.assert_allclose(freq, expected, atol=0.01)
    np.testing.assert_allclose(freq, np.asarray(replay_weights(state, P_REPLAY)), atol=0.01)


def test_replay_when_all_seen_always_replays_once_every_level_is_seen():
    """replay_when_all_seen: once all are seen every draw replays, even at replay_prob 0."""
    # replay_when_all_seen (the finite-set PLR rule): replay_prob 0 still replays every draw once all are
    # seen, so the draws follow the replay weights, not the uniform new-level draw.
    params = PLRParams(replay_prob=0.0, minimum_fill_ratio=1.0, replay_when_all_seen=True)
    state = state_of(SCORES4, ALL4, [2, 9, 5, 10], 10)
    assert bool(should_replay(state, params, jnp.float32(0.99)))
    levels, _ = batched_sample(params)(state, KEYS)
    freq = np.bincount(np.asarray(levels), minlength=4) / N_KEYS
    # ρ = 0.1: 0.9 * [4, 12, 6, 3] / 25 + 0.1 * [8, 1, 5, 0] / 14
    expected = 0.9 * np.array([4, 12, 6, 3]) / 25 + 0.1 * np.array([8, 1, 5, 0]) / 14
    np.testing.assert_allclose(freq, expected, atol=0.01)
    # ...while some member is unseen, replay_prob 0 never replays: only unseen members are drawn.
    half = state_of(SCORES4, [True, False, True, False], [1, 0, 2, 0], 2)
    params_half = PLRParams(replay_prob=0.0, minimum_fill_ratio=0.5, replay_when_all_seen=True)
    assert not bool(should_replay(half, params_half, jnp.float32(0.0)))
    levels, _ = batched_sample(params_half)(half, KEYS)
    assert set(np.unique(np.asarray(levels))) == {1, 3}


def test_by_default_replay_prob_zero_draws_uniformly_once_every_level_is_seen():
    """By default (JaxUED's rule) a draw that does not replay is uniform, even with every member seen."""
    # JaxUED's rule (the default): with every member seen, an episode that does not replay draws a
    # uniformly random member; replay_prob 0 therefore never follows the scores.
    params = PLRParams(replay_prob=0.0, minimum_fill_ratio=1.0)
    assert not params.replay_when_all_seen
    state = state_of(SCORES4, ALL4, [2, 9, 5, 10], 10)
    assert not bool(should_replay(state, params, jnp.float32(0.0)))
    levels, _ = batched_sample(params)(state, KEYS)
    np.testing.assert_allclose(np.bincount(np.asarray(levels), minlength=4) / N_KEYS, 0.25, atol=0.01)


# Top-k with k = 1 and no staleness: a replay always draws the top-scored member (level 1).
@pytest.mark.parametrize("replay_prob", [0.0, 0.3, 0.7, 1.0])
def test_replay_prob_sets_the_share_of_draws_of_the_top_member(replay_prob):
    """replay_prob sets the top member's share of draws: p + (1 - p) / M once all are seen."""
    # Once all are seen, a draw replays (the top member) with probability replay_prob, else is uniform:
    # the top member's share is p + (1 - p) / 4 and the others share the rest.
    params = PLRParams(prioritization="topk", k=1, staleness_coef=0.0, replay_prob=replay_prob)
    state = state_of(SCORES4, ALL4, [2, 9, 5, 10], 10)
    levels, _ = batched_sample(params)(state, KEYS)
    freq = np.bincount(np.asarray(levels), minlength=4) / N_KEYS
    uniform = (1 - replay_prob) / 4
    np.testing.assert_allclose(freq, [uniform, replay_prob + uniform, uniform, uniform], atol=0.012)


def test_plr_defaults_follow_jaxued():
    """The defaults: JaxUED's temperature 1 and replay probability 0.5, replay from a full buffer."""
    params = PLRParams()
    assert (params.temperature, params.replay_prob, params.replay_when_all_seen) == (1.0, 0.5, False)
    assert (params.staleness_coef, params.prioritization, params.minimum_fill_ratio) == (0.1, "rank", 1.0)
    # All seen, default params: half the draws replay, half are uniform. Level 1 (rank 1):
    # 0.5 * (0.9 * 12/25 + 0.1 * 1/14) + 0.5 / 4 = 0.5 * 0.43914286 + 0.125 = 0.34457143
    state = state_of(SCORES4, ALL4, [2, 9, 5, 10], 10)
    levels, _ = batched_sample(params)(state, KEYS)
    freq = np.bincount(np.asarray(levels), minlength=4) / N_KEYS
    replay = 0.9 * np.array([4, 12, 6, 3]) / 25 + 0.1 * np.array([8, 1, 5, 0]) / 14
    np.testing.assert_allclose(freq, 0.5 * replay + 0.125, atol=0.012)


def test_sample_advances_clock_and_stamps_last_sampled():
    # same state and keys as the frequency test: the jitted program is reused
    state = state_of(SCORES4, ALL4, [2, 9, 5, 10], 10)
    levels, new = batched_sample(P_REPLAY)(state, KEYS)
    levels, clocks, last = np.asarray(levels), np.asarray(new.clock), np.asarray(new.last_sampled)
    assert (clocks == 11).all()
    expected = np.tile([2, 9, 5, 10], (N_KEYS, 1))
    expected[np.arange(N_KEYS), levels] = 11  # the sampled level is stamped with the new clock
    np.testing.assert_array_equal(last, expected)
    # scores and seen are untouched by sampling
    np.testing.assert_array_equal(np.asarray(new.scores), np.tile(np.asarray(SCORES4), (N_KEYS, 1)))
    assert np.asarray(new.seen).all()


# --- update -------------------------------------------------------------------------------


def test_update_only_touches_visited_levels():
    sampler = make_plr(PLRParams())
    state = state_of([0.5, 2.0, 1.0, 0.1], [True, False, True, False], [3, 0, 4, 0], 4)
    new = jax.jit(sampler.update)(state, LevelScores(
        score=jnp.array([9.0, 8.0, 0.0, 0.0]), count=jnp.array([5, 2, 0, 0], jnp.int32)
    ))
    close(new.scores, [9.0, 8.0, 1.0, 0.1])  # levels 2, 3: count 0 -> old score kept
    np.testing.assert_array_equal(np.asarray(new.seen), [True, True, True, False])
    np.testing.assert_array_equal(np.asarray(new.last_sampled), [3, 0, 4, 0])
    assert int(new.clock) == 4


# --- a short sequence ---------------------------------------------------------------------


def test_sequence_visits_every_member_before_replaying():
    params = PLRParams(replay_prob=1.0, minimum_fill_ratio=1.0, temperature=1.0, staleness_coef=0.3)
    sampler = make_plr(params)
    steps, runs = 6, 2000

    def run(key):
        k_init, k_steps = jax.random.split(key)
        state = sampler.init(k_init, 3)

        def body(state, k):
            # replay_prob = 1, so any coin in [0, 1) replays once the fill ratio allows it
            replays = should_replay(state, params, jnp.float32(0.0))
            level, state = sampler.sample(state, k)
            # the rollout visited only this level: it gets a score (1 + level) and a step count
            one_hot = jax.nn.one_hot(level, 3)
            state = sampler.update(state, LevelScores(score=one_hot * (1.0 + level), count=one_hot.astype(jnp.int32)))
            return state, (level, replays, state.seen.sum())

        return jax.lax.scan(body, state, jax.random.split(k_steps, steps))

    final, (levels, replays, n_seen) = jax.jit(jax.vmap(run))(jax.random.split(jax.random.PRNGKey(1), runs))
    levels, replays, n_seen = np.asarray(levels), np.asarray(replays), np.asarray(n_seen)
    # no replay until all 3 are seen (fill 0, 1/3, 2/3 < 1), then always
    np.testing.assert_array_equal(replays, np.tile([False, False, False, True, True, True], (runs, 1)))
    # first 3 draws: a permutation of the 3 members (each draw picks a not-yet-seen one)
    np.testing.assert_array_equal(np.sort(levels[:, :3], axis=1), np.tile([0, 1, 2], (runs, 1)))
    np.testing.assert_array_equal(n_seen[:, :3], np.tile([1, 2, 3], (runs, 1)))
    # everything is seen and scored with its own score 1 + level; 6 episodes sampled
    assert np.asarray(final.seen).all()
    close(np.asarray(final.scores), np.tile([1.0, 2.0, 3.0], (runs, 1)))
    np.testing.assert_array_equal(np.asarray(final.clock), steps)
    # draw 4 is a replay at clock 3 with scores [1, 2, 3]: ranks [3, 2, 1] -> P_S = [2, 3, 6] / 11.
    # P_C: the members drawn 1st/2nd/3rd have staleness 2/1/0 -> [2, 1, 0] / 3 in draw order;
    # every order is equally likely, so each member's mean P_C is 1/3.
    # Marginal: 0.7 * [2, 3, 6] / 11 + 0.3 / 3 = [0.22727, 0.29091, 0.48182]
    freq = np.bincount(levels[:, 3], minlength=3) / runs
    np.testing.assert_allclose(freq, [0.7 * 2 / 11 + 0.1, 0.7 * 3 / 11 + 0.1, 0.7 * 6 / 11 + 0.1], atol=0.04)


@pytest.mark.parametrize("seen", [[True, True, True, True], [True, False, True, False]])
def test_weights_are_the_distribution_the_draws_follow(seen):
    """``weights`` (logged as sampler/weights_last) is the mix the next draw is made from,
    replay and new-level draws together, not the replay weights alone."""
    params = PLRParams(replay_prob=0.5, minimum_fill_ratio=0.5)
    state = state_of(SCORES4, seen, [2, 9, 5, 10], 10)
    levels, _ = batched_sample(params)(state, KEYS)
    freq = np.bincount(np.asarray(levels), minlength=4) / N_KEYS
    weights = np.asarray(make_plr(params).weights(state))
    np.testing.assert_allclose(weights.sum(), 1.0, rtol=1e-6)
    np.testing.assert_allclose(freq, weights, atol=0.012)
    assert not np.allclose(weights, np.asarray(replay_weights(state, params)), atol=0.05)
