"""WorldModelEnv keeps the gymnax interface, and the batched env keeps the sampler's levels."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from powerkit.agents.ppo.batch_env import RolloutSummary
from powerkit.samplers.dr import make_dr
from powerkit.samplers.params import DRParams
from powerkit.worldmodels.env import EnsembleBatchEnv, WorldModelEnv, WorldModelEnvParams


@pytest.fixture(scope="module")
def wm_env(trained_ensemble, random_cartpole_data, cartpole_env):
    params = WorldModelEnvParams(trained_ensemble.params, jnp.asarray(random_cartpole_data.start_obs))
    return WorldModelEnv(trained_ensemble.member, params, cartpole_env.termination_fn, cartpole_env.max_steps,
                         cartpole_env.observation_space(), cartpole_env.action_space())


def test_reset_and_step_follow_gymnax(wm_env, random_cartpole_data):
    obs, state = jax.jit(wm_env.reset)(jax.random.PRNGKey(0), wm_env.default_params)
    assert obs.shape == (4,)
    # Resets come from the dataset's episode starts.
    assert np.isclose(random_cartpole_data.start_obs, np.asarray(obs)).all(-1).any()
    out = jax.jit(wm_env.step)(jax.random.PRNGKey(1), state, 1, wm_env.default_params)
    assert len(out) == 6
    obs2, state2, reward, terminated, truncated, info = out
    assert obs2.shape == (4,) and reward.shape == () and terminated.dtype == bool and truncated.dtype == bool
    assert int(state2.time) == 1 and int(state2.member) == int(state.member)
    assert wm_env.action_space().n == 2 and wm_env.observation_space().shape == (4,)
    # The default params are used when none are passed, as in gymnax.
    np.testing.assert_allclose(wm_env.step(jax.random.PRNGKey(1), state, 1)[0], obs2, atol=1e-6)


def test_step_vmaps_and_pushing_one_way_terminates(wm_env):
    keys = jax.random.split(jax.random.PRNGKey(0), 16)
    obs, state = jax.vmap(wm_env.reset, (0, None))(keys, wm_env.default_params)

    def push_right(carry, key):
        state, seen_done = carry
        _, state, _, terminated, _, info = jax.vmap(wm_env.step, (0, 0, None, None))(
            jax.random.split(key, 16), state, 1, wm_env.default_params)
        return (state, seen_done | terminated), info["final_observation"]

    (_, seen_done), finals = jax.lax.scan(push_right, (state, jnp.zeros(16, bool)), jax.random.split(keys[0], 100))
    # Always pushing right tips the pole within 100 steps in CartPole; the model agrees,
    # and termination came from the known rule on the predicted state.
    assert bool(seen_done.all())


def test_time_limit_truncates_from_the_step_counter(wm_env):
    obs, state = wm_env.reset(jax.random.PRNGKey(0))
    state = state._replace(time=jnp.asarray(wm_env.max_steps - 1, jnp.int32))
    _, new_state, _, terminated, truncated, _ = wm_env.step(jax.random.PRNGKey(1), state, 0)
    assert bool(truncated) and int(new_state.time) == 0  # auto-reset


def test_batched_env_keeps_a_level_per_episode(wm_env):
    env = EnsembleBatchEnv(wm_env, make_dr(DRParams()), num_envs=8)
    assert env.obs_shape == (4,) and env.params is wm_env.default_params
    obs, state = env.reset(jax.random.PRNGKey(0), env.params)
    assert obs.shape == (8, 4)
    # The state: the batched envs, the sampler's state, the sampler's score's state (DR: none).
    assert state.env.obs.shape == (8, 4) and state.score == ()

    def body(state, key):
        k_act, k_step = jax.random.split(key)
        action = jax.random.randint(k_act, (8,), 0, 2)
        out = env.step(k_step, state, action, env.params)
        return out.state, (out.level, out.done)

    _, (levels, dones) = jax.jit(lambda s: jax.lax.scan(body, s, jax.random.split(jax.random.PRNGKey(1), 200)))(state)
    levels, dones = np.asarray(levels), np.asarray(dones)
    assert levels.min() >= 0 and levels.max() < wm_env.num_members
    # DR: a level changes only where the previous step ended an episode.
    changed = levels[1:] != levels[:-1]
    assert not (changed & ~dones[:-1]).any()
    assert changed.any()  # and episodes do end and get new levels


@pytest.mark.parametrize("case", ["mixed", "balanced", "skewed", "single", "overflow"])
def test_routed_step_matches_gathering_each_envs_weights(trained_ensemble, case):
    from powerkit.worldmodels.member import predict_gathered
    from powerkit.worldmodels.routing import group_capacity, predict_routed

    spec, params = trained_ensemble.member, trained_ensemble.params
    n = 24
    key = jax.random.PRNGKey(0)
    obs = jax.random.normal(key, (n, 4)) * 0.1
    action = jax.random.randint(jax.random.PRNGKey(1), (n,), 0, 2)
    member = {
        "mixed": jax.random.randint(jax.random.PRNGKey(2), (n,), 0, 3),
        "balanced": jnp.arange(n) % 3,  # the no-padding rung
        "skewed": jnp.array([0] * 12 + [1] * 6 + [2] * 6),  # a higher rung of the ladder
        "single": jnp.full((n,), 2),
        "overflow": jnp.array([0] * 20 + [1, 2, 1, 2]),  # 20 envs in member 0 > capacity
    }[case]
    capacity = group_capacity(n, 3)
    assert case != "overflow" or capacity < 20
    routed = jax.jit(lambda m: predict_routed(spec, params, m, obs, action, capacity))(member)
    gathered = predict_gathered(spec, params, member, obs, action)
    for r, g in zip(routed, gathered):
        np.testing.assert_allclose(r, g, rtol=1e-5, atol=1e-6)
    # The member offers the same routed path through the protocol (what step_batch calls).
    via_member = jax.jit(lambda m: spec.predict_routed(params, m, obs, action, capacity))(member)
    for r, g in zip(via_member, gathered):
        np.testing.assert_allclose(r, g, rtol=1e-5, atol=1e-6)


def test_group_capacity_bounds_overflow():
    from math import comb

    from powerkit.worldmodels.routing import group_capacity

    for n, m in [(32, 10), (64, 10), (256, 10), (8, 4)]:
        c = group_capacity(n, m)
        tail = sum(comb(n, k) * (1 / m) ** k * (1 - 1 / m) ** (n - k) for k in range(c + 1, n + 1))
        assert m * tail < 1e-3 and c >= -(-n // m)
    assert group_capacity(10, 1) == 10


def test_stratified_dr_step_balances_members_each_step():
    from powerkit.samplers.dr import make_dr_step
    from powerkit.samplers.params import DRStepParams
    from powerkit.worldmodels.env import step_levels

    sampler = make_dr_step(DRStepParams(stratified=True))
    for n, m in [(10, 4), (7, 5), (3, 5)]:  # N not a multiple of M, and N < M
        state = sampler.init(jax.random.PRNGKey(0), m)
        draw = jax.jit(jax.vmap(lambda k: step_levels(sampler, state, k, jnp.zeros(n, jnp.int32))))
        levels = np.asarray(draw(jax.random.split(jax.random.PRNGKey(1), 4000)))  # [steps, N]
        counts = np.stack([np.bincount(row, minlength=m) for row in levels])
        assert counts.min() >= n // m and counts.max() <= -(-n // m)  # balanced every step
        # ...and still uniform per env: each env visits every member 1/M of the time
        # (4000 draws: standard error ~0.007; a fixed remainder gave env 0 [.35 .32 .34 0 0] at N=3).
        per_env = np.stack([np.bincount(levels[:, e], minlength=m) / len(levels) for e in range(n)])
        np.testing.assert_allclose(per_env, 1 / m, atol=0.035)


# --- episodes started per member: counted where `sample` draws, summed per chunk, in results ---


def test_episodes_started_per_member_are_counted_where_levels_are_drawn():
    from tests.test_samplers import counting_sampler, toy_batch_env

    n, m = 6, 4
    env = toy_batch_env(counting_sampler(), n, m)
    _, state = jax.jit(env.reset)(jax.random.PRNGKey(0), env.params)
    np.testing.assert_array_equal(state.episodes_started, [2, 2, 1, 1])  # reset: levels 0 1 2 3 0 1
    step = jax.jit(env.step)
    # Envs 0, 2, 3 end their episodes and draw levels 2, 3, 0; then envs 1, 5 draw 1, 2.
    state = step(jax.random.PRNGKey(1), state, jnp.array([1.0, 0, 1, 1, 0, 0]), env.params).state
    np.testing.assert_array_equal(state.episodes_started, [2 + 1, 2, 1 + 1, 1 + 1])
    out = step(jax.random.PRNGKey(2), state, jnp.array([0.0, 1, 0, 0, 0, 1]), env.params)
    state, done, level = out.state, out.done, out.level
    np.testing.assert_array_equal(state.episodes_started, [3, 2 + 1, 2 + 1, 2])
    # on_rollout reports the rollout's count (the reset's draws in the first one), then
    # counts from zero; the steps' share of visits is a different figure.
    rollout = RolloutSummary(*(jnp.zeros((1, n)),) * 7)._replace(level=level[None], done=done[None])
    state, metrics = jax.jit(env.on_rollout)(state, rollout)
    np.testing.assert_array_equal(metrics["sampler/episodes_started"], [3, 3, 3, 2])
    np.testing.assert_array_equal(state.episodes_started, [0, 0, 0, 0])
    np.testing.assert_allclose(metrics["sampler/visit_fraction"], np.bincount(np.asarray(level), minlength=m) / n)
    np.testing.assert_allclose(metrics["sampler/weights_last"], metrics["sampler/weights"])
    state = step(jax.random.PRNGKey(3), state, jnp.array([0.0, 0, 0, 0, 1, 0]), env.params).state
    np.testing.assert_array_equal(state.episodes_started, [0, 0, 0, 1])  # 11 mod 4


def test_episodes_started_match_the_rollouts_dones_in_the_world_model_env(wm_env):
    """DR keeps a level for the whole episode: an episode's level is the next step's."""
    env = EnsembleBatchEnv(wm_env, make_dr(DRParams()), num_envs=8)
    _, state = env.reset(jax.random.PRNGKey(0), env.params)
    initial = np.bincount(np.asarray(state.env.member), minlength=wm_env.num_members)

    def body(state, key):
        k_act, k_step = jax.random.split(key)
        out = env.step(k_step, state, jax.random.randint(k_act, (8,), 0, 2), env.params)
        return out.state, (out.level, out.done)

    state, (levels, dones) = jax.jit(lambda s: jax.lax.scan(body, s, jax.random.split(jax.random.PRNGKey(1), 200)))(state)
    levels, dones, last = np.asarray(levels), np.asarray(dones), np.asarray(state.env.member)
    expected = initial + np.bincount(levels[1:][dones[:-1]], minlength=wm_env.num_members) \
        + np.bincount(last[dones[-1]], minlength=wm_env.num_members)
    np.testing.assert_array_equal(state.episodes_started, expected)
    assert int(expected.sum()) == 8 + int(dones.sum())


def test_chunk_summary_sums_episode_counts_and_keeps_the_last_weights():
    from powerkit.agents.ppo.train import summarise_chunk, summarise_seeds

    updates = {
        "loss/total": np.array([1.0, 2.0]), "episodes": np.array([3, 4]), "episode_return_sum": np.array([30.0, 50.0]),
        "sampler/visit_fraction": np.array([[0.5, 0.5], [0.9, 0.1]]),
        "sampler/weights": np.array([[0.2, 0.8], [0.6, 0.4]]),
        "sampler/weights_last": np.array([[0.2, 0.8], [0.6, 0.4]]),
        "sampler/episodes_started": np.array([[4, 1], [2, 2]], np.int32),
    }
    s = summarise_chunk(updates)
    assert s["episodes"] == 7 and s["episode_return_mean"] == 80 / 7
    np.testing.assert_allclose(s["sampler/weights"], [0.4, 0.6])  # the interval's mean
    assert s["sampler/weights_last"] == [0.6, 0.4]  # its last update's
    assert s["sampler/episodes_started"] == [6.0, 3.0]  # summed, like `episodes`
    np.testing.assert_allclose(s["sampler/visit_fraction"], [0.7, 0.3])
    two = summarise_seeds({k: np.stack([v, v]) for k, v in updates.items()}, 2)
    assert two["sampler/episodes_started"] == [6.0, 3.0] and two["sampler/weights_last"] == [0.6, 0.4]


def test_results_report_episodes_started_per_member_over_the_run():
    from pathlib import Path

    from powerkit.agents.policy import TrainedAgent
    from powerkit.manifest import load_manifest
    from powerkit.stages import Agent, AgentStage

    tiny = Path(__file__).parents[1] / "experiments" / "tiny" / "cartpole.yaml"
    history = [
        {"env_steps": 100, "episode_return_mean": 10.0, "sampler/visit_fraction": [0.5, 0.5],
         "sampler/weights": [0.5, 0.5], "sampler/weights_last": [0.5, 0.5], "sampler/episodes_started": [5.0, 3.0]},
        {"env_steps": 200, "episode_return_mean": 20.0, "sampler/visit_fraction": [0.9, 0.1],
         "sampler/weights": [0.6, 0.4], "sampler/weights_last": [0.7, 0.3], "sampler/episodes_started": [1.0, 4.0]},
    ]
    stage = AgentStage(load_manifest(tiny))
    agent = stage.results(Agent(TrainedAgent(None, None, history)), {})["agent"]
    assert agent["episodes_started_per_level"] == [6.0, 7.0]  # the chunks' counts, added up
    assert agent["sampler_weights_last"] == [0.7, 0.3]
    assert agent["level_visit_fraction"] == [0.9, 0.1]  # steps, not episodes: the last chunk's
    # An agent that stepped no level-sampled env has neither.
    agent = stage.results(Agent(TrainedAgent(None, None, [{"env_steps": 100}])), {})["agent"]
    assert agent["episodes_started_per_level"] is None and agent["sampler_weights_last"] is None


@pytest.mark.parametrize("name", ["dr_step", "dr_prob"])
def test_each_step_comes_from_the_member_the_step_reports(wm_env, name):
    """With grouped routing and per-step levels, each step is the prediction of the member it reports."""
    # Levels changing within episodes, stepped by the grouped routing: every step's observation and reward
    # are the prediction of the member ``BatchStep.level`` names (the level scores and visit counts are
    # attributed to), not of the env's previous member.
    from powerkit.registry import load_registry
    from powerkit.worldmodels.member import predict_gathered

    n, m = 24, wm_env.num_members
    env = EnsembleBatchEnv(wm_env, load_registry().get("sampler", name).build(), n)
    assert env.capacity is not None  # the grouped path
    member, ensemble = wm_env.member, env.params.ensemble
    obs, state = env.reset(jax.random.PRNGKey(0), env.params)

    def body(carry, key):
        obs, state = carry
        k_act, k_step = jax.random.split(key)
        action = jax.random.randint(k_act, (n,), 0, 2)
        out = env.step(k_step, state, action, env.params)
        own = predict_gathered(member, ensemble, out.level, obs, action)
        other = predict_gathered(member, ensemble, (out.level + 1) % m, obs, action)
        return (out.obs, out.state), (out.final_obs, out.reward, own, other, out.level, state.env.member)

    _, (final, reward, own, other, level, before) = jax.jit(
        lambda c: jax.lax.scan(body, c, jax.random.split(jax.random.PRNGKey(1), 40)))((obs, state))
    np.testing.assert_allclose(final, own[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(reward, own[1], rtol=1e-5, atol=1e-6)
    # Not vacuous: another member's prediction is told apart, and levels did change mid-episode.
    assert (np.abs(np.asarray(other[0]) - np.asarray(final)).max(-1) > 1e-4).mean() > 0.9
    assert (np.asarray(level) != np.asarray(before)).mean() > 0.25


def test_plr_learns_scores_and_leaves_uniform_weights_inside_train_ppo(wm_env):
    """PLR inside train_ppo: all members scored and seen, weights leave uniform, the clock counts episodes."""
    # PLR in a real PPO run in the ensemble: after a few chunks every member has a score (seen), the
    # scores are not zero, the logged last weights are not uniform, and the sampler's clock counts every
    # episode the env started.
    from powerkit.agents.ppo.networks import build_network
    from powerkit.agents.ppo.params import PPOParams
    from powerkit.agents.ppo.train import train_ppo
    from powerkit.samplers.params import PLRParams
    from powerkit.samplers.plr import make_plr

    m = wm_env.num_members
    env = EnsembleBatchEnv(wm_env, make_plr(PLRParams()), num_envs=16)
    cfg = PPOParams(num_envs=16, num_steps=32, num_minibatches=2, update_epochs=2, hidden_size=32,
                    total_timesteps=16 * 32 * 8, log_chunks=4)
    states = []
    trained = train_ppo(cfg, env, jax.random.PRNGKey(0), network=build_network(cfg, env),
                        on_chunk=lambda i, plan, summary, state: states.append(state.env_state.sampler))
    assert len(states) == 4 and len(trained.history) == 4
    first, last = states[0], states[-1]
    assert np.asarray(last.seen).all()
    assert (np.asarray(last.scores) > 0).all()  # l1 value loss of real trajectories
    assert not np.allclose(np.asarray(first.scores), np.asarray(last.scores))  # updated as training goes
    weights = np.asarray(trained.history[-1]["sampler/weights_last"])
    assert weights.shape == (m,) and np.isclose(weights.sum(), 1.0)
    assert weights.max() - weights.min() > 0.05, weights
    np.testing.assert_allclose(weights, np.asarray(env.sampler.weights(last)), rtol=1e-5)
    # Every episode start drew a level: the clock is the run's episodes started.
    started = sum(np.sum(h["sampler/episodes_started"]) for h in trained.history)
    assert int(last.clock) == started > 16


def test_a_known_reward_term_is_added_to_the_members_prediction_on_the_action_taken(
        wm_env, trained_ensemble, random_cartpole_data, cartpole_env):
    """``world_model.known_reward``: the env's reward is the member's prediction plus the
    term of the action, on the single-env step and on both batched paths."""
    term = lambda action: -0.25 - 0.5 * jnp.asarray(action, jnp.float32)  # a stand-in known part
    with_term = WorldModelEnv(trained_ensemble.member, wm_env.default_params, cartpole_env.termination_fn,
                              cartpole_env.max_steps, cartpole_env.observation_space(), cartpole_env.action_space(),
                              reward_term=term)
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    _, states = jax.vmap(wm_env.reset)(keys)
    actions = jnp.arange(8) % 2
    plain = jax.vmap(wm_env.step)(keys, states, actions)
    added = jax.vmap(with_term.step)(keys, states, actions)
    np.testing.assert_allclose(added[2], plain[2] + term(actions), atol=1e-6)
    np.testing.assert_array_equal(added[0], plain[0])  # the term changes the reward alone
    for capacity in (None, 8):
        batched = with_term.step_batch(keys, states, actions, capacity=capacity)
        np.testing.assert_allclose(batched[2], added[2], atol=1e-5)


def test_without_reward_term_subtracts_the_term_from_every_row(random_cartpole_data):
    from powerkit.envs.reward_terms import control_cost, without_reward_term

    data = random_cartpole_data
    residual = without_reward_term(data, lambda a: -2.0 * jnp.asarray(a, jnp.float32))
    np.testing.assert_allclose(residual.reward, data.reward + 2.0 * data.action, atol=1e-6)
    assert residual.frames is data.frames and without_reward_term(None, None) is None
    # Brax's control cost: -w·Σa² over the action's last axis.
    np.testing.assert_allclose(control_cost(jnp.array([[1.0, -2.0], [0.5, 0.0]]), 0.1), [-0.5, -0.025], atol=1e-7)


def test_known_reward_trains_the_members_on_the_reward_less_the_term(monkeypatch, random_cartpole_data):
    """The world-model stage under ``world_model.known_reward``: the rows the component trains
    on (and the rows it is tested on) carry the reward less the env's term of their action,
    and the ensemble records what its reward head models; off, the rows are the dataset's."""
    from types import SimpleNamespace

    from powerkit.manifest import load_manifest
    from powerkit.stages import Dataset, WorldModelsStage

    term = lambda action: -0.5 * jnp.asarray(action, jnp.float32)
    seen = {}

    class Recorder:
        params = SimpleNamespace(test_max_transitions=0)  # no test split: nothing else to run

        def train(self, ctx, data, ensemble):
            seen["reward"] = data.reward
            return SimpleNamespace(training={}, member=SimpleNamespace(obs_shape=(4,)))

    data = random_cartpole_data
    art = {"dataset": Dataset(full=data, train=data, ratio=100)}
    ctx = SimpleNamespace(env=SimpleNamespace(env_id="stand-in", reward_term=term))
    tiny = Path(__file__).parents[1] / "experiments/tiny/cartpole.yaml"
    for known in (False, True):
        stage = WorldModelsStage(load_manifest(tiny))
        stage.m = stage.m.model_copy(update={"world_model": stage.m.world_model.model_copy(
            update={"known_reward": known})})
        monkeypatch.setattr(stage, "component", lambda name: Recorder())
        ensemble = stage.run(ctx, art)
        expected = data.reward + 0.5 * data.action if known else data.reward
        np.testing.assert_allclose(seen["reward"], expected, atol=1e-6)
        assert ("reward_modelled" in ensemble.training) is known
    assert art["dataset"].train is data  # the agent's dataset (its start states) is untouched
