"""`dataset: curated` — paper §4.1: train PPO in the real env, keep checkpoints from the
random initial policy to convergence, and collect whole episodes from each checkpoint
until its share of the requested transitions; shuffle at transition level.

Every recorded episode is complete: an env runs to its episode's own end (a termination)
or its time limit (a timeout), and the episode an env is still in when the checkpoint's
share is reached is dropped, not cut. So late-episode states of good policies are in the
data (a window of the first steps from reset would hold only early states).
"""

from __future__ import annotations

import math

import jax
import numpy as np

from powerkit.agents.policy import ActorCriticPolicy, Policy
from powerkit.agents.ppo.batch_env import GymnaxBatchEnv
from powerkit.agents.ppo.networks import build_network
from powerkit.agents.ppo.train import make_ppo, train_ppo
from powerkit.data.params import CuratedDatasetParams
from powerkit.data.transitions import Transitions, frames_once
from powerkit.envs.base import batch_step
from powerkit.errors import PowerkitError

COLLECT_ENVS = 64
ROW_FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "truncated")


def collect(real_env, policy: Policy, params, key, num_envs: int, num_steps: int) -> dict[str, jax.Array]:
    """``num_steps`` steps of ``num_envs`` envs from reset under a stochastic behaviour
    policy, ``[T, N]`` (one window: episodes may be unfinished at its end)."""
    start = start_collection(real_env, policy, key, num_envs)
    return collect_more(real_env, policy, params, start, jax.random.fold_in(key, 1), num_steps)[1]


def start_collection(real_env, policy: Policy, key, num_envs: int):
    """The collecting envs just reset: ``(obs, env_state, policy_carry)``."""
    obs, state = jax.vmap(real_env.reset)(jax.random.split(key, num_envs))
    return obs, state, policy.initial_carry(num_envs)


def collect_more(real_env, policy: Policy, params, start, key, num_steps: int, record_q: bool = False):
    """``num_steps`` more steps from ``start`` (auto-resetting): ``(carry, rows [T, N])``,
    ``next_obs`` the pre-reset observation where an episode ended. ``record_q``: also the
    physics' generalized positions of both (``q``, ``next_q``), what frames are drawn from."""
    num_envs = start[0].shape[0]

    def step(c, key):
        obs, state, carry = c
        k_act, k_env = jax.random.split(key)
        action, carry = policy.act(params, carry, obs, k_act, False)
        action = real_env.action_spec.to_env(action)
        next_obs, state, reward, terminated, truncated, info = batch_step(real_env)(
            jax.random.split(k_env, num_envs), state, action
        )
        row = {"obs": obs, "action": action, "reward": reward, "next_obs": info["final_observation"],
               "terminated": terminated, "truncated": truncated}
        if record_q:
            row.update(q=real_env.render_state(c[1]), next_q=info["final_q"])
        return (next_obs, state, carry), row

    return jax.lax.scan(step, start, jax.random.split(key, num_steps))


def complete_episodes(rows: dict[str, np.ndarray]) -> list[tuple[int, int, int]]:
    """The finished episodes of ``[T, N]`` rows from reset, as ``(end_t, env, start_t)``, in
    the order they finished (ties by env index)."""
    ended = rows["terminated"] | rows["truncated"]
    episodes = []
    for n in range(ended.shape[1]):
        ends = np.flatnonzero(ended[:, n])
        starts = np.concatenate([[0], ends[:-1] + 1])
        episodes += [(int(e), n, int(s)) for s, e in zip(starts, ends)]
    return sorted(episodes)


def collection_plan(quota: int, max_steps: int, num_envs: int = COLLECT_ENVS) -> tuple[int, int]:
    """``(envs, steps per round)`` to collect ``quota`` rows of whole episodes.

    ``num_envs`` envs for ``ceil(quota / num_envs)`` steps, unless the quota holds at least
    one full-length episode per env: then as many envs as full-length episodes fit, for
    whole multiples of ``max_steps``, so that envs whose episodes run to the time limit
    (HalfCheetah never terminates) finish their episodes in the first round instead of
    leaving up to a round's worth of unfinished ones to drop (2e5 steps collected for 1e5
    kept, with 64 envs and 1000-step episodes)."""
    per_env = quota // (num_envs * max_steps)
    if per_env < 1:
        return num_envs, max(1, math.ceil(quota / num_envs))
    envs = math.ceil(quota / (per_env * max_steps))
    return envs, max(math.ceil(quota / envs), per_env * max_steps)


