"""Evaluation in the *real* env: many episodes vmapped in one program, the trained agent
acting greedily and sampling its actions, against a uniformly random policy and (continuous
actions) the zero-action policy, all on the same start states."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from powerkit.agents.policy import (PanelBlock, Policy, PolicyPanel, RandomPolicy, TrainedAgent,
                                    ZeroActionPolicy)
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


def play_together(env, plays: dict[str, tuple[Policy, Any, bool, int | None]], episodes: int,
                  key: jax.Array, record: bool = False):
    """Every ``name: (policy, params, deterministic, seeds)`` on ``episodes`` real episodes
    from the same start states, all in one batch of envs (a ``PolicyPanel``): one compiled
    program, or one host loop for an env that steps on the host. ``Episodes`` of
    ``[seeds or 1, episodes]`` arrays per name. ``seeds=None``: a policy without params.
    ``record`` (host-stepped envs only): also the frames of the first play's first episode,
    as ``host_env_episodes`` records them (a second value)."""
    names = list(plays)
    blocks = [PanelBlock(policy, seeds, det) for policy, _, det, seeds in plays.values()]
    # A panel's seeded block takes its params stacked, as a vmapped-seed agent holds them.
    stacked = tuple(p if seeds is None or seeds > 1 else jax.tree.map(lambda x: x[None], p)
                    for _, p, _, seeds in plays.values())
    panel = PolicyPanel(blocks, episodes)
    n = panel.runs * episodes
    frames = None
    if hasattr(env, "host_step"):  # a pixel env: frames drawn between jitted physics steps
        result = host_env_episodes(env, panel, stacked, key, n, False, record=record, groups=panel.runs)
        if record:
            result, frames = result
    else:
        if record:
            raise ValueError("record: only an env that steps on the host draws frames")
        run = jax.jit(lambda p, k: real_env_episodes(env, panel, p, k, n, False, panel.runs))
        result = jax.device_get(run(stacked, key))
    fields = [panel.split(np.asarray(x).reshape(-1)) for x in result]
    played = {name: Episodes(*(f[i] for f in fields)) for i, name in enumerate(names)}
    return (played, frames) if record else played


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

    # One key for all: the same start states, so greedy, sampled and the references pair up.
    # The references have no params: one run each.
    plays = {"greedy": (agent.policy, agent.params, params.deterministic, agent.seeds)}
    if params.deterministic:
        plays["sampled"] = (agent.policy, agent.params, False, agent.seeds)
    plays["random"] = (RandomPolicy(env.action_spec), None, False, None)
    if not env.action_spec.discrete:
        plays["zero"] = (ZeroActionPolicy(env.action_spec), None, True, None)
    run_dir = getattr(ctx, "run_dir", None)
    gif = None if run_dir is None else Path(run_dir) / EPISODE_GIF
    # A pixel env's first greedy episode (the first seed's) is kept on real frames, to watch.
    record = on_host and gif is not None and not gif.exists()
    played = play_together(env, plays, params.episodes, k_eval, record=record)
    if record:
        from powerkit.pictures import write_gif

        played, frames = played
        write_gif(gif, frames)
    greedy = played["greedy"]
    returns, lengths = greedy.returns, greedy.lengths
    picture = {"episode_gif": EPISODE_GIF} if on_host and gif is not None and gif.exists() else {}
    sampled_run = played.get("sampled", greedy)
    sampled, sampled_lengths = sampled_run.returns, sampled_run.lengths
    random_run = played["random"]
    random_returns = np.asarray(random_run.returns).reshape(-1)
    zero_run = played.get("zero")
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
