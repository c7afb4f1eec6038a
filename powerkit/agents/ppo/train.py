"""PPO: one implementation for curation (real env, feed-forward), the online baseline and
the POWER agent (world models, GRU); the network is a registered ``network`` component.

The whole update — rollout, GAE, epochs of minibatch updates, the level sampler's update —
is one pure function; ``train_ppo`` jits ``n`` of them scanned together and runs that
program in chunks so the host can log and show progress in between.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from powerkit.agents.policy import ActorCriticPolicy, TrainedAgent
from powerkit.agents.ppo.batch_env import BatchEnv, RolloutSummary
from powerkit.agents.ppo.params import PPOParams
from powerkit.agents.seeds import seed_keys, seed_programs
from powerkit.errors import PowerkitError
from powerkit.worldmodels.windows import window_rows


class Transition(NamedTuple):
    reset: jax.Array  # the network's reset flag for this step's input (previous step's done)
    done: jax.Array  # the episode ended with this step
    action: jax.Array
    value: jax.Array
    reward: jax.Array
    log_prob: jax.Array
    obs: jax.Array
    level: jax.Array
    # V(s') of the observation a time limit cut the episode at (0 elsewhere): the episode
    # did not end there, so its value is bootstrapped, not zeroed.
    final_value: jax.Array


def gae_advantages(reward, value, done, last_value, gamma: float, lam: float, continues=None, final_value=None):
    """GAE(γ, λ) advantages and value targets of a ``[T, N]`` rollout.

    At ``done`` the recursion stops; the TD error there bootstraps from ``final_value``
    (V of the pre-reset observation where a time limit truncated the episode, 0 where it
    terminated). ``continues[t] = 0`` also stops the λ-recursion after step ``t`` while
    keeping its bootstrap: per-level scores cut it where an env changes level, so a level's
    score holds none of another level's TD errors (without a cut, PPO's own advantages)."""
    continues = jnp.ones_like(value) if continues is None else continues
    final_value = jnp.zeros_like(value) if final_value is None else final_value

    def step(carry, xs):
        r, v, d, cont, v_final = xs
        adv, next_value = carry
        not_done = 1.0 - d
        delta = r + gamma * (next_value * not_done + v_final) - v
        adv = delta + gamma * lam * not_done * cont * adv
        return (adv, v), adv

    _, advantages = jax.lax.scan(step, (jnp.zeros_like(last_value), last_value),
                                 (reward, value, done, continues, final_value), reverse=True)
    return advantages, advantages + value


def returns_to_go(reward, value, done, last_value, gamma: float, continues, final_value=None):
    """Discounted return-to-go within the episode and level of each step; bootstrapped from
    V where either is cut short (the rollout's end, ``continues[t] = 0``, a time limit)."""
    final_value = jnp.zeros_like(value) if final_value is None else final_value

    def step(carry, xs):
        r, v, d, cont, v_final = xs
        ret, next_value = carry
        ret = r + gamma * ((1.0 - d) * jnp.where(cont > 0, ret, next_value) + v_final)
        return (ret, v), ret

    return jax.lax.scan(step, (last_value, last_value), (reward, value, done, continues, final_value),
                        reverse=True)[1]


def same_level_next(level):
    """``[T, N]`` 1.0 where an env's next step is in the same level (the rollout's last step: 1.0)."""
    same = level[1:] == level[:-1]
    return jnp.concatenate([same, jnp.ones_like(same[:1])]).astype(jnp.float32)


class PPOState(NamedTuple):
    params: Any
    opt_state: Any
    env_state: Any
    obs: jax.Array
    done: jax.Array
    hidden: jax.Array
    episode_return: jax.Array
    key: jax.Array
    updates_done: jax.Array


@dataclass(frozen=True)
class PPOPlan:
    """How the requested timesteps turn into updates and chunks."""

    steps_per_update: int
    updates_per_chunk: int
    num_chunks: int

    @property
    def num_updates(self) -> int:
        return self.updates_per_chunk * self.num_chunks

    @property
    def env_steps(self) -> int:
        return self.num_updates * self.steps_per_update


def plan_ppo(cfg: PPOParams) -> PPOPlan:
    if cfg.num_envs % cfg.num_minibatches:
        raise PowerkitError(
            f"agent.params: num_envs ({cfg.num_envs}) must be a multiple of num_minibatches "
            f"({cfg.num_minibatches}); minibatches split the envs so each keeps whole sequences"
        )
    steps_per_update = cfg.num_envs * cfg.num_steps
    num_updates = max(1, cfg.total_timesteps // steps_per_update)
    # Equal chunks keep one compiled program; the total is rounded up to a whole chunk.
    num_chunks = min(cfg.log_chunks, num_updates)
    updates_per_chunk = math.ceil(num_updates / num_chunks)
    return PPOPlan(steps_per_update, updates_per_chunk, num_chunks)


def behaviour_nll(network, params, behaviour, idx):
    """The policy's mean negative log-likelihood of the dataset's actions on the windows of
    ``num_steps`` chained rows starting at rows ``idx`` [B] of ``behaviour`` (a ``DeviceRows``
    with that horizon), the GRU starting each window from zeros; steps past an episode's end
    are masked out."""
    rows, mask = window_rows(behaviour.succ, idx, behaviour.horizon, jnp)  # [B, T]
    rows, mask = rows.T, mask.T  # time first, as the network takes it
    obs = behaviour.observe(behaviour.obs_index[rows])
    resets = jnp.zeros(rows.shape, bool).at[0].set(True)
    _, pi, _ = network.apply(params, network.initial_hidden(idx.shape[0]), (obs, resets))
    return -(pi.log_prob(behaviour.action[rows]) * mask).sum() / mask.sum()


def make_ppo(cfg: PPOParams, env: BatchEnv, network) -> tuple[Callable, Callable]:
    """Returns pure ``init(key, env_params, behaviour) -> PPOState`` and ``update(state,
    env_params, behaviour) -> (state, metrics)``. ``env_params`` (the world models' weights;
    None for a real env) is an argument, not part of the state, so vmapping over seeds never
    copies it; so is ``behaviour``, the dataset's rows as a ``DeviceRows`` with horizon
    ``num_steps`` when ``cfg.bc_coef`` regularises towards them (else None)."""
    plan = plan_ppo(cfg)
    n_envs, n_mb = cfg.num_envs, cfg.num_minibatches
    bc_coef = getattr(cfg, "bc_coef", 0.0)  # only the world-model agent's params have it
    total_opt_steps = plan.num_updates * cfg.update_epochs * n_mb

    def lr_schedule(count):
        frac = 1.0 - count / total_opt_steps
        return cfg.lr * frac if cfg.anneal_lr else cfg.lr

    tx = optax.chain(
        optax.clip_by_global_norm(cfg.max_grad_norm),
        optax.adam(learning_rate=lr_schedule if cfg.anneal_lr else cfg.lr, eps=1e-5),
    )

    def init(key, env_params, behaviour=None):
        k_net, k_env, k_run = jax.random.split(key, 3)
        hidden = network.initial_hidden(n_envs)
        dummy = (jnp.zeros((1, n_envs, *env.obs_shape)), jnp.zeros((1, n_envs), bool))
        params = network.init(k_net, hidden, dummy)
        obs, env_state = env.reset(k_env, env_params)
        return PPOState(
            params=params, opt_state=tx.init(params), env_state=env_state, obs=obs,
            done=jnp.zeros(n_envs, bool), hidden=hidden,
            episode_return=jnp.zeros(n_envs), key=k_run, updates_done=jnp.zeros((), jnp.int32),
        )

    def rollout_step(env_params, carry, _):
        params, env_state, obs, done, hidden, ep_ret, key = carry
        key, k_act, k_env = jax.random.split(key, 3)
        hidden, pi, value = network.apply(params, hidden, (obs[None], done[None]))
        action = pi.sample(seed=k_act)
        log_prob = pi.log_prob(action)
        action, log_prob = action[0], log_prob[0]
        # The unclipped sample is what the policy's log-prob is of; the env gets it clipped.
        out = env.step(k_env, env_state, env.action_spec.to_env(action), env_params)
        next_done, reward = out.done, out.reward
        ep_ret = ep_ret + reward
        finished = jnp.where(next_done, ep_ret, 0.0)
        ep_ret = jnp.where(next_done, 0.0, ep_ret)
        tr = Transition(done, next_done, action, value[0], reward * cfg.reward_scale, log_prob, obs, out.level,
                        jnp.zeros_like(reward))
        cut = (out.truncated, out.final_obs, hidden)  # for V(s') at time limits, after the scan
        return (params, out.state, out.obs, next_done, hidden, ep_ret, key), (tr, finished, cut)

    def truncation_values(params, cut):
        """V(final_obs) where a time limit cut an episode (0 elsewhere): one batched network
        step over the rollout, each from the hidden state after its own step."""
        truncated, final_obs, hidden = cut
        t, n = truncated.shape
        hidden, final_obs = (x.reshape(t * n, *x.shape[2:]) for x in (hidden, final_obs))
        _, _, value = network.apply(params, hidden, (final_obs[None], jnp.zeros((1, t * n), bool)))
        return jnp.where(truncated, value[0].reshape(t, n), 0.0)

    def gae(traj: Transition, last_value, continues=None):
        return gae_advantages(traj.reward, traj.value, traj.done, last_value, cfg.gamma, cfg.gae_lambda, continues,
                              traj.final_value)

    def loss_fn(params, init_hidden, traj: Transition, advantages, targets, behaviour, bc_rows):
        _, pi, value = network.apply(params, init_hidden, (traj.obs, traj.reset))
        log_prob = pi.log_prob(traj.action)
        value_clipped = traj.value + (value - traj.value).clip(-cfg.clip_eps, cfg.clip_eps)
        value_loss = 0.5 * jnp.maximum((value - targets) ** 2, (value_clipped - targets) ** 2).mean()
        ratio = jnp.exp(log_prob - traj.log_prob)
        adv = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        actor_loss = -jnp.minimum(ratio * adv, ratio.clip(1 - cfg.clip_eps, 1 + cfg.clip_eps) * adv).mean()
        entropy = pi.entropy().mean()
        total = actor_loss + cfg.vf_coef * value_loss - cfg.ent_coef * entropy
        approx_kl = ((ratio - 1) - jnp.log(ratio)).mean()
        bc_loss = behaviour_nll(network, params, behaviour, bc_rows) if bc_coef else jnp.zeros(())
        total = total + bc_coef * bc_loss
        return total, (value_loss, actor_loss, entropy, approx_kl, bc_loss)

    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

    def update(state: PPOState, env_params, behaviour=None):
        init_hidden = state.hidden
        carry = (state.params, state.env_state, state.obs, state.done, state.hidden, state.episode_return, state.key)
        carry, (traj, finished, cut) = jax.lax.scan(functools.partial(rollout_step, env_params), carry, None,
                                                    cfg.num_steps)
        params, env_state, obs, done, hidden, ep_ret, key = carry
        traj = traj._replace(final_value=jax.lax.stop_gradient(truncation_values(params, cut)))
        _, _, last_value = network.apply(params, hidden, (obs[None], done[None]))
        advantages, targets = gae(traj, last_value[0])

        def epoch(carry, _):
            params, opt_state, key = carry
            key, k_perm = jax.random.split(key)
            perm = jax.random.permutation(k_perm, n_envs)
            # Windows of dataset rows for the behaviour term, as many per minibatch as it has
            # envs (their own key only when used: plain PPO's random stream is unchanged).
            if bc_coef:
                key, k_bc = jax.random.split(key)
                bc_rows = jax.random.randint(k_bc, (n_mb, n_envs // n_mb), 0, behaviour.size)
            else:
                bc_rows = jnp.zeros((n_mb, 1), jnp.int32)

            def split(x):  # [T, N, ...] -> [n_mb, T, N/n_mb, ...] along the env axis
                x = jnp.take(x, perm, axis=1)
                x = x.reshape(x.shape[0], n_mb, n_envs // n_mb, *x.shape[2:])
                return jnp.swapaxes(x, 0, 1)

            mbs = (
                jnp.take(init_hidden, perm, axis=0).reshape(n_mb, n_envs // n_mb, init_hidden.shape[-1]),
                jax.tree.map(split, traj), split(advantages), split(targets), bc_rows,
            )

            def minibatch(carry, mb):
                params, opt_state = carry
                *mb, rows = mb
                (loss, aux), grads = grad_fn(params, *mb, behaviour, rows)
                updates, opt_state = tx.update(grads, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), (loss, *aux)

            (params, opt_state), losses = jax.lax.scan(minibatch, (params, opt_state), mbs)
            return (params, opt_state, key), losses

        (params, opt_state, key), losses = jax.lax.scan(
            epoch, (params, state.opt_state, key), None, cfg.update_epochs
        )
        # Scores see the advantages and returns cut at level changes (equal to PPO's when
        # levels change only at episode ends, as with dr, wm and PLR).
        continues = same_level_next(traj.level)
        env_state, level_metrics = env.on_rollout(
            env_state, RolloutSummary(
                traj.level, traj.value, traj.reward, traj.done, gae(traj, last_value[0], continues)[0],
                returns_to_go(traj.reward, traj.value, traj.done, last_value[0], cfg.gamma, continues,
                              traj.final_value),
                episode_return=finished * cfg.reward_scale,
            ),
        )
        n_finished = traj.done.sum()
        # Steps whose observation or reward is NaN/inf: physics that blew up (Brax can), or a
        # broken model; the host stops the run naming it instead of training on garbage.
        flat_obs = traj.obs.reshape(*traj.obs.shape[:2], -1)
        nonfinite = ~(jnp.isfinite(flat_obs).all(-1) & jnp.isfinite(traj.reward))
        metrics = {
            "env/nonfinite_steps": nonfinite.sum(),
            "loss/total": losses[0].mean(), "loss/value": losses[1].mean(),
            "loss/actor": losses[2].mean(), "loss/entropy": losses[3].mean(),
            "loss/approx_kl": losses[4].mean(),
            **({"loss/behaviour_nll": losses[5].mean()} if bc_coef else {}),
            "episode_return_sum": finished.sum(), "episodes": n_finished,
            **level_metrics,
        }
        new_state = PPOState(params, opt_state, env_state, obs, done, hidden, ep_ret, key, state.updates_done + 1)
        return new_state, metrics

    return init, update


def make_chunk(update: Callable, updates_per_chunk: int) -> Callable:
    """``updates_per_chunk`` updates scanned into one pure ``chunk(state, env_params)`` (jit or vmap it)."""

    def chunk(state, env_params, behaviour=None):
        return jax.lax.scan(lambda s, _: update(s, env_params, behaviour), state, None, updates_per_chunk)

    return chunk


# Per-update counts a chunk's summary adds up (``episodes`` too) instead of averaging.
SUMMED_METRICS = ("sampler/episodes_started", "env/nonfinite_steps")


def summarise_chunk(metrics: dict[str, np.ndarray]) -> dict[str, float]:
    """Host-side reduction of one chunk's per-update metrics: the mean over the chunk's
    updates, except counts (``episodes``, ``SUMMED_METRICS``: the chunk's total) and keys
    ending in ``_last`` (the value after the chunk's last update)."""
    m = {k: np.asarray(v) for k, v in metrics.items()}
    episodes = float(m.pop("episodes").sum())
    return_sum = float(m.pop("episode_return_sum").sum())
    summed = {k: m.pop(k).astype(np.float64).sum(0) for k in SUMMED_METRICS if k in m}
    last = {k: m.pop(k)[-1] for k in [k for k in m if k.endswith("_last")]}
    out = {k: float(v.mean()) for k, v in m.items() if v.ndim <= 1}
    out.update({k: v.mean(0).tolist() for k, v in m.items() if v.ndim > 1})
    out.update({k: v.tolist() if v.ndim else float(v) for k, v in {**summed, **last}.items()})
    out["episodes"] = episodes
    out["episode_return_mean"] = return_sum / episodes if episodes else float("nan")
    return out


def summarise_seeds(metrics: dict[str, np.ndarray], seeds: int) -> dict[str, Any]:
    """One chunk's metrics of ``seeds`` vmapped agents: seed means, and per-seed returns."""
    per_seed = [summarise_chunk({k: v[s] for k, v in metrics.items()}) for s in range(seeds)]
    out: dict[str, Any] = {}
    for k in per_seed[0]:
        values = np.asarray([p[k] for p in per_seed], np.float64)
        # A seed with no finished episode in a chunk has no return; a NaN loss must show.
        out[k] = (np.nanmean(values, 0) if k == "episode_return_mean" and np.isfinite(values).any()
                  else values.mean(0)).tolist()
    out["episode_return_mean_per_seed"] = [p["episode_return_mean"] for p in per_seed]
    return out


def train_ppo(
    cfg: PPOParams,
    env: BatchEnv,
    key: jax.Array,
    *,
    network,
    seeds: int = 1,
    first_seed: int = 0,
    vmap_seeds: bool = True,
    on_chunk: Callable[[int, PPOPlan, dict[str, float], PPOState], bool | None] | None = None,
    stage: str = "agent",
    behaviour=None,
) -> TrainedAgent:
    """Train PPO on ``env``; ``on_chunk(i, plan, summary, state)`` runs on the host between
    chunks and may return True to stop training there.

    ``seeds > 1`` trains that many independent agents (own init, own env and sampler
    states; the env's weights are shared, not copied per seed): vmapped in one program,
    or with ``vmap_seeds=False`` one after another through the single-seed program, chunk
    by chunk, so ``on_chunk`` sees the same stacked state either way. ``first_seed`` picks
    where in the seed sequence they start (``seed_keys``). ``stage`` names the
    pipeline stage in errors (NaN from the env, a non-finite loss). ``behaviour``: the
    dataset's rows (``DeviceRows`` with horizon ``cfg.num_steps``) when ``cfg.bc_coef`` is set.
    """
    if getattr(cfg, "bc_coef", 0.0) and behaviour is None:
        raise PowerkitError(f"{stage}: agent.params.bc_coef regularises towards a dataset's actions, "
                            "but this agent was given no dataset")
    plan = plan_ppo(cfg)
    init, update = make_ppo(cfg, env, network)
    chunk = make_chunk(update, plan.updates_per_chunk)
    env_params = env.params
    keys = seed_keys(key, seeds, first_seed)
    init, chunk = seed_programs(init, chunk, seeds, vmap_seeds, shared_args=2)
    state = init(keys, env_params, behaviour)
    history = []
    for i in range(plan.num_chunks):
        state, metrics = chunk(state, env_params, behaviour)
        metrics = jax.device_get(metrics)
        summary = summarise_chunk(metrics) if seeds == 1 else summarise_seeds(metrics, seeds)
        summary["env_steps"] = (i + 1) * plan.updates_per_chunk * plan.steps_per_update
        if np.sum(summary.get("env/nonfinite_steps", 0)):
            raise PowerkitError(
                f"{stage}: the env returned NaN or inf (an observation or a reward) on "
                f"{int(np.sum(summary['env/nonfinite_steps']))} steps of the chunk ending at env step "
                f"{summary['env_steps']}: the physics blew up or the env is broken (Brax: try another "
                "env.params.backend). Stages that finished before this one are kept; run again to resume.")
        if not np.isfinite(summary["loss/total"]):
            raise PowerkitError(
                f"{stage}: PPO loss became {summary['loss/total']} after {summary['env_steps']} env steps; "
                "try a lower agent.params.lr or max_grad_norm"
            )
        history.append(summary)
        if on_chunk is not None and on_chunk(i, plan, summary, state):
            break
    return TrainedAgent(ActorCriticPolicy(network), state.params, history, seeds)
