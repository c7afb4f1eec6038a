"""Curation records whole episodes: every episode runs to its own end (a termination or
the time limit), the one that crosses a checkpoint's share is kept whole, unfinished ones
are dropped."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from powerkit.data.curation import collect_episodes, episodes_to_transitions
from powerkit.envs.spaces import ActionSpec
from powerkit.errors import PowerkitError
from tests.test_transitions import (
    assert_each_observation_stored_once,
    assert_whole_episodes,
)


class CounterState(NamedTuple):
    t: jax.Array  # steps into the episode
    short: jax.Array  # this episode terminates at t = 3 (else it runs into the time limit)
    uid: jax.Array  # an id drawn at reset, the same for every step of the episode


class CounterEnv:
    """A tiny ``Env``: obs = [t, short, uid]; a short episode terminates on its 4th step, a
    long one is truncated by the time limit ``max_steps`` (gymnax-style auto-reset)."""

    env_id = "Counter-v0"
    obs_shape = (3,)
    action_spec = ActionSpec(discrete=True, size=2)

    def __init__(self, max_steps: int = 10, short_prob: float = 0.5):
        self.max_steps, self.short_prob = max_steps, short_prob

    def _obs(self, s: CounterState):
        return jnp.stack([s.t.astype(jnp.float32), s.short.astype(jnp.float32), s.uid])

    def reset(self, key):
        k_short, k_uid = jax.random.split(key)
        s = CounterState(jnp.zeros((), jnp.int32), jax.random.uniform(k_short) < self.short_prob,
                         jax.random.uniform(k_uid))
        return self._obs(s), s

    def step(self, key, state, action):
        moved = state._replace(t=state.t + 1)
        terminated = moved.short & (moved.t >= 4)
        truncated = ~terminated & (moved.t >= self.max_steps)
        reset_obs, reset_state = self.reset(key)
        done = terminated | truncated
        new = jax.tree.map(lambda r, m: jnp.where(done, r, m), reset_state, moved)
        return (jnp.where(done, reset_obs, self._obs(moved)), new, jnp.ones(()), terminated, truncated,
                {"final_observation": self._obs(moved)})


class ZeroPolicy:
    def initial_carry(self, n):
        return jnp.zeros((n, 0))

    def act(self, params, carry, obs, key, deterministic=False):
        return jnp.zeros(obs.shape[0], jnp.int32), carry


def episodes_of(rows):
    """Split ``collect_episodes``' rows into episodes by their ``episode`` column."""
    ids = rows["episode"]
    assert (np.diff(ids) >= 0).all()
    return [{k: v[ids == e] for k, v in rows.items()} for e in np.unique(ids)]


def test_collect_episodes_keeps_whole_episodes_records_timeouts_and_drops_unfinished():
    """collect_episodes keeps whole episodes across rounds, records timeouts, drops unfinished ones."""
    # Episodes longer than a round (10 steps vs rounds of 7) are stitched across rounds; a time-limit end
    # is a timeout, not a termination; the episode crossing the quota is kept whole and those still
    # running are dropped.
    env = CounterEnv(max_steps=10)
    quota = 26  # 4 envs: rounds of ceil(26 / 4) = 7 steps
    rows = collect_episodes(env, ZeroPolicy(), None, jax.random.PRNGKey(0), quota, num_envs=4)
    episodes = episodes_of(rows)
    lengths = np.array([len(e["obs"]) for e in episodes])
    assert lengths.sum() >= quota and lengths[:-1].sum() < quota  # stops at the episode crossing it
    assert set(lengths) <= {4, 10} and 10 in lengths and 4 in lengths
    for e in episodes:
        t, short, uid = e["obs"].T
        np.testing.assert_array_equal(t, np.arange(len(t)))  # from its reset, no step missing
        assert len(set(uid)) == 1  # one episode's rows, nothing of another's
        np.testing.assert_array_equal(e["next_obs"][:, 0], t + 1)
        np.testing.assert_array_equal(e["next_obs"][:-1], e["obs"][1:])
        assert e["is_start"][0] and not e["is_start"][1:].any()
        assert not e["links"][-1] and e["links"][:-1].all()
        ended = e["terminated"] | e["truncated"]
        assert ended[-1] and not ended[:-1].any()
        if short[0]:  # terminated by the rule at its 4th step
            assert len(t) == 4 and e["terminated"][-1] and not e["truncated"][-1]
        else:  # the time limit: recorded as a timeout
            assert len(t) == 10 and e["truncated"][-1] and not e["terminated"][-1]
    # Episodes come in the order they finished.
    uids = [e["obs"][0, 2] for e in episodes]
    assert len(set(uids)) == len(uids)
    # In the stored dataset: whole episodes, timeouts where the limit cut them.
    data = episodes_to_transitions([rows], env.action_spec, jax.random.PRNGKey(1), env_id=env.env_id, source="t")
    assert_whole_episodes(data)
    assert_each_observation_stored_once(data)
    assert data.timeout.sum() == (lengths == 10).sum() and data.terminated.sum() == (lengths == 4).sum()


