"""World-model predictions are projected back into the observation space: finite bounds
clip, known (cos, sin) pairs go back on the unit circle, unbounded dimensions pass."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from powerkit.envs.gymnax_env import make_env
from powerkit.envs.params import GymnaxEnvParams
from powerkit.envs.projection import ObservationProjection
from powerkit.envs.spaces import ActionSpec


@pytest.fixture(scope="module")
def envs():
    return {e: make_env(GymnaxEnvParams(env_id=e)) for e in ("MountainCar-v0", "Acrobot-v1", "CartPole-v1",
                                                               "Pendulum-v1")}


def projection(envs, env_id) -> ObservationProjection:
    return ObservationProjection.for_env(env_id, envs[env_id].observation_space())


def test_mountain_car_bounds_clip_position_and_velocity(envs):
    """MountainCar's bounded position and velocity are clipped to the space; in-bounds values untouched."""
    # Both MountainCar dimensions are bounded ([-1.2, 0.6] and ±0.07): out-of-bounds predictions are
    # clipped to the bound, in-bounds ones untouched.
    proj = projection(envs, "MountainCar-v0")
    obs = jnp.array([[-2.0, 0.1], [0.7, -0.5], [0.1, 0.01], [-1.2, 0.07]])
    np.testing.assert_allclose(proj(obs), [[-1.2, 0.07], [0.6, -0.07], [0.1, 0.01], [-1.2, 0.07]], rtol=1e-6)
    assert proj.circle_pairs == ()


def test_acrobot_pairs_land_on_the_unit_circle_and_velocities_are_clipped(envs):
    """Acrobot's (cos, sin) pairs are renormalised keeping the angle, its velocities clipped."""
    # Acrobot's two (cos, sin) pairs are renormalised (the angle kept), its velocities clipped to ±4π and
    # ±9π.
    proj = projection(envs, "Acrobot-v1")
    angles = jnp.array([[0.3, -2.0], [2.5, 1.0], [-1.0, 3.0]])
    # Off the circle, every component still within [-1, 1] (so clipping does not touch the pairs).
    scale = jnp.array([[0.7, 0.5], [1.05, 0.2], [0.9, 1.005]])
    obs = jnp.concatenate([
        (scale[:, :1] * jnp.stack([jnp.cos(angles[:, 0]), jnp.sin(angles[:, 0])], 1)),
        (scale[:, 1:] * jnp.stack([jnp.cos(angles[:, 1]), jnp.sin(angles[:, 1])], 1)),
        jnp.array([[20.0, -40.0], [-1.0, 2.0], [-13.0, 29.0]]),
    ], 1)
    out = np.asarray(jax.jit(proj)(obs))
    for c, s, a in [(0, 1, 0), (2, 3, 1)]:
        np.testing.assert_allclose(out[:, c] ** 2 + out[:, s] ** 2, 1.0, rtol=1e-6)
        np.testing.assert_allclose(np.arctan2(out[:, s], out[:, c]), angles[:, a], rtol=1e-5)
    np.testing.assert_allclose(out[:, 4:], [[4 * np.pi, -9 * np.pi], [-1.0, 2.0], [-4 * np.pi, 9 * np.pi]], rtol=1e-6)
    # A pair clipped first still points the same way: (2, 2) -> (1, 1) -> (0.7071, 0.7071).
    np.testing.assert_allclose(proj(jnp.array([2.0, 2.0, 1.0, 0.0, 0.0, 0.0]))[:2], [2 ** -0.5] * 2, rtol=1e-6)
    # (0, 0) has no direction: left as it is (no NaN).
    np.testing.assert_array_equal(proj(jnp.zeros(6)), np.zeros(6))


def test_a_pair_with_a_component_past_one_keeps_its_angle(envs):
    """A (cos, sin) pair with a component past 1 is renormalised without turning its angle."""
    # The nearest point on the unit circle to a predicted (cos, sin) is the prediction renormalised: its
    # angle must not change because one component exceeded 1.
    proj = projection(envs, "Acrobot-v1")
    angle, norm = -2.0, 1.3  # (cos, sin) = (-0.541, -1.182): sin is past -1
    obs = jnp.array([norm * np.cos(angle), norm * np.sin(angle), 1.0, 0.0, 0.0, 0.0])
    out = np.asarray(proj(obs))
    np.testing.assert_allclose(np.arctan2(out[1], out[0]), angle, rtol=1e-5)  # got -2.0667


