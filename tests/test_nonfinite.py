"""An env that returns NaN (Brax physics can blow up) stops the stage that stepped it, with
an error naming the stage and where, instead of a dataset, an agent or a score of garbage."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace
from typing import Any

import jax
import jax.numpy as jnp
import pytest

from powerkit.errors import PowerkitError


@dataclasses.dataclass(frozen=True)
class BlowsUp:
    """CartPole whose 'physics' blows up on about one step in ten: NaN observation and reward
    (a Brax reward is computed from the state, so it goes NaN with it)."""

    env: Any

    def __getattr__(self, name):
        return getattr(self.env, name)

    def step(self, key, state, action):
        obs, state, reward, terminated, truncated, info = self.env.step(key, state, action)
        bad = jax.random.uniform(jax.random.fold_in(key, 7)) < 0.1
        info = {**info, "final_observation": jnp.where(bad, jnp.nan, info["final_observation"])}
        return jnp.where(bad, jnp.nan, obs), state, jnp.where(bad, jnp.nan, reward), terminated, truncated, info


@pytest.fixture(scope="module")
def broken(cartpole_env):
    return BlowsUp(cartpole_env)


def test_curation_refuses_nan_from_the_env_naming_the_step(broken):
    from powerkit.data.curation import collect_episodes
    from tests.conftest import UniformPolicy

    with pytest.raises(PowerkitError, match=r"dataset: CartPole-v1 returned NaN or inf at collection step \d+ "
                                            r"of env \d+.*backend"):
        collect_episodes(broken, UniformPolicy(broken), None, jax.random.PRNGKey(0), quota=256, num_envs=8)


def test_ppo_stops_at_the_chunk_where_the_env_returned_nan(broken):
    from powerkit.agents.ppo.batch_env import GymnaxBatchEnv
    from powerkit.agents.ppo.networks import build_network
    from powerkit.agents.ppo.params import PPOParams
    from powerkit.agents.ppo.train import train_ppo

    cfg = PPOParams(num_envs=4, num_steps=16, num_minibatches=2, update_epochs=1, total_timesteps=128,
                    network="mlp", hidden_size=8, log_chunks=1)
    env = GymnaxBatchEnv(broken, cfg.num_envs)
    with pytest.raises(PowerkitError, match=r"dataset \(behaviour PPO\): the env returned NaN or inf .* on \d+ "
                                            r"steps of the chunk ending at env step 128"):
        train_ppo(cfg, env, jax.random.PRNGKey(0), network=build_network(cfg, env), stage="dataset (behaviour PPO)")


def test_evaluation_refuses_nan_returns(broken):
    from powerkit.agents.policy import RandomPolicy, TrainedAgent
    from powerkit.evaluate.params import RealEnvEvalParams
    from powerkit.evaluate.real_env import evaluate_real_env

    agent = TrainedAgent(RandomPolicy(broken.action_spec), None, [], 1)
    ctx = SimpleNamespace(env=broken, key=jax.random.PRNGKey(0))
    with pytest.raises(PowerkitError, match=r"evaluate: \d+ of 4 real-env episodes of the agent's greedy policy on "
                                            "CartPole-v1 returned NaN"):
        evaluate_real_env(RealEnvEvalParams(episodes=4), ctx, agent)
