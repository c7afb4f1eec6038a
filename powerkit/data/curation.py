"""`dataset: curated` — paper §4.1: train PPO in the real env, keep checkpoints from the
random initial policy to convergence, and collect episodes from each checkpoint until the
requested number of transitions; shuffle at transition level."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from powerkit.agents.policy import ActorCriticPolicy, Policy
from powerkit.agents.ppo.batch_env import GymnaxBatchEnv
from powerkit.agents.ppo.networks import build_network
from powerkit.agents.ppo.train import make_ppo, train_ppo
from powerkit.data.params import CuratedDatasetParams
from powerkit.data.transitions import Transitions, frames_once
from powerkit.evaluate.episodes import real_env_episodes

COLLECT_ENVS = 64
BEHAVIOR_EVAL_EPISODES = 32


def collect(real_env, policy: Policy, params, key, num_envs: int, num_steps: int) -> dict[str, jax.Array]:
    """``num_steps`` steps of ``num_envs`` envs under a stochastic behaviour policy, ``[T, N]``."""
    k_reset, k_run = jax.random.split(key)
    obs, state = jax.vmap(real_env.reset)(jax.random.split(k_reset, num_envs))

    def step(c, key):
        obs, state, carry, is_start = c
        k_act, k_env = jax.random.split(key)
        action, carry = policy.act(params, carry, obs, k_act, False)
        action = real_env.action_spec.to_env(action)
        next_obs, state, reward, terminated, truncated, info = jax.vmap(real_env.step)(
            jax.random.split(k_env, num_envs), state, action
        )
        row = {"obs": obs, "action": action, "reward": reward, "next_obs": info["final_observation"],
               "terminated": terminated, "truncated": truncated, "is_start": is_start}
        return (next_obs, state, carry, terminated | truncated), row

    init = (obs, state, policy.initial_carry(num_envs), jnp.ones(num_envs, bool))
    _, rows = jax.lax.scan(step, init, jax.random.split(k_run, num_steps))
    return rows


def env_major(rows: dict[str, np.ndarray], first_episode: int = 0) -> dict[str, np.ndarray]:
    """Time-major ``[T, N]`` rows → one env's window after another, with ``episode_id`` (a new
    id after every end, counting from ``first_episode``) and ``links`` (row r's s' is row
    r+1's s: same env, the episode goes on)."""
    flat = {k: np.swapaxes(v, 0, 1).reshape(-1, *v.shape[2:]) for k, v in rows.items()}
    num_steps, num_envs = rows["obs"].shape[:2]
    ended = (flat["terminated"] | flat["truncated"]).reshape(num_envs, num_steps)
    # An episode starts a row after an end; each env's window starts one too.
    starts = np.concatenate([np.ones((num_envs, 1), bool), ended[:, :-1]], axis=1)
    flat["episode_id"] = first_episode + np.cumsum(starts.ravel()) - 1
    window_end = np.zeros((num_envs, num_steps), bool)
    window_end[:, -1] = True
    flat["links"] = ~(ended | window_end).ravel()
    return flat


def curate_dataset(params: CuratedDatasetParams, ctx) -> Transitions:
    env = ctx.env
    k_ppo, k_collect, k_eval, k_shuffle = jax.random.split(ctx.key, 4)
    ppo_cfg = params.ppo
    network = build_network(ppo_cfg, env, registry=getattr(ctx, "registry", None))
    policy = ActorCriticPolicy(network)

    # Checkpoint 0 is the random initial policy (the PPO's own init, same key); the rest are
    # taken at the ends of equal chunks of training.
    cfg = ppo_cfg.model_copy(update={"log_chunks": max(1, params.checkpoints - 1)})
    batch_env = GymnaxBatchEnv(env, cfg.num_envs)
    init, _ = make_ppo(cfg, batch_env, network)
    checkpoints = [jax.jit(init)(k_ppo, batch_env.params).params]
    if params.checkpoints > 1:
        progress = ctx.progress_callback("dataset: behaviour PPO", params.checkpoints - 1)

        def keep(i, plan, summary, state):
            checkpoints.append(state.params)
            progress(i, {"episode_return_mean": summary["episode_return_mean"]})

        train_ppo(cfg, batch_env, k_ppo, network=network, on_chunk=keep)
    checkpoints = checkpoints[: params.checkpoints]

    per_checkpoint = math.ceil(params.transitions / len(checkpoints))
    num_steps = math.ceil(per_checkpoint / COLLECT_ENVS)
    collect_fn = jax.jit(lambda p, k: collect(env, policy, p, k, COLLECT_ENVS, num_steps))
    eval_fn = jax.jit(lambda p, k: real_env_episodes(env, policy, p, k, BEHAVIOR_EVAL_EPISODES, False)[0])

    parts, behavior_returns, episodes = [], [], 0
    for i, p in enumerate(checkpoints):
        rows = jax.device_get(collect_fn(p, jax.random.fold_in(k_collect, i)))
        # One env's window after another, cut to this checkpoint's share.
        flat = {k: v[:per_checkpoint] for k, v in env_major(rows, episodes).items()}
        flat["links"][-1] = False  # the next part is another checkpoint's
        episodes = int(flat["episode_id"][-1]) + 1
        parts.append(flat)
        behavior_returns.append(float(np.mean(eval_fn(p, jax.random.fold_in(k_eval, i)))))

    data = {k: np.concatenate([p[k] for p in parts])[: params.transitions] for k in parts[0]}
    # Where a window or a share was cut the episode goes on unrecorded: a timeout, unlinked.
    links = data["links"]
    links[-1] = False
    cut = ~(data["terminated"] | data["truncated"] | links)
    frames, obs_index, next_index = frames_once(data["obs"].astype(np.float32),
                                                data["next_obs"].astype(np.float32), links)
    perm = np.asarray(jax.random.permutation(k_shuffle, len(data["obs"])))
    dataset = Transitions(
        frames=frames,
        obs_index=obs_index[perm],
        next_index=next_index[perm],
        action=env.action_spec.storage(data["action"][perm]),
        reward=data["reward"][perm].astype(np.float32),
        terminated=data["terminated"][perm].astype(bool),
        timeout=(data["truncated"] | cut)[perm].astype(bool),
        episode_id=data["episode_id"][perm].astype(np.int64),
        start_index=obs_index[data["is_start"]],
        env_id=env.env_id,
        source=f"curated: {len(checkpoints)} PPO checkpoints on {env.env_id}",
        behavior_returns=behavior_returns,
    )
    if params.save_to:
        dataset.save(params.save_to)
    return dataset
