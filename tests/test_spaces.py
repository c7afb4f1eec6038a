"""ActionSpec (discrete or continuous actions) and ObsScale (observations scaled by their bounds)."""

import gymnax
import jax
import jax.numpy as jnp
import numpy as np

from powerkit.agents.ppo.networks import build_network
from powerkit.agents.ppo.params import CurationPPOParams
from powerkit.envs.gymnax_env import make_env
from powerkit.envs.params import GymnaxEnvParams
from powerkit.envs.spaces import ActionSpec, ObsScale


def test_from_gymnax_spaces():
    env, params = gymnax.make("CartPole-v1")
    assert ActionSpec.from_gymnax(env.action_space(params)) == ActionSpec(discrete=True, size=2)
    env, params = gymnax.make("Pendulum-v1")
    spec = ActionSpec.from_gymnax(env.action_space(params))
    assert (spec.discrete, spec.size, spec.low, spec.high) == (False, 1, (-2.0, ), (2.0,))
    assert ActionSpec.from_json(spec.to_json()) == spec


def test_continuous_actions_are_clipped_for_the_env_and_scaled_for_the_model():
    spec = ActionSpec(discrete=False, size=1, low=(-2.0,), high=(2.0,))
    a = jnp.array([[-5.0], [-1.0], [0.0], [3.0]])
    np.testing.assert_allclose(spec.to_env(a)[:, 0], [-2, -1, 0, 2])
    np.testing.assert_allclose(spec.features(a)[:, 0], [-1, -0.5, 0, 1])
    r = spec.random(jax.random.PRNGKey(0), 1000)
    assert r.shape == (1000, 1) and float(r.min()) >= -2 and float(r.max()) <= 2 and float(r.std()) > 1


def test_gaussian_head_log_prob_and_mode():
    spec = ActionSpec(discrete=False, size=1, low=(-2.0,), high=(2.0,))
    pi = spec.distribution(jnp.zeros((3, 1)), jnp.log(jnp.ones(1) * 0.5))
    np.testing.assert_allclose(pi.log_prob(jnp.zeros((3, 1))), np.log(1 / (0.5 * np.sqrt(2 * np.pi))), rtol=1e-6)
    np.testing.assert_allclose(pi.mode(), 0.0)
    d = ActionSpec(discrete=True, size=3)
    np.testing.assert_array_equal(d.features(jnp.array([2])), [[0, 0, 1]])
    assert int(d.mode(jnp.array([0.1, 3.0, -1.0]))) == 1


def test_obs_scale_maps_finite_bounds_to_unit_interval_and_leaves_unbounded_dims():
    env, params = gymnax.make("MountainCar-v0")
    space = env.observation_space(params)
    scale = ObsScale.from_gymnax(space)
    np.testing.assert_allclose(scale(jnp.asarray(space.low)), [-1, -1], atol=1e-6)
    np.testing.assert_allclose(scale(jnp.asarray(space.high)), [1, 1], atol=1e-6)
    env, params = gymnax.make("CartPole-v1")  # velocities are unbounded (float32 max)
    scale = ObsScale.from_gymnax(env.observation_space(params))
    obs = jnp.array([2.4, 3.0, 0.2, -7.0])
    np.testing.assert_allclose(scale(obs), [0.5, 3.0, 0.2 / (12 * 2 * np.pi / 360 * 2), -7.0], rtol=1e-5)


def test_normalize_obs_feeds_the_network_scaled_observations():
    env = make_env(GymnaxEnvParams(env_id="MountainCar-v0"))
    plain = build_network(CurationPPOParams(), env)  # network: "mlp", the feed-forward actor-critic
    scaled = build_network(CurationPPOParams(normalize_obs=True), env)
    assert plain.obs_scale is None and scaled.obs_scale == env.obs_scale
    obs = jnp.array([[[-0.5, 0.01], [0.3, -0.06]]])  # [T=1, B=2, D]
    inputs = (obs, jnp.zeros((1, 2), bool))
    params = plain.init(jax.random.PRNGKey(0), plain.initial_hidden(2), inputs)
    _, pi_scaled, v_scaled = scaled.apply(params, scaled.initial_hidden(2), inputs)
    _, pi_plain, v_plain = plain.apply(params, plain.initial_hidden(2), (env.obs_scale(obs), inputs[1]))
    np.testing.assert_allclose(v_scaled, v_plain, rtol=1e-6)
    np.testing.assert_allclose(pi_scaled.logits, pi_plain.logits, rtol=1e-6)
