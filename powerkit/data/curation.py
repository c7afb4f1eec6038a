"""`dataset: curated` — paper §4.1: train PPO in the real env, keep checkpoints from the
random initial policy to convergence, and collect episodes from each checkpoint until the
requested number of transitions; shuffle at transition level."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from powerkit.agents.ppo.batch_env import GymnaxBatchEnv
from powerkit.agents.ppo.train import make_network, make_ppo, train_ppo
from powerkit.config import CuratedDatasetParams
from powerkit.data.transitions import Transitions
from powerkit.evaluate.real_env import network_policy, run_episodes

COLLECT_ENVS = 64
BEHAVIOR_EVAL_EPISODES = 32


def collect(real_env, network, params, key, num_envs: int, num_steps: int) -> dict[str, jax.Array]:
    """``num_steps`` steps of ``num_envs`` envs under a stochastic behaviour policy."""
    policy = network_policy(network, params, deterministic=False)
    k_reset, k_run = jax.random.split(key)
    obs, state = jax.vmap(real_env.reset)(jax.random.split(k_reset, num_envs))

    def step(c, key):
        obs, state, hidden, is_start = c
        k_act, k_env = jax.random.split(key)
        action, hidden = policy(hidden, obs, k_act)
        action = real_env.action_spec.to_env(action)
        next_obs, state, reward, terminated, truncated, info = jax.vmap(real_env.step)(
            jax.random.split(k_env, num_envs), state, action
        )
        row = {"obs": obs, "action": action, "reward": reward, "next_obs": info["final_observation"],
               "terminated": terminated, "is_start": is_start}
        return (next_obs, state, hidden, terminated | truncated), row

    init = (obs, state, network.initial_hidden(num_envs), jnp.ones(num_envs, bool))
    _, rows = jax.lax.scan(step, init, jax.random.split(k_run, num_steps))
    return rows


def curate_dataset(params: CuratedDatasetParams, ctx) -> Transitions:
    env = ctx.env
    k_ppo, k_collect, k_eval, k_shuffle = jax.random.split(ctx.key, 4)
    ppo_cfg = params.ppo
    network = make_network(ppo_cfg, env, recurrent=False)

    # Checkpoint 0 is the random initial policy (the PPO's own init, same key); the rest are
    # taken at the ends of equal chunks of training.
    cfg = ppo_cfg.model_copy(update={"log_chunks": max(1, params.checkpoints - 1)})
    batch_env = GymnaxBatchEnv(env, cfg.num_envs)
    init, _ = make_ppo(cfg, batch_env, network)
    checkpoints = [jax.jit(init)(k_ppo).params]
    if params.checkpoints > 1:
        progress = ctx.progress_callback("dataset: behaviour PPO", params.checkpoints - 1)

        def keep(i, plan, summary, state):
            checkpoints.append(state.params)
            progress(i, {"episode_return_mean": summary["episode_return_mean"]})

        train_ppo(cfg, batch_env, k_ppo, recurrent=False, on_chunk=keep)
    checkpoints = checkpoints[: params.checkpoints]

    per_checkpoint = math.ceil(params.transitions / len(checkpoints))
    num_steps = math.ceil(per_checkpoint / COLLECT_ENVS)
    collect_fn = jax.jit(lambda p, k: collect(env, network, p, k, COLLECT_ENVS, num_steps))
    eval_fn = jax.jit(lambda p, k: run_episodes(
        env, network_policy(network, p, deterministic=False), network.initial_hidden(BEHAVIOR_EVAL_EPISODES),
        k, BEHAVIOR_EVAL_EPISODES)[0])

    parts, behavior_returns = [], []
    for i, p in enumerate(checkpoints):
        rows = jax.device_get(collect_fn(p, jax.random.fold_in(k_collect, i)))
        # Time-major [T, N] -> env-major rows, cut to this checkpoint's share.
        flat = {k: np.swapaxes(v, 0, 1).reshape(-1, *v.shape[2:])[:per_checkpoint] for k, v in rows.items()}
        parts.append(flat)
        behavior_returns.append(float(np.mean(eval_fn(p, jax.random.fold_in(k_eval, i)))))

    data = {k: np.concatenate([p[k] for p in parts])[: params.transitions] for k in parts[0]}
    perm = np.asarray(jax.random.permutation(k_shuffle, len(data["obs"])))
    start_obs = data["obs"][data["is_start"]]
    dataset = Transitions(
        obs=data["obs"][perm].astype(np.float32),
        action=env.action_spec.storage(data["action"][perm]),
        reward=data["reward"][perm].astype(np.float32),
        next_obs=data["next_obs"][perm].astype(np.float32),
        terminated=data["terminated"][perm].astype(bool),
        start_obs=start_obs.astype(np.float32),
        env_id=env.env_id,
        source=f"curated: {len(checkpoints)} PPO checkpoints on {env.env_id}",
        behavior_returns=behavior_returns,
    )
    if params.save_to:
        dataset.save(params.save_to)
    return dataset
