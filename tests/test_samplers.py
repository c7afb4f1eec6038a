"""Every registered sampler satisfies the pure-JAX contract (and the env threads its state
through the draws of a step); DR is uniform per episode."""

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from powerkit.registry import load_registry
from powerkit.samplers.base import LevelScores, Sampler, ignore_scores, keep_level

REGISTRY = load_registry()
SAMPLERS = REGISTRY.names("sampler")


def build(name) -> Sampler:
    return REGISTRY.get("sampler", name).build()


@pytest.mark.parametrize("name", SAMPLERS)
def test_sampler_contract_is_pure_jittable_and_vmappable(name):
    sampler = build(name)
    num_levels = 5

    def episode(key):
        k_init, k_sample, k_step = jax.random.split(key, 3)
        state = sampler.init(k_init, num_levels)
        level, state = sampler.sample(state, k_sample)
        level = sampler.step_level(state, k_step, level)
        state = sampler.update(state, LevelScores(jnp.linspace(0, 1, num_levels), jnp.ones(num_levels, jnp.int32)))
        return level, state, sampler.weights(state)

    level, state, weights = jax.jit(episode)(jax.random.PRNGKey(0))
    assert 0 <= int(level) < num_levels
    assert weights.shape == (num_levels,)
    np.testing.assert_allclose(weights.sum(), 1.0, rtol=1e-5)
    assert all(isinstance(leaf, jax.Array) for leaf in jax.tree.leaves(state))
    # Works under vmap over seeds.
    levels, _, _ = jax.vmap(episode)(jax.random.split(jax.random.PRNGKey(1), 8))
    assert levels.shape == (8,)


def shapes(tree):
    return jax.tree.map(lambda x: (x.shape, x.dtype), tree)


@pytest.mark.parametrize("name", SAMPLERS)
def test_sample_and_update_keep_the_state_structure_and_an_update_without_scores_changes_nothing(name):
    """sample/update keep the state's structure, and an update with no ended trajectory changes nothing."""
    # The env threads the state through lax.cond/scan, so sample and update must return a state of the
    # same structure, shapes and dtypes; an update where no trajectory ended (count 0 everywhere: the
    # scores are meaningless) must leave the state as it was.
    sampler = build(name)
    m = 5
    state = sampler.init(jax.random.PRNGKey(0), m)
    level, sampled = jax.jit(sampler.sample)(state, jax.random.PRNGKey(1))
    assert jnp.issubdtype(level.dtype, jnp.integer) and level.shape == ()
    assert shapes(sampled) == shapes(state)
    scored = jax.jit(sampler.update)(sampled, LevelScores(jnp.arange(m, dtype=jnp.float32) + 1,
                                                          jnp.ones(m, jnp.int32)))
    assert shapes(scored) == shapes(state)
    for s in (state, sampled, scored):
        weights = np.asarray(sampler.weights(s))
        assert (weights >= 0).all() and np.isclose(weights.sum(), 1.0, rtol=1e-5)
    # Garbage scores behind count 0 are ignored.
    unchanged = jax.jit(sampler.update)(scored, LevelScores(jnp.full(m, 1e6), jnp.zeros(m, jnp.int32)))
    for a, b in zip(jax.tree.leaves(unchanged), jax.tree.leaves(scored)):
        np.testing.assert_array_equal(a, b)


# --- several envs starting an episode in the same step: the state is threaded env to env ---


class CountState(NamedTuple):
    count: jax.Array  # () int32: draws so far
    probs: jax.Array  # [M]


def counting_sampler() -> Sampler:
    """``sample`` returns its counter (mod M) as the level and increments it."""

    def init(key, num_levels):
        return CountState(jnp.zeros((), jnp.int32), jnp.full(num_levels, 1.0 / num_levels))

    def sample(state, key):
        return state.count % state.probs.shape[0], state._replace(count=state.count + 1)

    return Sampler(init=init, sample=sample, step_level=keep_level, update=ignore_scores,
                   weights=lambda state: state.probs)


@dataclass(frozen=True)
class ShiftMember:
    """A toy world model: the observation moves by the action (so a 1 ends the episode)."""

    obs_shape: tuple = (1,)
    action: object = None

    def apply(self, params, obs, action):
        return obs + action, jnp.zeros(()), {}