def collect_episodes(real_env, policy: Policy, params, key, quota: int, num_envs: int = COLLECT_ENVS,
                     collect_fn=None, max_rounds: int = 1000, start_fn=None, first_returns: bool = False
                     ) -> dict[str, np.ndarray] | tuple[dict[str, np.ndarray], np.ndarray]:
    """Whole episodes, in the order they finish, until they hold at least ``quota`` rows.

    The envs run in rounds (``collection_plan``: ``num_envs`` envs for ``ceil(quota /
    num_envs)`` steps, or more envs for whole episode lengths) until enough episodes have
    finished; the episode that crosses the quota is kept whole, the unfinished ones are
    dropped. Rows come episode after episode (``links[r]``: row r+1 continues row r's
    episode), with ``episode`` (0, 1, ... in finishing order) and ``is_start``. ``collect_fn``
    and ``start_fn``: the jitted round and start, to share across calls (one compile each).

    ``first_returns``: also the return of every env's first episode (``[envs]``), the
    policy's return measured without another program: each starts from reset, one per env,
    so long episodes count as often as short ones (the kept episodes, which come in the
    order they finish, favour short ones). Rounds go on until every env has finished one;
    the rows returned are the same as without it."""
    num_envs, round_steps = collection_plan(quota, real_env.max_steps, num_envs)
    if collect_fn is None:
        collect_fn = jax.jit(lambda p, c, k: collect_more(real_env, policy, p, c, k, round_steps))
    if start_fn is None:
        # Jitted: an eager reset of a Brax env runs its physics init op by op, hundreds of compiles.
        start_fn = jax.jit(lambda k: start_collection(real_env, policy, k, num_envs))
    carry, parts = start_fn(key), []
    for r in range(max_rounds):
        carry, rows = collect_fn(params, carry, jax.random.fold_in(key, r + 1))
        rows = jax.device_get(rows)
        _refuse_nonfinite(rows, real_env.env_id, r, round_steps)
        parts.append(rows)
        rows = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        episodes = complete_episodes(rows)
        lengths = np.cumsum([e - s + 1 for e, _, s in episodes])
        ended = rows["terminated"] | rows["truncated"]
        if len(lengths) and lengths[-1] >= quota and (not first_returns or ended.any(0).all()):
            keep = _episode_rows(rows, episodes[: int(np.searchsorted(lengths, quota)) + 1])
            if not first_returns:
                return keep
            first_end = ended.argmax(0)  # [envs]: the step each env's first episode ended
            before = np.arange(len(ended))[:, None] <= first_end[None]
            return keep, (np.asarray(rows["reward"], np.float64) * before).sum(0)
    raise PowerkitError(f"dataset: {max_rounds} rounds of {round_steps} steps finished fewer than {quota} "
                        f"transitions of whole episodes on {real_env.env_id}; does the env have a time limit?")


def _refuse_nonfinite(rows: dict[str, np.ndarray], env_id: str, round_index: int, round_steps: int) -> None:
    """Stop collection at the first NaN/inf the env returned, naming where it happened."""
    flat = [np.asarray(rows[k]).reshape(*np.shape(rows[k])[:2], -1) for k in ("obs", "next_obs", "reward")]
    bad = ~np.all([np.isfinite(x).all(-1) for x in flat], axis=0)  # [T, N]
    if bad.any():
        t, n = (int(i[0]) for i in np.nonzero(bad))
        raise PowerkitError(
            f"dataset: {env_id} returned NaN or inf at collection step {round_index * round_steps + t} of env "
            f"{n} ({int(bad.sum())} such steps in this round): the physics blew up (Brax: try another "
            "env.params.backend). Nothing is saved for this dataset; stages before it are kept.")


def _episode_rows(rows: dict[str, np.ndarray], episodes: list[tuple[int, int, int]]) -> dict[str, np.ndarray]:
    out = {k: np.concatenate([rows[k][s:e + 1, n] for e, n, s in episodes]) for k in rows}
    lengths = np.asarray([e - s + 1 for e, _, s in episodes])
    out["episode"] = np.repeat(np.arange(len(episodes)), lengths)
    ends = np.cumsum(lengths) - 1
    out["is_start"] = np.zeros(len(out["obs"]), bool)
    out["is_start"][ends - lengths + 1] = True
    out["links"] = np.ones(len(out["obs"]), bool)
    out["links"][ends] = False
    return out


RENDER_CHUNK = 4096  # frames drawn per geometry call (one compiled batch size)


def render_frames(view, q: np.ndarray) -> np.ndarray:
    """``[F, size, size, 3]`` uint8 frames of the positions ``q [F, q_size]``, in fixed-size
    chunks (the last one padded) so the jitted geometry compiles once."""
    out = np.empty((len(q), *view.frame_shape), np.uint8)
    for start in range(0, len(q), RENDER_CHUNK):
        part = q[start:start + RENDER_CHUNK]
        padded = np.concatenate([part, np.repeat(part[-1:], RENDER_CHUNK - len(part), 0)])
        out[start:start + len(part)] = view.render(padded)[: len(part)]
    return out


