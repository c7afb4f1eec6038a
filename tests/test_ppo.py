import jax
import jax.numpy as jnp
import numpy as np

from powerkit.agents.ppo.batch_env import GymnaxBatchEnv
from powerkit.agents.ppo.networks import FeedForwardActorCritic, RecurrentActorCritic, build_network
from powerkit.agents.ppo.params import CurationPPOParams, RecurrentPPOParams
from powerkit.agents.ppo.train import plan_ppo, train_ppo
from powerkit.errors import PowerkitError
import pytest


def test_plan_rounds_up_to_whole_chunks_and_checks_minibatches():
    plan = plan_ppo(RecurrentPPOParams(num_envs=8, num_steps=16, total_timesteps=1000, log_chunks=3))
    assert plan.num_chunks == 3 and plan.num_updates >= 1000 // 128
    assert plan.env_steps == plan.num_updates * 128
    with pytest.raises(PowerkitError, match="multiple of num_minibatches"):
        plan_ppo(RecurrentPPOParams(num_envs=6, num_minibatches=4))


def test_feed_forward_ppo_learns_real_cartpole(cartpole_env):
    cfg = CurationPPOParams(total_timesteps=60_000, lr=2.5e-3).model_copy(update={"log_chunks": 3})
    env = GymnaxBatchEnv(cartpole_env, cfg.num_envs)
    network = build_network(cfg, env)
    assert isinstance(network, FeedForwardActorCritic)  # CurationPPOParams.network: "mlp"
    res = train_ppo(cfg, env, jax.random.PRNGKey(0), network=network)
    returns = [h["episode_return_mean"] for h in res.history]
    # Random play scores ~22; PPO must clearly improve within 60k steps.
    assert returns[-1] > 100, returns


def test_gru_hidden_state_resets_at_episode_starts():
    from powerkit.envs.spaces import ActionSpec

    net = RecurrentActorCritic(action=ActionSpec(discrete=True, size=2), hidden_size=8)
    h0 = net.initial_hidden(1)
    obs = jax.random.normal(jax.random.PRNGKey(0), (6, 1, 4))
    params = net.init(jax.random.PRNGKey(1), h0, (obs, jnp.zeros((6, 1), bool)))
    resets = jnp.zeros((6, 1), bool).at[3].set(True)
    _, pi, _ = net.apply(params, h0, (obs, resets))
    logits = pi.logits
    # After a reset the outputs equal those of a fresh sequence starting at that step.
    fresh = net.apply(params, h0, (obs[3:], jnp.zeros((3, 1), bool)))[1].logits
    np.testing.assert_allclose(logits[3:], fresh, rtol=1e-5, atol=1e-6)
    no_reset = net.apply(params, h0, (obs, jnp.zeros((6, 1), bool)))[1].logits
    assert not np.allclose(no_reset[3:], fresh)


def test_seeds_vmapped_and_looped_train_the_same_independent_agents(cartpole_env):
    cfg = RecurrentPPOParams(num_envs=4, num_steps=16, total_timesteps=4 * 16 * 4, log_chunks=2, hidden_size=16)
    env = GymnaxBatchEnv(cartpole_env, cfg.num_envs)
    key = jax.random.PRNGKey(3)
    network = build_network(cfg, env)
    assert isinstance(network, RecurrentActorCritic)  # RecurrentPPOParams.network: "gru"
    vmapped = train_ppo(cfg, env, key, network=network, seeds=2, vmap_seeds=True)
    looped = train_ppo(cfg, env, key, network=network, seeds=2, vmap_seeds=False)
    for a, b in zip(jax.tree.leaves(vmapped.params), jax.tree.leaves(looped.params)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    # The seeds are different agents, and a seed's params are the single-seed layout.
    leaf = jax.tree.leaves(vmapped.params)[0]
    assert leaf.shape[0] == 2 and not np.allclose(leaf[0], leaf[1])
    assert jax.tree.leaves(vmapped.seed_params(1))[0].shape == leaf.shape[1:]
    assert len(vmapped.history[-1]["episode_return_mean_per_seed"]) == 2
    # A later run at first_seed=1 adds seed 1 of this study, not a new agent (evaluate.first_seed).
    second = train_ppo(cfg, env, key, network=network, seeds=1, first_seed=1)
    for a, b in zip(jax.tree.leaves(second.params), jax.tree.leaves(looped.seed_params(1))):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_normalize_obs_lets_ppo_reach_the_mountain_car_flag():
    # MountainCar's velocity spans ±0.07: unscaled, this PPO stays at -200 (never reaches
    # the flag) however long it trains; with the observation space's bounds it learns.
    from powerkit.envs.gymnax_env import make_env
    from powerkit.envs.params import GymnaxEnvParams

    env = make_env(GymnaxEnvParams(env_id="MountainCar-v0"))
    cfg = CurationPPOParams(total_timesteps=1_200_000, normalize_obs=True).model_copy(update={"log_chunks": 4})
    batch_env = GymnaxBatchEnv(env, cfg.num_envs)
    res = train_ppo(cfg, batch_env, jax.random.PRNGKey(0), network=build_network(cfg, batch_env))
    returns = [h["episode_return_mean"] for h in res.history]
    # Measured: -117 after 1.2M steps (seeds 1 and 2 pass too); unscaled, -200 throughout.
    assert returns[-1] > -170, returns  # every episode that times out scores -200