def test_collect_episodes_drops_every_unfinished_episode():
    """Only finished episodes are returned when every episode runs into the time limit."""
    # All episodes run into the time limit (20 steps); 3 envs, quota 25: only finished episodes are
    # returned (no cut windows), so two episodes of 20 rows, all timeouts.
    env = CounterEnv(max_steps=20, short_prob=0.0)
    rows = collect_episodes(env, ZeroPolicy(), None, jax.random.PRNGKey(2), 25, num_envs=3)
    episodes = episodes_of(rows)
    assert [len(e["obs"]) for e in episodes] == [20, 20]
    assert all(e["truncated"][-1] and not e["terminated"].any() for e in episodes)
    assert rows["truncated"].sum() == 2 and len(rows["obs"]) == 40


def test_first_returns_are_each_envs_first_episode_and_leave_the_rows_alone():
    """The behaviour return comes from the collection: one first episode per env, from reset,
    the long ones waited for, and the rows kept are the ones collected without it."""
    from powerkit.data.curation import start_collection

    # 8 envs, quota 8: rounds of 1 step, so the quota is met by short (4-step) episodes well
    # before the long (10-step) ones end; those must still count, once each.
    env, key = CounterEnv(max_steps=10), jax.random.PRNGKey(3)
    rows, first = collect_episodes(env, ZeroPolicy(), None, key, 8, num_envs=8, first_returns=True)
    short = np.asarray(start_collection(env, ZeroPolicy(), key, 8)[0][:, 1]).astype(bool)
    assert short.any() and not short.all()
    np.testing.assert_array_equal(first, np.where(short, 4.0, 10.0))  # a reward of 1 per step
    alone = collect_episodes(env, ZeroPolicy(), None, key, 8, num_envs=8)
    assert alone.keys() == rows.keys()
    for k in rows:
        np.testing.assert_array_equal(alone[k], rows[k])
    assert (np.diff(np.flatnonzero(rows["is_start"])) == 4).all()  # only short episodes met the quota


def test_collect_episodes_without_any_end_is_a_clear_error():
    """Episodes that never end within the rounds allowed give an error that says so."""
    # An env whose episodes never end within the rounds allowed: an error that says so.
    env = CounterEnv(max_steps=10_000, short_prob=0.0)
    with pytest.raises(PowerkitError, match="time limit"):
        collect_episodes(env, ZeroPolicy(), None, jax.random.PRNGKey(0), 20, num_envs=4, max_rounds=3)


def test_episode_ids_are_unique_across_parts():
    """Episode ids stay unique across the parts of several checkpoints."""
    # Two checkpoints' parts in one dataset: episode ids go on from one part to the next.
    env = CounterEnv(max_steps=6)
    parts = [collect_episodes(env, ZeroPolicy(), None, jax.random.PRNGKey(k), 12, num_envs=2) for k in (0, 1)]
    data = episodes_to_transitions(parts, env.action_spec, jax.random.PRNGKey(3))
    assert_whole_episodes(data)
    n_episodes = sum(int(p["episode"][-1]) + 1 for p in parts)
    assert len(np.unique(data.episode_id)) == n_episodes
    assert len(data) == sum(len(p["obs"]) for p in parts)