def toy_batch_env(sampler: Sampler, num_envs: int, num_levels: int):
    """An EnsembleBatchEnv of ``num_levels`` toy members: an env whose action is 1 ends its
    episode (termination: obs >= 1), one whose action is 0 goes on."""
    from powerkit.worldmodels.env import EnsembleBatchEnv, WorldModelEnv, WorldModelEnvParams

    params = WorldModelEnvParams({"w": jnp.zeros((num_levels, 1))}, jnp.zeros((1, 1)))
    env = WorldModelEnv(ShiftMember(), params, lambda obs: obs[..., 0] >= 1, 1000, None, None)
    return EnsembleBatchEnv(env, sampler, num_envs, routing="gather")


def test_sample_threads_the_state_from_env_to_env_at_reset_and_within_a_step():
    n, m = 6, 4
    env = toy_batch_env(counting_sampler(), n, m)
    _, state = jax.jit(env.reset)(jax.random.PRNGKey(0), env.params)
    # At reset `sample` is called for every env, env 0 first, each call with the state the
    # previous one returned: levels 0..N-1 mod M, and the counter has seen all N draws.
    np.testing.assert_array_equal(state.env.member, np.arange(n) % m)
    assert int(state.sampler.count) == n
    # A step in which envs 0, 2 and 3 end their episodes: they draw 6, 7, 8 (mod 4) in env
    # order; the others keep their levels and do not touch the state.
    ends = jnp.array([1.0, 0, 1, 1, 0, 0])
    out = jax.jit(env.step)(jax.random.PRNGKey(1), state, ends, env.params)
    state = out.state
    np.testing.assert_array_equal(out.done, ends > 0)
    np.testing.assert_array_equal(out.level, np.arange(n) % m)  # the levels the step ran in
    np.testing.assert_array_equal(state.env.member, [6 % m, 1, 7 % m, 8 % m, 0, 1])
    assert int(state.sampler.count) == n + 3
    # The next step's draws continue from there.
    state = jax.jit(env.step)(jax.random.PRNGKey(2), state, jnp.array([0.0, 1, 0, 0, 0, 1]), env.params).state
    np.testing.assert_array_equal(state.env.member, [2, 9 % m, 3, 0, 0, 10 % m])


@pytest.mark.parametrize("name", SAMPLERS)
def test_env_draws_of_a_step_equal_calling_sample_env_after_env(name):
    """Contract: the env's draws are `sample` called env after env, the state threaded, each
    env with its own key; envs not starting an episode keep their level and leave the state."""
    sampler = build(name)
    n, m = 5, 3
    env = toy_batch_env(sampler, n, m)
    state = sampler.init(jax.random.PRNGKey(0), m)
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    needs = jnp.array([True, False, True, True, False])
    current = jnp.array([2, 1, 0, 2, 1], jnp.int32)
    levels, new_state = jax.jit(env._sample_for)(state, keys, needs, current)
    expected, s = [], state
    for key, need, level in zip(keys, needs, current):
        if need:
            level, s = jax.jit(sampler.sample)(s, key)
        expected.append(int(level))
    np.testing.assert_array_equal(levels, expected)
    for a, b in zip(jax.tree.leaves(new_state), jax.tree.leaves(s)):
        np.testing.assert_array_equal(a, b)


@dataclass(frozen=True)
class IndexMember:
    """A toy world model that predicts its own index: next observation and reward are the
    member's ``idx`` param, whatever the input (so a step tells which member predicted it)."""

    obs_shape: tuple = (1,)
    action: object = None

    def apply(self, params, obs, action):
        return jnp.zeros_like(obs) + params["idx"], params["idx"][0], {}