def test_unbounded_dims_pass_unchanged(envs):
    """Unbounded dims (gymnax's float32 max) pass unchanged; CartPole's bounded ones are clipped."""
    # CartPole's velocities are unbounded (gymnax writes float32's max): a huge prediction passes
    # unchanged, while its position and angle are clipped to their bounds.
    proj = projection(envs, "CartPole-v1")
    assert np.isinf(proj.low[1]) and np.isinf(proj.high[3]) and np.isfinite(proj.high[0])
    obs = jnp.array([[1.0, 1e6, 0.1, -1e7], [5.0, -3.0, -0.5, 2.0]])
    np.testing.assert_allclose(proj(obs), [[1.0, 1e6, 0.1, -1e7], [4.8, -3.0, -0.41887903, 2.0]], rtol=1e-6)


def test_pendulum_pair_and_speed(envs):
    """Pendulum's pair is renormalised and its speed clipped; pairs are only applied to their env."""
    # Pendulum: one (cos, sin) pair, speed clipped to ±8; the known pairs belong to their env.
    proj = projection(envs, "Pendulum-v1")
    out = np.asarray(proj(jnp.array([0.3, 0.4, 9.0])))
    np.testing.assert_allclose(out, [0.6, 0.8, 8.0], rtol=1e-6)
    # The same space under another env id has no circle pairs: clipped only.
    other = ObservationProjection.for_env("SomethingElse-v0", envs["Pendulum-v1"].observation_space())
    np.testing.assert_allclose(other(jnp.array([0.3, 0.4, 9.0])), [0.3, 0.4, 8.0], rtol=1e-6)


@dataclass(frozen=True)
class DriftMember:
    """A toy world model that moves the observation by ``params["scale"] * obs + params["drift"]``."""

    obs_shape: tuple
    action: ActionSpec

    def apply(self, params, obs, action):
        return obs * params["scale"] + params["drift"], jnp.zeros(()), {}


# Per env: a start state and a drift that walks out of the space within a few dozen steps.
CASES = {
    # position and velocity both below their lower bounds (and never the goal)
    "MountainCar-v0": ([-0.5, 0.0], [1.0, 1.0], [-0.05, -0.01]),
    # (cos, sin) pairs grow off the circle, velocities past their bounds; never terminates
    "Acrobot-v1": ([1.0, 0.0, 0.6, 0.8, 1.0, 1.0], [1.1] * 6, [0.0] * 6),
}


@pytest.mark.parametrize("env_id", list(CASES))
def test_a_rollout_stays_inside_the_space_with_projection_and_leaves_it_without(envs, env_id):
    """A rollout of an out-of-bounds member stays in the space with projection and leaves it without."""
    # A member that predicts out of bounds: with the projection (model_env's default) every observation of
    # a rollout is inside the space; without it they leave it.
    from powerkit.stages import model_env

    real = envs[env_id]
    start, scale, drift = (np.asarray(x, np.float32) for x in CASES[env_id])
    member = DriftMember(real.obs_shape, real.action_spec)
    params = {"scale": jnp.asarray(scale)[None], "drift": jnp.asarray(drift)[None]}  # one member
    ensemble = SimpleNamespace(member=member, params=params, holdout_params=None)
    dataset = SimpleNamespace(start_obs=start[None])
    space = real.observation_space()
    low, high = np.asarray(space.low), np.asarray(space.high)

    def rollout(env):
        def body(state, key):
            _, state, _, terminated, truncated, info = env.step(key, state, 0)
            return state, (info["final_observation"], terminated | truncated)

        _, state = env.reset_to_member(jax.random.PRNGKey(0), 0)
        return jax.jit(lambda s: jax.lax.scan(body, s, jax.random.split(jax.random.PRNGKey(1), 60)))(state)[1]

    projected, done = rollout(model_env(real, ensemble, dataset, holdout=False))
    assert not np.asarray(done).any()  # one episode throughout: the drift compounds
    projected = np.asarray(projected)
    assert (projected >= low - 1e-6).all() and (projected <= high + 1e-6).all()
    raw, _ = rollout(model_env(real, ensemble, dataset, holdout=False, project=False))
    raw = np.asarray(raw)
    assert ((raw < low) | (raw > high)).any(-1)[-1]  # the last observation is outside the space
    if env_id == "Acrobot-v1":
        np.testing.assert_allclose(projected[:, 0] ** 2 + projected[:, 1] ** 2, 1.0, rtol=1e-5)
        assert raw[-1, 0] ** 2 + raw[-1, 1] ** 2 > 2.0
    else:
        np.testing.assert_allclose(projected[-1], low, rtol=1e-6)  # pinned at the lower bounds


