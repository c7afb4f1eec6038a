"""Evaluation in the *real* env: many episodes vmapped in one program, the trained agent
acting greedily and sampling its actions, against a uniformly random policy, all on the
same start states."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from powerkit.agents.policy import Policy, RandomPolicy, TrainedAgent
from powerkit.errors import PowerkitError
from powerkit.evaluate.episodes import host_env_episodes, real_env_episodes
from powerkit.evaluate.params import RealEnvEvalParams

EPISODE_GIF = "episode.gif"


def make_real_env_evaluator(real_env, policy: Policy, episodes: int, deterministic: bool,
                            seeds: int = 1) -> Callable[[Any, jax.Array], tuple[jax.Array, jax.Array]]:
    """Jitted ``(agent_params, key) -> (returns, lengths)``, each ``[seeds, episodes]``.

    Every seed's agent meets the same start states (one key), so seeds differ by policy only.
    """

    def one(params, key):
        return real_env_episodes(real_env, policy, params, key, episodes, deterministic)

    if seeds == 1:
        return jax.jit(lambda p, k: jax.tree.map(lambda x: x[None], one(p, k)))
    return jax.jit(jax.vmap(one, (0, None)))


def evaluate_real_env(params: RealEnvEvalParams, ctx, agent: TrainedAgent) -> dict:
    """The `evaluate: real_env` stage: each seed's agent zero-shot in the real env on
    ``params.episodes`` episodes acting greedily (``params.deterministic``) and as many again
    sampling its actions, a random policy on the same start states, and the seeds' mean
    returns aggregated with rliable.

    ``return_*`` fields are the greedy evaluation's (the policy's mode; sampled with
    ``deterministic: false``), ``*_sampled`` the sampled-action one's. ``return_iqm_over_episodes``
    pools every episode of every seed: not rliable's IQM over seeds, which is ``aggregate``."""
    from powerkit.evaluate.aggregate import aggregate_seeds, iqm

    env = ctx.env
    k_eval = ctx.key

    on_host = hasattr(env, "host_step")  # a pixel env: frames drawn between jitted physics steps

    def play(deterministic: bool) -> tuple[np.ndarray, np.ndarray]:
        if on_host:
            return host_env_episodes(env, agent.policy, agent.params, k_eval, params.episodes, deterministic,
                                     agent.seeds)
        evaluate = make_real_env_evaluator(env, agent.policy, params.episodes, deterministic, agent.seeds)
        return tuple(np.asarray(x) for x in jax.device_get(evaluate(agent.params, k_eval)))

    # One key for all three: the same start states, so greedy, sampled and random pair up.
    returns, lengths = play(params.deterministic)
    picture = {}
    run_dir = getattr(ctx, "run_dir", None)
    if on_host and run_dir is not None and not (Path(run_dir) / EPISODE_GIF).exists():
        # One real episode on real frames (the first seed's first, as evaluated), to watch.
        from powerkit.pictures import write_gif

        *_, frames = host_env_episodes(env, agent.policy, agent.params, k_eval, 1, params.deterministic,
                                       agent.seeds, record=True)
        write_gif(Path(run_dir) / EPISODE_GIF, frames)
    if on_host and run_dir is not None and (Path(run_dir) / EPISODE_GIF).exists():
        picture = {"episode_gif": EPISODE_GIF}
    sampled, sampled_lengths = (returns, lengths) if not params.deterministic else play(False)
    if on_host:
        random_returns = host_env_episodes(env, RandomPolicy(env.action_spec), None, k_eval, params.episodes,
                                           False)[0][0]
    else:
        rand = jax.jit(lambda key: real_env_episodes(env, RandomPolicy(env.action_spec), None, key,
                                                     params.episodes, False))
        random_returns, _ = jax.device_get(rand(k_eval))
    for name, values in (("the agent's greedy", returns), ("the agent's sampled", sampled), ("a random", random_returns)):
        if not np.isfinite(values).all():
            raise PowerkitError(
                f"evaluate: {int((~np.isfinite(values)).sum())} of {np.size(values)} real-env episodes of "
                f"{name} policy on {env.env_id} returned NaN or inf: the physics blew up (Brax: try another "
                "env.params.backend). The trained agent is kept; run again to resume at evaluation.")
    seed_means, sampled_seed_means = returns.mean(1), sampled.mean(1)
    return {
        **picture,
        "env": env.env_id,
        "episodes": params.episodes,
        "seeds": int(returns.shape[0]),
        "deterministic": params.deterministic,
        "return_mean": float(np.mean(returns)),
        "return_std": float(np.std(returns)),
        "return_iqm_over_episodes": iqm(returns),
        "return_min": float(np.min(returns)),
        "return_max": float(np.max(returns)),
        "length_mean": float(np.mean(lengths)),
        "random_return_mean": float(np.mean(random_returns)),
        "seed_return_means": seed_means.tolist(),
        "aggregate": aggregate_seeds(seed_means),
        "returns": returns.tolist(),
        "return_mean_sampled": float(np.mean(sampled)),
        "return_std_sampled": float(np.std(sampled)),
        "return_iqm_over_episodes_sampled": iqm(sampled),
        "length_mean_sampled": float(np.mean(sampled_lengths)),
        "seed_return_means_sampled": sampled_seed_means.tolist(),
        "aggregate_sampled": aggregate_seeds(sampled_seed_means),
        "returns_sampled": sampled.tolist(),
    }