@pytest.mark.parametrize("name, changed", [("dr_step", 0.75), ("dr_prob", 0.375)])
def test_the_level_recorded_for_a_step_is_the_member_that_predicted_it(name, changed):
    """Under dr_step/dr_prob, BatchStep.level is the member that predicted that step."""
    # Under per-step samplers the level a step reports (what scores and visit fractions are attributed to)
    # is the member that produced that step, not the env's previous level.
    from powerkit.worldmodels.env import EnsembleBatchEnv, WorldModelEnv, WorldModelEnvParams

    n, m, steps = 16, 4, 200
    params = WorldModelEnvParams({"idx": jnp.arange(m, dtype=jnp.float32)[:, None]}, jnp.full((1, 1), -1.0))
    # Episodes of 7 steps (time limit, no termination): resets happen inside the run too.
    env = EnsembleBatchEnv(WorldModelEnv(IndexMember(), params, lambda obs: obs[..., 0] > 1e9, 7, None, None),
                           build(name), n, routing="gather")
    _, state = env.reset(jax.random.PRNGKey(0), env.params)

    def body(state, key):
        before = state.env.member
        out = env.step(key, state, jnp.zeros(n), env.params)
        return out.state, (before, out.level, out.reward, out.final_obs[:, 0], out.done)

    _, (before, level, reward, final, done) = jax.jit(
        lambda s: jax.lax.scan(body, s, jax.random.split(jax.random.PRNGKey(1), steps)))(state)
    level, before = np.asarray(level), np.asarray(before)
    np.testing.assert_array_equal(np.asarray(reward), level)  # the reward came from member `level`
    np.testing.assert_array_equal(np.asarray(final), level)  # ...and so did the observation
    assert np.asarray(done).sum() == n * (steps // 7)
    # The level moved within episodes as often as the rule says (a new member 3/4 of the
    # time for dr_step; half of that for dr_prob, p = 0.5): the check above was not vacuous.
    assert abs((level != before).mean() - changed) < 0.03


def test_dr_is_uniform_over_members():
    sampler = build("dr")
    state = sampler.init(jax.random.PRNGKey(0), 4)
    levels = jax.vmap(lambda k: sampler.sample(state, k)[0])(jax.random.split(jax.random.PRNGKey(1), 8000))
    counts = np.bincount(np.asarray(levels), minlength=4)
    np.testing.assert_allclose(counts / counts.sum(), 0.25, atol=0.02)
    # DR chooses per episode: stepping never changes the level.
    assert int(sampler.step_level(state, jax.random.PRNGKey(2), jnp.asarray(3))) == 3


CARTPOLE = __import__("pathlib").Path(__file__).parents[1] / "experiments" / "cartpole.yaml"


@pytest.mark.parametrize("name", SAMPLERS)
def test_each_sampler_validates_in_the_cartpole_manifest(name):
    from powerkit.manifest import load_manifest

    resolved = load_manifest(CARTPOLE, overrides=[f"sampler.plugin={name}"])
    assert resolved.components["sampler"].name == name


@pytest.mark.parametrize("name, foreign", [("dr", "p=0.3"), ("dr_prob", "replay_prob=0.5"),
                                           ("plr", "p=0.3"), ("wm", "stratified=true")])
def test_a_param_of_another_sampler_is_an_error_naming_its_path(name, foreign):
    from powerkit.manifest import ManifestError, load_manifest

    key = foreign.split("=")[0]
    with pytest.raises(ManifestError, match=rf"^sampler\.params\.{key}: unknown field"):
        load_manifest(CARTPOLE, overrides=[f"sampler.plugin={name}", f"sampler.params.{foreign}"])


def test_plr_score_must_be_a_registered_score():
    from powerkit.manifest import ManifestError, load_manifest

    with pytest.raises(ManifestError, match=r"sampler\.params\.score: unknown score 'l2' \(available: l1_value_loss, max_mc"):
        load_manifest(CARTPOLE, overrides=["sampler.plugin=plr", "sampler.params.score=l2"])
    ok = load_manifest(CARTPOLE, overrides=["sampler.plugin=plr", "sampler.params.score=max_mc"])
    assert ok.params_of("sampler").score == "max_mc"


@pytest.mark.parametrize("name", ["dr_step", "dr_prob"])
def test_per_step_samplers_change_levels_within_episodes(name):
    sampler = build(name)
    state = sampler.init(jax.random.PRNGKey(0), 10)
    keys = jax.random.split(jax.random.PRNGKey(1), 2000)
    levels = jax.vmap(lambda k: sampler.step_level(state, k, jnp.asarray(3)))(keys)
    changed = float((np.asarray(levels) != 3).mean())
    # dr_step: a fresh uniform member (changes 90% of the time with 10 members);
    # dr_prob (p = 0.5): resampled half the time, and then changes 90% of the time.
    expected = 0.9 if name == "dr_step" else 0.45
    assert abs(changed - expected) < 0.04


def test_wm_keeps_one_member_for_the_whole_run():
    sampler = build("wm")
    state = sampler.init(jax.random.PRNGKey(4), 10)
    levels = {int(sampler.sample(state, k)[0]) for k in jax.random.split(jax.random.PRNGKey(5), 50)}
    assert len(levels) == 1
    assert float(sampler.weights(state).max()) == 1.0
    # ...and that member is drawn at random at initialisation, uniformly over the members.
    members = jax.vmap(lambda k: sampler.sample(sampler.init(k, 10), jax.random.PRNGKey(0))[0])(
        jax.random.split(jax.random.PRNGKey(6), 2000))
    freq = np.bincount(np.asarray(members), minlength=10) / 2000
    np.testing.assert_allclose(freq, 0.1, atol=0.025)
