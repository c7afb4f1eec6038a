"""`sampler: plr` / `plr_pvl` — Prioritized Level Replay over a fixed set of levels (the
ensemble members), after Jiang et al. (2021b) and JaxUED's level sampler.

Every member is in the buffer from the start. A member counts as *seen* once it has a
score. At an episode start, once at least ``minimum_fill_ratio`` of the members are seen,
the sampler replays (draws from the replay distribution over seen members) with
probability ``replay_prob``; otherwise it draws a new level: an unseen member while there
are any, else a uniformly random one (JaxUED's loop). ``replay_when_all_seen`` restores the
original finite-set rule: always replay once every member is seen.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from powerkit.samplers.params import PLRParams
from powerkit.samplers.base import LevelScores, Sampler, keep_level


class PLRState(NamedTuple):
    scores: jax.Array  # [M] latest score of each member
    last_sampled: jax.Array  # [M] value of `clock` when each member was last sampled
    seen: jax.Array  # [M] bool: scored at least once
    clock: jax.Array  # episodes sampled so far


def score_weights(scores: jax.Array, seen: jax.Array, prioritization: str, temperature: float, k: int) -> jax.Array:
    """P_S over seen levels: rank -> (1/rank)^(1/T) normalised; topk -> uniform over the top k."""
    masked = jnp.where(seen, scores, -jnp.inf)
    order = jnp.argsort(-masked, stable=True)  # best first; ties keep index order
    rank = jnp.empty_like(order).at[order].set(jnp.arange(1, scores.shape[0] + 1))
    if prioritization == "rank":
        h = (1.0 / rank.astype(jnp.float32)) ** (1.0 / temperature)  # floats: 1/rank, not int division
    else:  # topk
        h = (rank <= k).astype(jnp.float32)
    h = jnp.where(seen, h, 0.0)
    total = h.sum()
    return jnp.where(total > 0, h / jnp.where(total > 0, total, 1.0), 0.0)


def staleness_weights(last_sampled: jax.Array, seen: jax.Array, clock: jax.Array) -> jax.Array:
    """P_C ∝ (clock - last_sampled) over seen levels."""
    stale = jnp.where(seen, (clock - last_sampled).astype(jnp.float32), 0.0)
    total = stale.sum()
    return jnp.where(total > 0, stale / jnp.where(total > 0, total, 1.0), 0.0)


def replay_weights(state: PLRState, params: PLRParams) -> jax.Array:
    p_s = score_weights(state.scores, state.seen, params.prioritization, params.temperature, params.k)
    p_c = staleness_weights(state.last_sampled, state.seen, state.clock)
    rho = params.staleness_coef
    # With no staleness mass yet (e.g. one seen level) all weight goes to the scores.
    rho = jnp.where(p_c.sum() > 0, rho, 0.0)
    return (1.0 - rho) * p_s + rho * p_c


def replay_probability(state: PLRState, params: PLRParams) -> jax.Array:
    """The chance that the next episode replays: 0 until enough members are seen, then
    ``replay_prob`` (1 once every member is seen, with ``replay_when_all_seen``)."""
    m = state.seen.shape[0]
    # Integer counts: a float fill ratio like 5/25 can round below 0.2 and miss the boundary.
    needed = max(1, math.ceil(params.minimum_fill_ratio * m - 1e-9))
    seen = state.seen.sum()
    p = jnp.asarray(params.replay_prob, jnp.float32)
    if params.replay_when_all_seen:
        p = jnp.where(seen == m, 1.0, p)
    return jnp.where(seen >= needed, p, 0.0)


def should_replay(state: PLRState, params: PLRParams, coin: jax.Array) -> jax.Array:
    return coin < replay_probability(state, params)


def new_level_weights(state: PLRState) -> jax.Array:
    """A new level: an unseen member while there are any, else a uniformly random one."""
    m = state.seen.shape[0]
    unseen = ~state.seen
    return jnp.where(unseen.any(), unseen / jnp.maximum(unseen.sum(), 1), jnp.full(m, 1.0 / m))


def make_plr(params: PLRParams, registry=None) -> Sampler:
    """`plr` and `plr_pvl` (which differ by their default score)."""
    if registry is None:
        from powerkit.registry import get_registry

        registry = get_registry()
    score_fn = registry.get("score", params.score).build()

    def init(key, num_levels):
        del key
        return PLRState(
            scores=jnp.zeros(num_levels), last_sampled=jnp.zeros(num_levels, jnp.int32),
            seen=jnp.zeros(num_levels, bool), clock=jnp.zeros((), jnp.int32),
        )

    def sample(state: PLRState, key):
        k_coin, k_new, k_replay = jax.random.split(key, 3)
        m = state.scores.shape[0]
        new_level = jax.random.choice(k_new, m, p=new_level_weights(state))
        weights = replay_weights(state, params)
        replay_level = jax.random.choice(k_replay, m, p=jnp.where(weights.sum() > 0, weights, 1.0 / m))
        level = jnp.where(should_replay(state, params, jax.random.uniform(k_coin)), replay_level, new_level)
        clock = state.clock + 1
        return level, state._replace(clock=clock, last_sampled=state.last_sampled.at[level].set(clock))

    def update(state: PLRState, scores: LevelScores) -> PLRState:
        visited = scores.count > 0
        return state._replace(
            scores=jnp.where(visited, scores.score, state.scores), seen=state.seen | visited
        )

    def weights(state: PLRState):
        # The distribution the next episode's level is drawn from: replay and new-level draws mixed.
        replay = replay_weights(state, params)
        replay = jnp.where(replay.sum() > 0, replay, 1.0 / replay.shape[0])
        p = replay_probability(state, params)
        return p * replay + (1.0 - p) * new_level_weights(state)

    return Sampler(init=init, sample=sample, step_level=keep_level, update=update, weights=weights,
                   score=score_fn)
