"""What the world models think of the policies the real env ranks: whole imagined episodes.

The exploitation gap compares the agent's in-model and real returns; it cannot say whether
the models could have taught anything. This does: each member plays full-length imagined
episodes of the reference policies (zero action, random) and of the trained agent, from the
start states the agent trained from, and the same policies' real returns are set beside
them. A member that gives the random policy a higher return than the zero-action policy,
while the real env charges the random one its control cost, has a reward signal the agent
cannot learn the task from, however long it trains — the failure mode of pixel models whose
open-loop frames drift within tens of steps (docs/results.md, cheetah-visual).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from powerkit.agents.policy import Policy, RandomPolicy, ZeroActionPolicy
from powerkit.evaluate.episodes import run_episodes
from powerkit.worldmodels.env import WorldModelEnv


def make_member_episodes(env: WorldModelEnv, policy: Policy, episodes: int, deterministic: bool):
    """Jitted ``(policy_params, member_params, key) -> Episodes`` of ``episodes`` whole
    episodes in one member (returns, lengths, and forward velocities where the env predicts
    one, else NaN): ``member_params`` is the env's params with the ensemble cut to that member
    (``[1, ...]`` leaves), so every env steps through the member's own weights as one batch
    (``step_batch`` routes them; on a CPU a conv member's weights gathered per env run several
    times slower)."""

    def play(policy_params, member_params, key):
        reset = jax.vmap(env.reset_to_member, (0, None, None))
        return run_episodes(lambda keys: reset(keys, 0, member_params),
                            lambda keys, state, action: env.step_batch(keys, state, action, member_params,
                                                                       capacity=episodes),
                            env.action_spec, env.max_steps, policy, policy_params, key, episodes,
                            deterministic)

    return jax.jit(play)


def make_members_episodes(env: WorldModelEnv, policy: Policy, episodes: int, deterministic: bool):
    """``(policy_params, key) -> ([K], [K])``: the mean return and the mean forward velocity
    (NaN where the env predicts none) of ``episodes`` whole episodes in each of the env's K
    members, each on its own key (``split(key, K)``), through one compiled single-member
    program (``make_member_episodes``) called once per member."""
    play = make_member_episodes(env, policy, episodes, deterministic)
    params = env.default_params
    members = [params.member_slice(m) for m in range(env.num_members)]

    def evaluate(policy_params, key):
        keys = jax.random.split(key, env.num_members)
        runs = [play(policy_params, one, k) for one, k in zip(members, keys)]
        return (jnp.stack([run.returns.mean() for run in runs]),
                jnp.stack([run.forward_velocity.mean() for run in runs]))

    return evaluate


def imagined_episodes(env: WorldModelEnv, policy: Policy, policy_params: Any, key: jax.Array, episodes: int,
                      deterministic: bool) -> tuple[np.ndarray, np.ndarray]:
    """``([K], [K])``: the mean return and the mean predicted forward velocity (NaN where the
    env predicts none) of ``episodes`` whole imagined episodes in each of the env's K members."""
    returns, velocity = make_members_episodes(env, policy, episodes, deterministic)(policy_params, key)
    return np.asarray(returns, np.float64), np.asarray(velocity, np.float64)


def imagined_returns(env: WorldModelEnv, policy: Policy, policy_params: Any, key: jax.Array, episodes: int,
                     deterministic: bool) -> np.ndarray:
    """``[K]``: the mean return of ``episodes`` whole imagined episodes in each of the env's K members."""
    return imagined_episodes(env, policy, policy_params, key, episodes, deterministic)[0]


def imagined_references(env: WorldModelEnv, agent, key: jax.Array, episodes: int, deterministic: bool,
                        real: dict[str, Any]) -> dict[str, Any]:
    """results.json's ``imagined`` section: per member, the imagined return of the agent (each
    seed), the random policy and (continuous actions) the zero-action policy, beside their
    real returns from ``real`` (the evaluate plugin's ``seed_return_means``,
    ``random_return_mean``, ``zero_action_return_mean``), and per member whether it orders the
    references as the real env does. Where the env predicts the body's forward velocity, also
    the agent's imagined velocity per seed and member beside its real one
    (``seed_forward_velocity_means``): a member that has a backward-running agent run forward
    is fooled in its dynamics, not in its reward head. All on the same key: the same start
    states."""
    out: dict[str, Any] = {"episodes": episodes, "members": env.num_members}
    agent_runs = [imagined_episodes(env, agent.policy, agent.seed_params(s), key, episodes, deterministic)
                  for s in range(agent.seeds)]
    out["agent"] = np.stack([returns for returns, _ in agent_runs]).tolist()  # [seeds, K]
    real_out = {"agent": real.get("seed_return_means"), "random": real.get("random_return_mean")}
    velocity = np.stack([v for _, v in agent_runs])
    if np.isfinite(velocity).all():
        out["agent_forward_velocity"] = velocity.tolist()  # [seeds, K]
        real_out["agent_forward_velocity"] = real.get("seed_forward_velocity_means")
    out["random"] = imagined_returns(env, RandomPolicy(env.action_spec), None, key, episodes, False).tolist()
    if not env.action_spec.discrete:
        out["zero_action"] = imagined_returns(env, ZeroActionPolicy(env.action_spec), None, key, episodes,
                                              True).tolist()
        real_out["zero_action"] = real.get("zero_action_return_mean")
        if real_out["zero_action"] is not None and real_out["random"] is not None:
            real_order = real_out["zero_action"] > real_out["random"]
            out["orders_zero_action_and_random_as_real"] = [
                bool((z > r) == real_order) for z, r in zip(out["zero_action"], out["random"])]
    out["real"] = real_out
    return out