def episodes_to_transitions(parts: list[dict[str, np.ndarray]], action_spec, shuffle_key, view=None,
                            frame_stack: int = 1, **meta) -> Transitions:
    """Collected parts (``collect_episodes``' rows, one part per behaviour policy) as one
    shuffled dataset: every observation once, episode ids unique across parts. With a side
    ``view`` (a pixel env), the observations are frames drawn from the rows' ``q``, viewed as
    stacks of ``frame_stack``."""
    first_id, ids = 0, []
    for p in parts:
        ids.append(p["episode"] + first_id)
        first_id += int(p["episode"][-1]) + 1
    data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    frames, obs_index, next_index = frames_once(data["obs"].astype(np.float32),
                                                data["next_obs"].astype(np.float32), data["links"])
    if view is not None:  # the same layout over the physics positions, then each drawn once
        q_frames, q_obs_index, q_next_index = frames_once(data["q"].astype(np.float32),
                                                          data["next_q"].astype(np.float32), data["links"])
        frames, obs_index, next_index = render_frames(view, q_frames), q_obs_index, q_next_index
    perm = np.asarray(jax.random.permutation(shuffle_key, len(data["obs"])))
    return Transitions(
        frames=frames,
        obs_index=obs_index[perm],
        next_index=next_index[perm],
        action=action_spec.storage(data["action"][perm]),
        reward=data["reward"][perm].astype(np.float32),
        terminated=data["terminated"][perm].astype(bool),
        timeout=data["truncated"][perm].astype(bool),
        episode_id=np.concatenate(ids)[perm].astype(np.int64),
        start_index=obs_index[data["is_start"]],
        frame_stack=frame_stack,
        **meta,
    )


def curate_dataset(params: CuratedDatasetParams, ctx) -> Transitions:
    # A pixel env: the behaviour policy sees states; the dataset holds the frames drawn from them.
    pixel_env = ctx.env if getattr(ctx.env, "state_env", None) is not None else None
    env = pixel_env.state_env if pixel_env is not None else ctx.env
    # Four keys still (the third was the behaviour evaluation's): the same rows as before it went.
    k_ppo, k_collect, _, k_shuffle = jax.random.split(ctx.key, 4)
    ppo_cfg = params.ppo
    network = build_network(ppo_cfg, env, registry=getattr(ctx, "registry", None))
    policy = ActorCriticPolicy(network)

    # Checkpoint 0 is the random initial policy (the PPO's own init, same key); the rest are
    # taken at the ends of equal chunks of training.
    cfg = ppo_cfg.model_copy(update={"log_chunks": max(1, params.checkpoints - 1)})
    batch_env = GymnaxBatchEnv(env, cfg.num_envs)
    init, _ = make_ppo(cfg, batch_env, network)
    if params.checkpoints == 1:
        # Nothing trained: only the params, so XLA drops the env reset init also does (on
        # Brax a compile of ~15 s).
        checkpoints = [jax.jit(lambda k, p: init(k, p).params)(k_ppo, batch_env.params)]
    else:
        # The same program as train_ppo's init: one compile for both.
        checkpoints = [jax.jit(init)(k_ppo, batch_env.params).params]
        progress = ctx.progress_callback("dataset: behaviour PPO", params.checkpoints - 1)

        def keep(i, plan, summary, state):
            checkpoints.append(state.params)
            progress(i, {"episode_return_mean": summary["episode_return_mean"]})

        train_ppo(cfg, batch_env, k_ppo, network=network, on_chunk=keep, stage="dataset (behaviour PPO)")
    checkpoints = checkpoints[: params.checkpoints]

    quota = math.ceil(params.transitions / len(checkpoints))
    collect_envs, round_steps = collection_plan(quota, env.max_steps, params.collect_envs)
    collect_fn = jax.jit(lambda p, c, k: collect_more(env, policy, p, c, k, round_steps, pixel_env is not None))
    start_fn = jax.jit(lambda k: start_collection(env, policy, k, collect_envs))
    parts, behavior_returns = [], []
    # On slow physics collection is most of the stage (Brax HalfCheetah: minutes per checkpoint).
    progress = ctx.progress_callback("dataset: collecting episodes", len(checkpoints))
    for i, p in enumerate(checkpoints):
        # The behaviour return: the mean of each collecting env's first episode, from the
        # collection itself (a separate evaluation was one more physics program to compile and run).
        rows, first = collect_episodes(env, policy, p, jax.random.fold_in(k_collect, i), quota,
                                       num_envs=params.collect_envs, collect_fn=collect_fn, start_fn=start_fn,
                                       first_returns=True)
        parts.append(rows)
        behavior_returns.append(float(np.mean(first)))
        progress(i, {"behavior_return": behavior_returns[-1], "behavior_transitions": len(parts[-1]["obs"])})
    drawn = "" if pixel_env is None else f", drawn as {pixel_env.view.params.size}px frames by the side view"
    dataset = episodes_to_transitions(
        parts, env.action_spec, k_shuffle, view=None if pixel_env is None else pixel_env.view,
        frame_stack=1 if pixel_env is None else pixel_env.frame_stack, env_id=env.env_id,
        behavior_returns=behavior_returns,
        source=f"curated: whole episodes of {len(checkpoints)} PPO checkpoints on {env.env_id}{drawn}")
    if params.save_to:
        dataset.save(params.save_to)
    return dataset
