"""The real-env evaluation: greedy and sampled returns reported apart, on the same starts."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from powerkit.agents.policy import TrainedAgent
from powerkit.evaluate.params import RealEnvEvalParams
from powerkit.evaluate.real_env import evaluate_real_env


class BalancerOrCoin:
    """Greedy: a pole-balancing controller (CartPole lasts to its 500-step limit); sampled:
    a fair coin. A trained policy's mode and samples can differ this much."""

    def initial_carry(self, n):
        return jnp.zeros((n, 0))

    def act(self, params, carry, obs, key, deterministic):
        if deterministic:
            return (obs[:, 2] + 0.5 * obs[:, 3] > 0).astype(jnp.int32), carry
        return jax.random.randint(key, (obs.shape[0],), 0, 2), carry


class Ctx:
    def __init__(self, env):
        self.env, self.key = env, jax.random.PRNGKey(0)


def test_greedy_and_sampled_returns_are_reported_apart(cartpole_env):
    """``return_*`` is the greedy policy's, ``*_sampled`` the sampled one's, each aggregated
    over seeds; a policy whose mode balances and whose samples do not shows both."""
    agent = TrainedAgent(BalancerOrCoin(), None)
    ev = evaluate_real_env(RealEnvEvalParams(episodes=16), Ctx(cartpole_env), agent)
    assert ev["return_mean"] > 400 and ev["return_mean_sampled"] < 60, ev
    assert ev["aggregate"]["iqm"]["point"] > 400 > 60 > ev["aggregate_sampled"]["iqm"]["point"]
    assert np.asarray(ev["returns_sampled"]).shape == (1, 16)
    # A coin and the random policy are the same kind of play: close returns on the same starts.
    assert abs(ev["return_mean_sampled"] - ev["random_return_mean"]) < 15
    # With deterministic: false the plain fields are the sampled evaluation too.
    sampled = evaluate_real_env(RealEnvEvalParams(episodes=16, deterministic=False), Ctx(cartpole_env), agent)
    assert sampled["return_mean"] == sampled["return_mean_sampled"] == ev["return_mean_sampled"]
