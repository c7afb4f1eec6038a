"""Known termination rules applied to observations agree with the env's own rule on states."""

import gymnax
import jax
import numpy as np
import pytest

from powerkit.envs.termination import termination_for


def random_states(env, params, key, n):
    """States from random play (to reach terminal regions too) plus perturbed copies."""
    obs, state = jax.vmap(env.reset, (0, None))(jax.random.split(key, n), params)

    def step(carry, key):
        state = carry
        k_act, k_step = jax.random.split(key)
        actions = jax.random.randint(k_act, (n,), 0, env.num_actions)
        _, state, _, _, _ = jax.vmap(env.step_env, (0, 0, 0, None))(
            jax.random.split(k_step, n), state, actions, params)
        return state, state

    _, states = jax.lax.scan(step, state, jax.random.split(key, 200))
    return jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), states)


@pytest.mark.parametrize("env_id, field, scale", [
    ("CartPole-v1", "x", 3.0), ("Acrobot-v1", "joint_angle1", 3.2), ("MountainCar-v0", "position", 0.7),
])
def test_rule_on_observations_matches_the_env_on_states(env_id, field, scale):
    env, params = gymnax.make(env_id)
    states = random_states(env, params, jax.random.PRNGKey(0), 32)
    # Spread one coordinate widely so both sides of every boundary are sampled.
    spread = jax.random.uniform(jax.random.PRNGKey(1), getattr(states, field).shape, minval=-scale, maxval=scale)
    states = states.replace(**{field: spread}) if hasattr(states, "replace") else states._replace(**{field: spread})
    obs = jax.vmap(lambda s: env.get_obs(s, params))(states)
    expected = np.asarray(jax.vmap(lambda s: env.is_terminated(s, params))(states))
    got = np.asarray(termination_for(env_id)(obs))  # the registered `termination` component
    assert expected.any() and (~expected).any()  # the test sees both outcomes
    np.testing.assert_array_equal(got, expected)


def test_rules_are_registry_components_and_an_unknown_env_has_none():
    from powerkit.envs.termination import cartpole_terminated, never_terminates
    from powerkit.registry import load_registry

    registry = load_registry()
    assert {"CartPole-v1", "Acrobot-v1", "MountainCar-v0", "Pendulum-v1"} <= set(registry.names("termination"))
    assert termination_for("CartPole-v1", registry) is cartpole_terminated
    assert termination_for("Pendulum-v1", registry) is never_terminates
    assert termination_for("NoSuchEnv-v0", registry) is None