def test_curate_dataset_records_whole_episodes_of_every_checkpoint(cartpole_env):
    """curate_dataset on CartPole: whole episodes, transitions <= rows <= + 500/checkpoint, a return each."""
    # The real curation on CartPole (2 checkpoints, 3000 transitions): whole episodes only, at least the
    # requested transitions and at most one extra episode (≤ 500 rows) per checkpoint, and one behaviour
    # return per checkpoint.
    from powerkit.agents.ppo.params import CurationPPOParams
    from powerkit.data.curation import curate_dataset
    from powerkit.data.params import CuratedDatasetParams
    from tests.conftest import StubContext

    params = CuratedDatasetParams(transitions=3000, checkpoints=2, ppo=CurationPPOParams(total_timesteps=20_000))
    ctx = StubContext(cartpole_env, jax.random.PRNGKey(0))
    data = curate_dataset(params, ctx)
    assert_whole_episodes(data)
    assert_each_observation_stored_once(data)
    assert 3000 <= len(data) <= 3000 + 2 * 500
    assert len(data.behavior_returns) == 2 and all(np.isfinite(data.behavior_returns))
    assert data.env_id == "CartPole-v1" and "whole episodes of 2 PPO checkpoints" in data.source
    # CartPole episodes end by the rule or at 500 steps; a time limit is a timeout.
    lengths = np.bincount(data.episode_id - data.episode_id.min())
    ends_by_limit = data.timeout.sum()
    assert ends_by_limit == (lengths == 500).sum()
    assert (lengths <= 500).all()
    # The behaviour PPO ran (its one chunk reported as progress), then each checkpoint's
    # collection with its behaviour return and the transitions it gave.
    assert [stage for stage, *_ in ctx.logged] == ["dataset: behaviour PPO"] + ["dataset: collecting episodes"] * 2
    collected = [metrics for stage, _, metrics in ctx.logged[1:]]
    assert [m["behavior_return"] for m in collected] == data.behavior_returns
    assert sum(m["behavior_transitions"] for m in collected) == len(data)


def test_collection_rounds_fit_whole_full_length_episodes():
    from powerkit.data.curation import collection_plan

    # Short quotas: 64 envs, the quota's share each (episodes that end early finish anyway).
    assert collection_plan(1_500, 500) == (64, 24)
    # HalfCheetah-like: 1000-step episodes that never end early. 64 envs for 1,563 steps
    # would finish 64 episodes, then 128 after a second round, dropping 64 unfinished ones;
    # 100 envs for 1,000 steps finish exactly the quota's 100 episodes in one round.
    assert collection_plan(100_000, 1_000) == (100, 1_000)
    assert collection_plan(111_112, 1_000) == (112, 1_000)  # 112 episodes, the last crosses the quota
    assert collection_plan(250_000, 1_000) == (84, 3_000)  # three whole episodes per env
    envs, steps = collection_plan(200_000, 200)
    assert envs * steps >= 200_000 and steps % 200 == 0
    # And in a collection: episodes that always run to the limit fill the quota exactly,
    # in one round (a second round would call the program twice).
    from powerkit.data.curation import collect_episodes, collect_more

    env, calls = CounterEnv(max_steps=10, short_prob=0.0), []
    envs, steps = collection_plan(100, env.max_steps, num_envs=4)
    assert (envs, steps) == (5, 20)
    program = jax.jit(lambda p, c, k: collect_more(env, ZeroPolicy(), p, c, k, steps))

    def counted(p, c, k):
        calls.append(1)
        return program(p, c, k)

    rows = collect_episodes(env, ZeroPolicy(), None, jax.random.PRNGKey(0), 100, num_envs=4, collect_fn=counted)
    assert len(rows["obs"]) == 100 and rows["truncated"].sum() == 10 and len(calls) == 1
