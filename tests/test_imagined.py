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


def _two_members(rewards: tuple[float, float], action: ActionSpec, start: tuple[float, float] = (0.0, 0.0),
                 forward_velocity_index: int | None = None) -> WorldModelEnv:
    """Two MLP members whose prediction is their last bias alone: the state stays where it
    is (``start``) and member m pays ``rewards[m]`` every step, whatever the action."""
    member = MLPMember((2,), action, (8,), "relu")
    layers = jax.vmap(lambda k: init_layers(member, k))(jax.random.split(jax.random.PRNGKey(0), 2))
    layers[-1] = {"w": jnp.zeros_like(layers[-1]["w"]),
                  "b": jnp.array([[0.0, 0.0, rewards[0]], [0.0, 0.0, rewards[1]]])}
    params = MLPParams(layers, Normalizer(jnp.zeros((2, 2)), jnp.ones((2, 2))),
                       Normalizer(jnp.zeros((2, 3)), jnp.ones((2, 3))))
    return WorldModelEnv(member, WorldModelEnvParams(params, jnp.tile(jnp.asarray(start), (3, 1))),
                         lambda obs: jnp.zeros((), bool), STEPS, None, None,
                         forward_velocity_index=forward_velocity_index)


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
    assert "agent_forward_velocity" not in out  # this env predicts no velocity


def test_where_the_env_predicts_a_velocity_the_agents_is_set_beside_its_real_one():
    action = ActionSpec(discrete=False, size=1, low=(-1.0,), high=(1.0,))
    # Dimension 1 of the (unchanging) state is the forward velocity: 0.7 in every step.
    env = _two_members((1.0, -0.5), action, start=(0.0, 0.7), forward_velocity_index=1)
    real = {"seed_return_means": [3.0, 1.0], "random_return_mean": -4.0, "zero_action_return_mean": 2.0,
            "seed_forward_velocity_means": [-0.3, 0.2]}
    agent = TrainedAgent(ZeroActionPolicy(action), {"w": jnp.zeros((2, 1))}, seeds=2)
    out = imagined_references(env, agent, jax.random.PRNGKey(1), 4, True, real)
    np.testing.assert_allclose(out["agent_forward_velocity"], [[0.7, 0.7], [0.7, 0.7]], rtol=1e-5)
    assert out["real"]["agent_forward_velocity"] == [-0.3, 0.2]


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


def test_the_report_sets_the_agents_imagined_velocity_beside_its_real_one():
    from powerkit.report import _imagined_rows

    imagined = {"episodes": 8, "members": 2, "agent": [[10.0, 20.0], [30.0, 40.0]],
                "agent_forward_velocity": [[1.5, 0.5], [0.5, 1.5]], "random": [-1.0, -2.0],
                "real": {"agent": [5.0, 7.0], "random": -3.0, "agent_forward_velocity": [-0.3, 0.1]}}
    entry = {"name": "run", "env": "halfcheetah", "sampler": "dr", "sweep": None, "run_dir": "runs/x",
             "imagined": imagined}
    rows = {p["policy"]: p for p in _imagined_rows(entry)["policies"]}
    assert rows["agent"]["imagined_per_member"] == [20.0, 30.0] and rows["agent"]["real"] == 6.0
    velocity = rows["agent, forward m/s"]
    assert velocity["imagined_per_member"] == [1.0, 1.0] and abs(velocity["real"] + 0.1) < 1e-12