def test_project_observations_is_on_by_default_in_the_manifest():
    """world_model.project_observations defaults to true and can be switched off."""
    from powerkit.manifest import load_manifest

    tiny = Path(__file__).parents[1] / "experiments" / "tiny" / "cartpole.yaml"
    assert load_manifest(tiny).manifest.world_model.project_observations is True
    off = load_manifest(tiny, overrides=["world_model.project_observations=false"])
    assert off.manifest.world_model.project_observations is False


def test_observations_of_more_than_one_dimension_are_clipped_per_element():
    """Bounds are flat per element; an image-shaped observation (batched or not) keeps its shape."""
    import jax.numpy as jnp
    from gymnax.environments import spaces

    from powerkit.envs.projection import ObservationProjection

    space = spaces.Box(low=0.0, high=1.0, shape=(2, 3))
    project = ObservationProjection.for_env("Image-v0", space)
    one = project(jnp.full((2, 3), 2.0))
    assert one.shape == (2, 3) and float(one.max()) == 1.0
    batch = project(jnp.linspace(-1, 2, 24).reshape(4, 2, 3))
    assert batch.shape == (4, 2, 3) and float(batch.min()) == 0.0 and float(batch.max()) == 1.0


def test_within_data_clips_unbounded_dims_to_the_widened_data_box(envs):
    """``within_data``: an unbounded dimension gets the data's box widened by the margin; a
    space bound tighter than that box stays; (cos, sin) pairs are never clipped."""
    frames = np.array([[-1.0, -2.0, -0.1, -1.0], [1.0, 2.0, 0.1, 1.0]])  # CartPole: x, x_dot, theta, theta_dot
    proj = projection(envs, "CartPole-v1").within_data(frames, 0.5)
    # x: data box [-1, 1] widened by 1 (inside the space's ±4.8); x_dot: unbounded in the space, [-4, 4];
    # theta: the data box ±0.2 is inside the space's ±0.419 bound.
    np.testing.assert_allclose(proj.low, [-2.0, -4.0, -0.2, -2.0])
    np.testing.assert_allclose(proj.high, [2.0, 4.0, 0.2, 2.0])
    wide = projection(envs, "CartPole-v1").within_data(frames * 10, 0.5)
    np.testing.assert_allclose(np.asarray(wide.high)[[0, 2]], np.asarray(envs["CartPole-v1"].observation_space().high)[[0, 2]],
                               rtol=1e-6)
    acrobot = projection(envs, "Acrobot-v1").within_data(np.zeros((2, 6)), 0.1)
    assert acrobot.low[:4] == (-np.inf,) * 4 and acrobot.high[4:] == (0.0, 0.0)


def test_data_bounds_margin_keeps_a_rollout_in_the_data_box(envs):
    """A member whose velocities run away: with ``data_bounds_margin`` a rollout stays inside the
    data's widened box (CartPole's velocities are unbounded, so the space alone lets them go)."""
    from powerkit.stages import model_env

    real = envs["CartPole-v1"]
    member = DriftMember(real.obs_shape, real.action_spec)
    params = {"scale": jnp.ones((1, 4)), "drift": jnp.asarray([[0.0, 0.5, 0.0, 0.5]])}
    ensemble = SimpleNamespace(member=member, params=params, holdout_params=None)
    # The third frame belongs to no row (a subsample left it out): it must not widen the box.
    frames = np.array([[0.0, -1.0, 0.0, -1.0], [0.0, 1.0, 0.0, 1.0], [0.0, 50.0, 0.0, 50.0]], np.float32)
    dataset = SimpleNamespace(start_obs=np.zeros((1, 4), np.float32), frames=frames,
                              obs_index=np.array([0]), next_index=np.array([1]))

    def last_obs(env):
        _, state = env.reset_to_member(jax.random.PRNGKey(0), 0)
        for key in jax.random.split(jax.random.PRNGKey(1), 20):
            obs, state, *_ = env.step(key, state, 0)
        return np.asarray(obs)

    np.testing.assert_allclose(last_obs(model_env(real, ensemble, dataset, holdout=False, data_bounds_margin=0.5)),
                               [0.0, 2.0, 0.0, 2.0], rtol=1e-6)
    assert last_obs(model_env(real, ensemble, dataset, holdout=False))[1] > 9.0  # 20 × 0.5 without it


