"""Evaluation in the *real* env: many episodes vmapped in one program, the trained agent
acting greedily and sampling its actions, against a uniformly random policy and (continuous
actions) the zero-action policy, all on the same start states."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from powerkit.agents.policy import Policy, RandomPolicy, TrainedAgent, ZeroActionPolicy
from powerkit.errors import PowerkitError
from powerkit.evaluate.episodes import Episodes, host_env_episodes, real_env_episodes
from powerkit.evaluate.params import RealEnvEvalParams

EPISODE_GIF = "episode.gif"


def make_real_env_evaluator(real_env, policy: Policy, episodes: int, deterministic: bool,
                            seeds: int = 1) -> Callable[[Any, jax.Array], Episodes]:
    """Jitted ``(agent_params, key) -> Episodes``, each field ``[seeds, episodes]``.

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
    sampling its actions, a random policy and (continuous actions) the zero-action policy on
    the same start states, and the seeds' mean returns aggregated with rliable.

    ``return_*`` fields are the greedy evaluation's (the policy's mode; sampled with
    ``deterministic: false``), ``*_sampled`` the sampled-action one's. ``return_iqm_over_episodes``
    pools every episode of every seed: not rliable's IQM over seeds, which is ``aggregate``.
    ``forward_velocity_*``: the body's mean forward velocity per episode, where the env
    measures one (Brax's locomotion envs). ``zero_action_aggregate`` resamples the zero-action
    policy's episodes (it has no seeds); ``forward_progress`` compares it with the agent's."""
    from powerkit.evaluate.aggregate import aggregate_seeds, iqm

    env = ctx.env
    k_eval = ctx.key

    on_host = hasattr(env, "host_step")  # a pixel env: frames drawn between jitted physics steps

    def play(policy: Policy, policy_params: Any, deterministic: bool, seeds: int) -> Episodes:
        if on_host:
            return host_env_episodes(env, policy, policy_params, k_eval, params.episodes, deterministic, seeds)
        evaluate = make_real_env_evaluator(env, policy, params.episodes, deterministic, seeds)
        return Episodes(*(np.asarray(x) for x in jax.device_get(evaluate(policy_params, k_eval))))

    # One key for all: the same start states, so greedy, sampled and the references pair up.
    greedy = play(agent.policy, agent.params, params.deterministic, agent.seeds)
    returns, lengths = greedy.returns, greedy.lengths
    picture = {}
    run_dir = getattr(ctx, "run_dir", None)
    if on_host and run_dir is not None and not (Path(run_dir) / EPISODE_GIF).exists():
        # One real episode on real frames (the first seed's first, as evaluated), to watch.
        from powerkit.pictures import write_gif

        _, frames = host_env_episodes(env, agent.policy, agent.params, k_eval, 1, params.deterministic,
                                      agent.seeds, record=True)
        write_gif(Path(run_dir) / EPISODE_GIF, frames)
    if on_host and run_dir is not None and (Path(run_dir) / EPISODE_GIF).exists():
        picture = {"episode_gif": EPISODE_GIF}
    sampled_run = greedy if not params.deterministic else play(agent.policy, agent.params, False, agent.seeds)
    sampled, sampled_lengths = sampled_run.returns, sampled_run.lengths
    # The references have no params: one "seed" each (the host loop takes None as no params).
    random_run = play(RandomPolicy(env.action_spec), None, False, 1)
    random_returns = np.asarray(random_run.returns).reshape(-1)
    zero_run = None if env.action_spec.discrete else play(ZeroActionPolicy(env.action_spec), None, True, 1)
    checked = [("the agent's greedy", returns), ("the agent's sampled", sampled), ("a random", random_returns)]
    if zero_run is not None:
        checked.append(("the zero-action", zero_run.returns))
    for name, values in checked:
        if not np.isfinite(values).all():
            raise PowerkitError(
                f"evaluate: {int((~np.isfinite(values)).sum())} of {np.size(values)} real-env episodes of "
                f"{name} policy on {env.env_id} returned NaN or inf: the physics blew up (Brax: try another "
                "env.params.backend). The trained agent is kept; run again to resume at evaluation.")
    seed_means, sampled_seed_means = returns.mean(1), sampled.mean(1)
    agent_aggregate = aggregate_seeds(seed_means)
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
        "aggregate": agent_aggregate,
        "returns": returns.tolist(),
        "return_mean_sampled": float(np.mean(sampled)),
        "return_std_sampled": float(np.std(sampled)),
        "return_iqm_over_episodes_sampled": iqm(sampled),
        "length_mean_sampled": float(np.mean(sampled_lengths)),
        "seed_return_means_sampled": sampled_seed_means.tolist(),
        "aggregate_sampled": aggregate_seeds(sampled_seed_means),
        "returns_sampled": sampled.tolist(),
        **_forward_fields(greedy, random_run, zero_run, agent_aggregate, aggregate_seeds),
    }


def _forward_fields(greedy: Episodes, random_run: Episodes, zero_run: Episodes | None, agent_aggregate: dict,
                    aggregate_seeds) -> dict:
    """The forward-velocity and zero-action fields (absent where the env has neither)."""
    out = {}
    if np.isfinite(greedy.forward_velocity).all():
        out.update(forward_velocity_mean=float(np.mean(greedy.forward_velocity)),
                   seed_forward_velocity_means=np.mean(greedy.forward_velocity, 1).tolist(),
                   random_forward_velocity_mean=float(np.mean(random_run.forward_velocity)))
    if zero_run is None:
        return out
    zero_returns = np.asarray(zero_run.returns).reshape(-1)
    zero_aggregate = aggregate_seeds(zero_returns)
    out.update(zero_action_return_mean=float(np.mean(zero_returns)), zero_action_returns=zero_returns.tolist(),
               zero_action_aggregate=zero_aggregate)
    if np.isfinite(zero_run.forward_velocity).all():
        out["zero_action_forward_velocity_mean"] = float(np.mean(zero_run.forward_velocity))
    # Forward progress (the visual issue's criterion): the agent's IQM interval above the
    # zero-action policy's, and the body moving forward on average.
    out["forward_progress"] = {
        "iqm_above_zero_action": bool(agent_aggregate["iqm"]["ci_low"] > zero_aggregate["iqm"]["ci_high"]),
        "forward_velocity_positive": bool(out.get("forward_velocity_mean", float("nan")) > 0),
    }
    return out
