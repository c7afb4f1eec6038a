"""ActionSpec: the one place that knows discrete from continuous actions."""

import gymnax
import jax
import jax.numpy as jnp
import numpy as np

from powerkit.envs.spaces import ActionSpec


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