def test_start_states_all_resets_to_any_observation_of_the_dataset(envs):
    """``start_states``: episode_starts resets only to the dataset's episode starts; all to any
    observation a row of the dataset starts from."""
    from powerkit.stages import model_env

    real = envs["CartPole-v1"]
    member = DriftMember(real.obs_shape, real.action_spec)
    ensemble = SimpleNamespace(member=member, params={"scale": jnp.ones((1, 4)), "drift": jnp.zeros((1, 4))},
                               holdout_params=None)
    frames = np.arange(40, dtype=np.float32).reshape(10, 4) / 100
    dataset = SimpleNamespace(start_obs=frames[:1], frames=frames, obs_index=np.array([0, 2, 4, 6, 8]),
                              observe=lambda idx: frames[idx])  # Transitions.observe: the rows' observations

    def reset_obs(env):
        keys = jax.random.split(jax.random.PRNGKey(0), 200)
        return {tuple(np.asarray(env.reset_to_member(k, 0)[0]).round(4)) for k in keys}

    assert reset_obs(model_env(real, ensemble, dataset, holdout=False)) == {tuple(frames[0].round(4))}
    every = reset_obs(model_env(real, ensemble, dataset, holdout=False, start_states="all"))
    assert every == {tuple(frames[i].round(4)) for i in (0, 2, 4, 6, 8)}


def test_episode_steps_truncates_the_agents_imagined_episodes_but_not_the_evaluators(envs):
    """``world_model.episode_steps``: the agent's env ends its episodes by a time limit of that
    many steps (truncated, not terminated); the evaluators' env (``whole_episodes``) keeps the
    real env's; the models' cache key ignores it (it changes how the agent steps, not what is trained)."""
    from powerkit.cache import world_models_key
    from powerkit.stages import agent_model_env

    real = envs["CartPole-v1"]
    member = DriftMember(real.obs_shape, real.action_spec)
    ensemble = SimpleNamespace(member=member, params={"scale": jnp.ones((1, 4)), "drift": jnp.zeros((1, 4))},
                               holdout_params=None)
    dataset = SimpleNamespace(start_obs=np.zeros((1, 4), np.float32))
    world_model = SimpleNamespace(project_observations=True, data_bounds_margin=None,
                                  start_states="episode_starts", episode_steps=7, known_reward=False)
    m, ctx = SimpleNamespace(world_model=world_model), SimpleNamespace(env=real)
    art = {"world_models": ensemble, "dataset": SimpleNamespace(train=dataset)}

    def first_done(env):
        _, state = env.reset_to_member(jax.random.PRNGKey(0), 0)
        for t, key in enumerate(jax.random.split(jax.random.PRNGKey(1), real.max_steps), start=1):
            _, state, _, terminated, truncated, _ = env.step(key, state, 0)
            if bool(terminated | truncated):
                return t, bool(terminated), bool(truncated)

    assert first_done(agent_model_env(m, ctx, art, holdout=False)) == (7, False, True)
    assert agent_model_env(m, ctx, art, holdout=False, whole_episodes=True).max_steps == real.max_steps
    world_model.episode_steps = 10 * real.max_steps  # capped at the real env's time limit
    assert agent_model_env(m, ctx, art, holdout=False).max_steps == real.max_steps
    data = {"dataset": {"params": {}}, "world_model": {"plugin": "mlp", "episode_steps": None}}
    assert world_models_key(data, "d") == world_models_key({**data, "world_model": {"plugin": "mlp", "episode_steps": 50}}, "d")
