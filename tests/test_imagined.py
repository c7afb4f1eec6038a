"""The evaluate stage's imagined section: whole episodes in each member, beside real returns."""

import jax
import jax.numpy as jnp
import numpy as np

from powerkit.agents.policy import TrainedAgent, ZeroActionPolicy
from powerkit.envs.spaces import ActionSpec
from powerkit.evaluate.imagined import imagined_references, imagined_returns
from powerkit.worldmodels.env import WorldModelEnv, WorldModelEnvParams
from powerkit.worldmodels.mlp import MLPMember, MLPParams, Normalizer, init_layers

STEPS = 10


def _two_members(rewards: tuple[float, float], action: ActionSpec) -> WorldModelEnv:
    """Two MLP members whose prediction is their last bias alone: the state stays where it
    is and member m pays ``rewards[m]`` every step, whatever the action."""
    member = MLPMember((2,), action, (8,), "relu")
    layers = jax.vmap(lambda k: init_layers(member, k))(jax.random.split(jax.random.PRNGKey(0), 2))
    layers[-1] = {"w": jnp.zeros_like(layers[-1]["w"]),
                  "b": jnp.array([[0.0, 0.0, rewards[0]], [0.0, 0.0, rewards[1]]])}
    params = MLPParams(layers, Normalizer(jnp.zeros((2, 2)), jnp.ones((2, 2))),
                       Normalizer(jnp.zeros((2, 3)), jnp.ones((2, 3))))
    return WorldModelEnv(member, WorldModelEnvParams(params, jnp.zeros((3, 2))),
                         lambda obs: jnp.zeros((), bool), STEPS, None, None)


def test_each_member_plays_its_own_whole_episodes():
    action = ActionSpec(discrete=False, size=1, low=(-1.0,), high=(1.0,))
    env = _two_members((1.0, -0.5), action)
    returns = imagined_returns(env, ZeroActionPolicy(action), None, jax.random.PRNGKey(0), 4, True)
    np.testing.assert_allclose(returns, [STEPS * 1.0, STEPS * -0.5], rtol=1e-5)


def test_the_section_sets_real_returns_beside_each_members_and_says_if_it_orders_them_as_real():
    action = ActionSpec(discrete=False, size=1, low=(-1.0,), high=(1.0,))
    env = _two_members((1.0, -0.5), action)
    agent = TrainedAgent(ZeroActionPolicy(action), None)
    real = {"seed_return_means": [3.0], "random_return_mean": -4.0, "zero_action_return_mean": 2.0}
    out = imagined_references(env, agent, jax.random.PRNGKey(1), 4, True, real)
    assert out["members"] == 2 and out["episodes"] == 4
    np.testing.assert_allclose(out["agent"], [[10.0, -5.0]], rtol=1e-5)
    np.testing.assert_allclose(out["zero_action"], [10.0, -5.0], rtol=1e-5)
    np.testing.assert_allclose(out["random"], [10.0, -5.0], rtol=1e-5)
    # The reward ignores the action, so neither member ranks zero action above random as the
    # real env does.
    assert out["orders_zero_action_and_random_as_real"] == [False, False]
    assert out["real"] == {"agent": [3.0], "random": -4.0, "zero_action": 2.0}


def test_discrete_actions_have_no_zero_action_reference():
    action = ActionSpec(discrete=True, size=2)
    env = _two_members((1.0, 2.0), action)

    class Left:
        def initial_carry(self, n):
            return jnp.zeros((n, 0))

        def act(self, params, carry, obs, key, deterministic):
            return jnp.zeros(obs.shape[0], jnp.int32), carry

    out = imagined_references(env, TrainedAgent(Left(), None), jax.random.PRNGKey(2), 3, True,
                              {"seed_return_means": [1.0], "random_return_mean": 0.5})
    assert "zero_action" not in out and "orders_zero_action_and_random_as_real" not in out
    np.testing.assert_allclose(out["random"], [10.0, 20.0], rtol=1e-5)
