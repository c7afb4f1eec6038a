"""PPO's core, unit by unit: GAE and returns-to-go with time limits (truncation is not
termination), the loss terms' effects (ratio clip, value clip, entropy bonus), the
recurrent minibatches' hidden states, the learning-rate schedule, and the bootstrapped
value at a time limit end to end.

Most tests drive ``make_ppo`` against a tiny fake ``BatchEnv`` (deterministic, no physics)
whose episodes always end by a time limit: a compile of its programs takes seconds."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from powerkit.agents.ppo.batch_env import BatchStep, GymnaxBatchEnv
from powerkit.agents.ppo.networks import FeedForwardActorCritic, build_network
from powerkit.agents.ppo.params import PPOParams, RecurrentPPOParams
from powerkit.agents.ppo.train import (
    gae_advantages,
    make_ppo,
    plan_ppo,
    returns_to_go,
    train_ppo,
)
from powerkit.envs.spaces import ActionSpec, ObsScale
from powerkit.errors import PowerkitError

# ---------------------------------------------------------------------------------------
# GAE and returns-to-go, against a plain numpy reading of their definitions


def reference_gae(reward, value, done, last_value, gamma, lam, continues, final_value):
    """GAE by its definition, one env and one step at a time: at ``done`` the TD error
    bootstraps from ``final_value`` (V(s') at a time limit, 0 at a termination) and the
    λ-sum stops; ``continues[t] = 0`` stops the λ-sum but keeps V(s_{t+1})."""
    T, N = reward.shape
    adv = np.zeros((T, N))
    for n in range(N):
        following = 0.0
        for t in reversed(range(T)):
            v_next = value[t + 1, n] if t + 1 < T else last_value[n]
            if done[t, n]:
                bootstrap, carried = final_value[t, n], 0.0
            else:
                bootstrap, carried = v_next, following * continues[t, n]
            adv[t, n] = reward[t, n] + gamma * bootstrap - value[t, n] + gamma * lam * carried
            following = adv[t, n]
    return adv


def reference_returns(reward, value, done, last_value, gamma, continues, final_value):
    T, N = reward.shape
    ret = np.zeros((T, N))
    for n in range(N):
        following = last_value[n]
        for t in reversed(range(T)):
            v_next = value[t + 1, n] if t + 1 < T else last_value[n]
            if done[t, n]:
                rest = final_value[t, n]
            else:
                rest = following if continues[t, n] else v_next
            ret[t, n] = reward[t, n] + gamma * rest
            following = ret[t, n]
    return ret


# [T=4, N=2]. Env 0: a time limit cuts its episode at t=1 (done, V(final_obs) = 4).
# Env 1: its episode terminates at t=2 (done, nothing to bootstrap).
GAMMA, LAM = 0.9, 0.8
REWARD = np.array([[1.0, 0.5], [1.0, 1.0], [1.0, -1.0], [1.0, 2.0]])
VALUE = np.array([[0.5, 1.0], [1.0, 2.0], [2.0, 0.5], [1.5, 1.0]])
DONE = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
FINAL_VALUE = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
LAST_VALUE = np.array([3.0, -1.0])


def _gae(continues=None, final_value=FINAL_VALUE):
    adv, targets = gae_advantages(jnp.asarray(REWARD), jnp.asarray(VALUE), jnp.asarray(DONE), jnp.asarray(LAST_VALUE),
                                  GAMMA, LAM, None if continues is None else jnp.asarray(continues),
                                  None if final_value is None else jnp.asarray(final_value))
    return np.asarray(adv), np.asarray(targets)


def test_gae_bootstraps_a_truncated_episode_from_its_final_value():
    """Guards the time-limit rule: at a truncation the TD error is r + γ·V(final_obs) − V
    (not r − V), the λ-sum still stops there, and a termination bootstraps nothing."""
    adv, targets = _gae()
    # Env 0 by hand (γλ = 0.72):
    #   t=3: 1 + 0.9·3 − 1.5 = 2.2                 t=2: 1 + 0.9·1.5 − 2 + 0.72·2.2 = 1.934
    #   t=1 (truncated): 1 + 0.9·4 − 1 = 3.6       t=0: 1 + 0.9·1 − 0.5 + 0.72·3.6 = 3.992
    np.testing.assert_allclose(adv[:, 0], [3.992, 3.6, 1.934, 2.2], rtol=1e-6)
    # Env 1 by hand: t=3: 2 + 0.9·(−1) − 1 = 0.1;  t=2 (terminated): −1 − 0.5 = −1.5
    #   t=1: 1 + 0.9·0.5 − 2 + 0.72·(−1.5) = −1.63;  t=0: 0.5 + 0.9·2 − 1 + 0.72·(−1.63) = 0.1264
    np.testing.assert_allclose(adv[:, 1], [0.1264, -1.63, -1.5, 0.1], rtol=1e-5)
    np.testing.assert_allclose(adv, reference_gae(REWARD, VALUE, DONE, LAST_VALUE, GAMMA, LAM,
                                                  np.ones_like(VALUE), FINAL_VALUE), rtol=1e-6)
    np.testing.assert_allclose(targets, adv + VALUE, rtol=1e-6)

    # The old rule (a time limit treated as a termination) differs exactly in the truncated
    # episode: the cut step and, through the λ-sum, the steps before it.
    old, _ = _gae(final_value=None)
    np.testing.assert_allclose(old[:, 0], [1.4, 0.0, 1.934, 2.2], rtol=1e-6)
    assert not np.allclose(old[:2, 0], adv[:2, 0])
    np.testing.assert_allclose(old[2:, 0], adv[2:, 0])  # the next episode is untouched
    np.testing.assert_allclose(old[:, 1], adv[:, 1])  # so is the env without a time limit


def test_gae_continues_cut_stops_the_lambda_sum_but_keeps_the_bootstrap():
    """Guards ``continues``: a cut at a step that is not done stops the λ-sum after it
    while its TD error still bootstraps from V(s_{t+1}); elsewhere nothing changes."""
    continues = np.ones_like(VALUE)
    continues[0, 0] = 0.0  # env 0 changes level after t=0
    continues[2, 1] = 0.0  # at env 1's termination: a cut there changes nothing
    adv, _ = _gae(continues)
    # Env 0, t=0 alone: 1 + 0.9·V(s_1) − 0.5 = 1.4 (V(s_1) = 1 kept, the 0.72·3.6 dropped).
    np.testing.assert_allclose(adv[:, 0], [1.4, 3.6, 1.934, 2.2], rtol=1e-6)
    np.testing.assert_allclose(adv[:, 1], _gae()[0][:, 1], rtol=1e-6)
    np.testing.assert_allclose(adv, reference_gae(REWARD, VALUE, DONE, LAST_VALUE, GAMMA, LAM, continues, FINAL_VALUE),
                               rtol=1e-6)


def test_returns_to_go_bootstrap_at_time_limits_and_level_cuts():
    """Guards ``returns_to_go``: the return stops at an episode end, adding γ·V(final_obs)
    at a time limit (nothing at a termination), and at a level cut continues with γ·V(s_{t+1})."""
    continues = np.ones_like(VALUE)
    continues[1, 1] = 0.0  # env 1 changes level after t=1: its t=1 return is 1 + 0.9·0.5
    ret = np.asarray(returns_to_go(jnp.asarray(REWARD), jnp.asarray(VALUE), jnp.asarray(DONE), jnp.asarray(LAST_VALUE),
                                   GAMMA, jnp.asarray(continues), jnp.asarray(FINAL_VALUE)))
    # Env 0: t=3: 1 + 0.9·3 = 3.7; t=2: 1 + 0.9·3.7 = 4.33; t=1 (truncated): 1 + 0.9·4 = 4.6; t=0: 5.14.
    np.testing.assert_allclose(ret[:, 0], [5.14, 4.6, 4.33, 3.7], rtol=1e-6)
    # Env 1: t=3: 2 − 0.9 = 1.1; t=2 (terminated): −1; t=1 (cut): 1.45; t=0: 0.5 + 0.9·1.45 = 1.805.
    np.testing.assert_allclose(ret[:, 1], [1.805, 1.45, -1.0, 1.1], rtol=1e-6)
    np.testing.assert_allclose(ret, reference_returns(REWARD, VALUE, DONE, LAST_VALUE, GAMMA, continues, FINAL_VALUE),
                               rtol=1e-6)
    old = np.asarray(returns_to_go(jnp.asarray(REWARD), jnp.asarray(VALUE), jnp.asarray(DONE), jnp.asarray(LAST_VALUE),
                                   GAMMA, jnp.asarray(continues)))
    assert old[1, 0] == pytest.approx(1.0) and old[0, 0] == pytest.approx(1.9)  # the old rule: truncation = end


# ---------------------------------------------------------------------------------------
# A fake BatchEnv


class TimeLimitEnv:
    """``num_envs`` copies of a fake env whose episodes always end by a time limit after
    ``limit`` steps. The state is the step in the episode; ``obs_fn(t)`` the observation at
    step t, ``reward_fn(t, action)`` the reward. ``report_truncation=False`` reports those
    time limits as terminations instead (the old, wrong reading)."""

    params = None

    def __init__(self, num_envs, limit, obs_fn, reward_fn, action_spec, obs_dim, report_truncation=True):
        self.num_envs, self.limit = num_envs, limit
        self.obs_fn, self.reward_fn, self.report_truncation = obs_fn, reward_fn, report_truncation
        self.obs_shape = (obs_dim,)
        self.action_spec = action_spec
        self.obs_scale = ObsScale((0.0,) * obs_dim, (1.0,) * obs_dim)

    def reset(self, key, params=None):
        t = jnp.zeros(self.num_envs, jnp.int32)
        return self.obs_fn(t), t

    def step(self, key, state, action, params=None):
        t = state
        reward = self.reward_fn(t, action).astype(jnp.float32)
        reached = t + 1
        done = reached >= self.limit
        t_next = jnp.where(done, 0, reached)
        truncated = done if self.report_truncation else jnp.zeros_like(done)
        return BatchStep(self.obs_fn(t_next), t_next, reward, done, jnp.zeros(self.num_envs, jnp.int32),
                         truncated, self.obs_fn(reached))

    def on_rollout(self, state, rollout):
        return state, {}


DISCRETE = ActionSpec(discrete=True, size=2)
CONTINUOUS = ActionSpec(discrete=False, size=1, low=(-1.0,), high=(1.0,))


def constant_obs(t):
    return jnp.ones((t.shape[0], 1))


def alternating_obs(t):
    """States A (even steps) and B (odd steps), one-hot."""
    return jax.nn.one_hot(t % 2, 2)


def tiny_cfg(**kw) -> PPOParams:
    base = {"num_envs": 8, "num_steps": 16, "num_minibatches": 2, "update_epochs": 4, "total_timesteps": 8 * 16 * 40,
            "hidden_size": 16, "network": "mlp", "anneal_lr": False, "log_chunks": 1}
    return PPOParams(**{**base, **kw})


def run_updates(cfg, env, updates, seed=0):
    """``updates`` PPO updates from init; the network, the states before and after each
    update, and the updates' metrics."""
    network = build_network(cfg, env)
    init, update = make_ppo(cfg, env, network)
    update = jax.jit(update)
    states = [jax.jit(init)(jax.random.PRNGKey(seed), None)]
    metrics = []
    for _ in range(updates):
        state, m = update(states[-1], None)
        states.append(state)
        metrics.append(jax.device_get(m))
    return network, states, metrics


def values_of(network, params, obs):
    n = obs.shape[0]
    return np.asarray(network.apply(params, network.initial_hidden(n), (obs[None], jnp.zeros((1, n), bool)))[2][0])


def policy_of(network, params, obs):
    n = obs.shape[0]
    return network.apply(params, network.initial_hidden(n), (obs[None], jnp.zeros((1, n), bool)))[1]


# ---------------------------------------------------------------------------------------
# The loss terms, through what they do to one update


@pytest.fixture(scope="module")
def clip_runs():
    """One update on a bandit (action 0 pays 1) with a high learning rate and many epochs
    (32 optimiser steps), once with a tiny clip_eps and once with a huge one (both for the
    ratio and the value)."""
    env = TimeLimitEnv(8, 8, constant_obs, lambda t, a: (a == 0).astype(jnp.float32), DISCRETE, 1)
    out = {}
    for eps in (1e-3, 10.0):
        cfg = tiny_cfg(clip_eps=eps, lr=3e-3, update_epochs=16, ent_coef=0.0)
        out[eps] = run_updates(cfg, env, 1)
    return out


def test_ratio_clip_keeps_the_policy_near_the_rollout_policy(clip_runs):
    """Guards the ratio clip: with clip_eps tiny the policy stops moving once the ratio
    leaves [1 − ε, 1 + ε] (approx_kl stays tiny) however many epochs run; unclipped, the
    same epochs move it far."""
    kl = {eps: float(m[0]["loss/approx_kl"]) for eps, (_, _, m) in clip_runs.items()}
    obs = jnp.ones((1, 1))
    p0 = {eps: float(policy_of(net, s[0].params, obs).probs[0, 0, 0]) for eps, (net, s, _) in clip_runs.items()}
    p1 = {eps: float(policy_of(net, s[1].params, obs).probs[0, 0, 0]) for eps, (net, s, _) in clip_runs.items()}
    # Measured (seeds 0-2): 1e-5..2.5e-5 clipped (Adam's momentum carries it a little past
    # the clip), 0.20..0.24 unclipped.
    assert kl[1e-3] < 1e-4, kl
    assert kl[10.0] > 100 * kl[1e-3], kl
    assert abs(p1[1e-3] - p0[1e-3]) < 0.01, (p0, p1)
    assert p1[10.0] - p0[10.0] > 0.2, (p0, p1)  # the paying action gained a lot of probability


def test_value_clip_keeps_values_near_the_rollout_values(clip_runs):
    """Guards the value clip: the feed-forward critic has its own layers, so only the value
    loss moves V. With clip_eps tiny its gradient vanishes once V leaves V_old ± ε: V moves
    only by Adam's first steps (each already ≫ ε) and their momentum; with a huge clip the
    same optimiser steps carry it towards its targets, about 2 higher."""
    obs = jnp.ones((1, 1))
    moved = {eps: abs(float(values_of(net, s[1].params, obs)[0] - values_of(net, s[0].params, obs)[0]))
             for eps, (net, s, _) in clip_runs.items()}
    # Measured (seeds 0-2): 0.02..0.09 clipped, 2.0..2.3 unclipped.
    assert moved[1e-3] < 0.3, moved
    assert moved[10.0] > 1.0 and moved[10.0] > 5 * moved[1e-3], moved


def test_entropy_bonus_raises_entropy_and_without_it_a_bandit_lowers_it():
    """Guards the entropy term's sign: with a large ent_coef the Gaussian's entropy rises
    over updates (even though the reward −a² favours a narrow policy); with ent_coef=0 it falls."""
    env = TimeLimitEnv(8, 8, constant_obs, lambda t, a: -(a[:, 0] ** 2), CONTINUOUS, 1)
    entropy = {}
    for ent in (5.0, 0.0):
        cfg = tiny_cfg(ent_coef=ent, lr=3e-3, update_epochs=4)
        _, _, metrics = run_updates(cfg, env, 8)
        entropy[ent] = [float(m["loss/entropy"]) for m in metrics]
    # Starts at a unit Gaussian's 1.419; each update moves log_std ~ lr per optimiser step.
    assert entropy[5.0][-1] > entropy[5.0][0] + 0.05, entropy
    assert entropy[0.0][-1] < entropy[0.0][0] - 0.05, entropy


# ---------------------------------------------------------------------------------------
# A time limit end to end: V(final_obs) bootstraps the value targets


def test_time_limit_values_are_bootstrapped_not_zeroed():
    """Guards ``truncated``/``final_obs`` through the whole update: an endless A→B→A→B…
    chain (A pays 1, B 0, γ = 0.5) cut by a time limit after 3 steps (A, B, A; the limit
    reaches B). Bootstrapping from V(final_obs = B), the critic learns the chain's values
    V(A) = 4/3, V(B) = 2/3 (every TD error is then 0). Measured otherwise: read as a
    termination, V(A) = 1.126, V(B) = 0.503; with the end ignored (bootstrapping from the
    reset state A), V(A) = 1.59, V(B) = 0.87."""
    cfg = tiny_cfg(num_envs=4, num_steps=12, gamma=0.5, lr=1e-2, clip_eps=10.0, ent_coef=0.0, update_epochs=8)
    ab = jnp.eye(2)
    learned = {}
    for report in (True, False):
        env = TimeLimitEnv(4, 3, alternating_obs, lambda t, a: (t % 2 == 0).astype(jnp.float32), DISCRETE, 2,
                           report_truncation=report)
        network, states, _ = run_updates(cfg, env, 30)
        learned[report] = values_of(network, states[-1].params, ab)
    np.testing.assert_allclose(learned[True], [4 / 3, 2 / 3], atol=0.02, err_msg=str(learned))
    # The same env reporting its time limit as a termination: the targets differ, visibly.
    assert abs(learned[False][1] - 0.5) < 0.05 and learned[False][0] < 1.2, learned


def test_gymnax_batch_env_reports_time_limits_as_truncations_with_the_pre_reset_obs():
    """Guards ``GymnaxBatchEnv.step``: Pendulum never terminates, so its 200th step is a
    truncation (done and truncated) whose ``final_obs`` is the observation the step reached,
    not the reset one; CartPole falling over is a termination (done, not truncated)."""
    from powerkit.envs.gymnax_env import make_env
    from powerkit.envs.params import GymnaxEnvParams

    def play(env, action, steps):
        def body(carry, key):
            state = carry
            out = env.step(key, state, action, None)
            return out.state, (out.obs, out.done, out.truncated, out.final_obs)

        _, state = env.reset(jax.random.PRNGKey(0))
        return jax.device_get(jax.lax.scan(body, state, jax.random.split(jax.random.PRNGKey(1), steps))[1])

    pendulum = GymnaxBatchEnv(make_env(GymnaxEnvParams(env_id="Pendulum-v1")), 2)
    obs, done, truncated, final_obs = jax.jit(lambda: play(pendulum, jnp.zeros((2, 1)), 201))()
    assert done[199].all() and truncated[199].all() and not done[:199].any() and not done[200].any()
    np.testing.assert_array_equal(final_obs[:199], obs[:199])  # no reset: the same observation
    assert not np.allclose(final_obs[199], obs[199])  # obs is the next episode's first
    # The reached observation continues the episode: (cos θ, sin θ) moves little in one step.
    assert np.abs(final_obs[199, :, :2] - obs[198, :, :2]).max() < 0.5

    cartpole = GymnaxBatchEnv(make_env(GymnaxEnvParams()), 2)
    _, done, truncated, _ = jax.jit(lambda: play(cartpole, jnp.zeros(2, jnp.int32), 40))()
    assert done.any(axis=0).all() and not truncated.any()  # always pushing left: it falls


# ---------------------------------------------------------------------------------------
# Recurrent minibatches recompute the rollout's hidden states


def test_recurrent_ppo_with_zero_lr_recomputes_the_rollout_policy_exactly(cartpole_env):
    """Guards the recurrent minibatching: with lr = 0 nothing changes, so every minibatch's
    recomputed log-probs (from the rollout's initial hidden state and its reset flags) must
    equal the rollout's: approx_kl ≈ 0, across episode ends inside rollouts and between them.
    The policy head is scaled up so its output depends strongly on the hidden state: a
    hidden state that is off (a missed or misplaced reset) would show as a KL ≫ 1e-6."""
    cfg = RecurrentPPOParams(num_envs=8, num_steps=64, hidden_size=32, update_epochs=2, num_minibatches=4,
                             total_timesteps=8 * 64 * 4).model_copy(update={"lr": 0.0})
    env = GymnaxBatchEnv(cartpole_env, cfg.num_envs)
    network = build_network(cfg, env)
    init, update = make_ppo(cfg, env, network)
    state = jax.jit(init)(jax.random.PRNGKey(0), None)
    # The logits' kernel is the only [hidden, 2] leaf.
    params = jax.tree.map(lambda x: x * 300.0 if x.ndim == 2 and x.shape[1] == 2 else x, state.params)
    state = state._replace(params=params)

    # The probe is sensitive: the same observations with a reset in the middle or without it
    # (hidden states one missed reset apart) give policies KL ≫ 1e-6 apart.
    obs = jax.random.normal(jax.random.PRNGKey(1), (12, 8, 4))
    h0 = network.initial_hidden(8)
    resets = jnp.zeros((12, 8), bool).at[6].set(True)
    with_reset = network.apply(params, h0, (obs, resets))[1]
    without = network.apply(params, h0, (obs, jnp.zeros_like(resets)))[1]
    assert float(with_reset.kl_divergence(without)[6:].mean()) > 1e-3

    update = jax.jit(update)
    started_done = []
    for _ in range(4):
        started_done.append(bool(state.done.any()))
        state, m = update(state, None)
        assert int(m["episodes"]) > 8, m["episodes"]  # CartPole episodes end inside rollouts
        assert abs(float(m["loss/approx_kl"])) < 1e-6, m["loss/approx_kl"]
        assert abs(float(m["loss/actor"])) < 1e-5  # ratio 1: the actor loss is −mean(normalised adv) = 0
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(state.params)):
        np.testing.assert_array_equal(a, b)
    # Some rollout started right after an episode end (its first step resets the hidden state).
    assert any(started_done[1:]), started_done


# ---------------------------------------------------------------------------------------
# The learning-rate schedule


def _find(tree, cls):
    return [x for x in jax.tree.leaves(tree, is_leaf=lambda x: isinstance(x, cls)) if isinstance(x, cls)]


def test_annealed_lr_is_positive_through_the_last_step_and_counts_every_step(monkeypatch):
    """Guards the schedule: lr(count) = lr·(1 − count/total) with total the optimiser steps
    actually taken (updates rounded up to whole chunks × epochs × minibatches), so the last
    step (count = total − 1) still learns, lr/total > 0, none is negative, and the optimiser
    has counted exactly ``total`` steps at the end of training."""
    captured = []
    real_adam = optax.adam

    def spy(learning_rate, *args, **kwargs):
        captured.append(learning_rate)
        return real_adam(learning_rate, *args, **kwargs)

    monkeypatch.setattr(optax, "adam", spy)
    cfg = tiny_cfg(num_envs=4, num_steps=8, update_epochs=3, total_timesteps=4 * 8 * 5, log_chunks=2,
                   anneal_lr=True, lr=1e-3)
    plan = plan_ppo(cfg)
    total = plan.num_updates * cfg.update_epochs * cfg.num_minibatches
    assert plan.num_updates == 6 and total == 36  # 5 updates asked, rounded up to 2 chunks of 3
    env = TimeLimitEnv(4, 3, alternating_obs, lambda t, a: (a == 0).astype(jnp.float32), DISCRETE, 2)
    last = {}
    train_ppo(cfg, env, jax.random.PRNGKey(0), network=build_network(cfg, env),
              on_chunk=lambda i, plan, summary, state: last.update(state=state))

    (schedule,) = captured
    assert callable(schedule)
    lrs = np.array([float(schedule(jnp.asarray(c))) for c in range(total + 1)])
    assert lrs[0] == pytest.approx(cfg.lr)
    assert lrs[total - 1] == pytest.approx(cfg.lr / total) and lrs[total - 1] > 0
    assert (lrs[:total] > 0).all() and (np.diff(lrs) < 0).all()
    assert lrs[total] == pytest.approx(0.0, abs=1e-12)  # the step after the last is never taken
    (sched_state,) = _find(last["state"].opt_state, optax.ScaleByScheduleState)
    (adam_state,) = _find(last["state"].opt_state, optax.ScaleByAdamState)
    assert int(sched_state.count) == total and int(adam_state.count) == total
    assert int(last["state"].updates_done) == plan.num_updates

    captured.clear()
    make_ppo(cfg.model_copy(update={"anneal_lr": False}), env, FeedForwardActorCritic(DISCRETE, 8))
    assert captured == [cfg.lr]  # without annealing: the constant rate


# ---------------------------------------------------------------------------------------
# The GRU: nn.GRUCell's parameters and math, with its matmuls joined


def test_scanned_gru_is_flax_grucell_scanned():
    """Our ScannedGRU (gates joined into one input and one recurrent matmul) has the same
    parameter tree and initial values as ``nn.GRUCell`` under ``nn.scan`` for the same key,
    and the same outputs and gradients, resets included."""
    import functools

    import flax.linen as nn

    from powerkit.agents.ppo.networks import ScannedGRU

    class FlaxScannedGRU(nn.Module):
        hidden_size: int

        @functools.partial(nn.scan, variable_broadcast="params", in_axes=0, out_axes=0,
                           split_rngs={"params": False})
        @nn.compact
        def __call__(self, carry, inputs):
            x, resets = inputs
            carry = jnp.where(resets[:, None], jnp.zeros_like(carry), carry)
            return nn.GRUCell(features=self.hidden_size)(carry, x)

    T, B, D, H = 12, 3, 5, 8
    x = jax.random.normal(jax.random.PRNGKey(1), (T, B, D))
    resets = jnp.zeros((T, B), bool).at[4, 0].set(True).at[7, 2].set(True)
    h0 = jax.random.normal(jax.random.PRNGKey(2), (B, H))
    ours, flax_gru = ScannedGRU(H), FlaxScannedGRU(H)
    params = ours.init(jax.random.PRNGKey(0), h0, (x, resets))
    flax_params = flax_gru.init(jax.random.PRNGKey(0), h0, (x, resets))
    assert jax.tree.structure(params) == jax.tree.structure(flax_params)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(flax_params)):
        np.testing.assert_array_equal(a, b)
    # Random (not initial) weights, so every gate and bias matters.
    leaves, tree = jax.tree.flatten(params)
    params = jax.tree.unflatten(tree, [jax.random.normal(jax.random.PRNGKey(10 + i), l.shape)
                                       for i, l in enumerate(leaves)])

    def loss(module, p):
        h, y = module.apply(p, h0, (x, resets))
        return jnp.sum(y ** 2) + jnp.sum(jnp.sin(h))

    (h, y), (h_ref, y_ref) = ours.apply(params, h0, (x, resets)), flax_gru.apply(params, h0, (x, resets))
    np.testing.assert_allclose(y, y_ref, atol=1e-5)
    np.testing.assert_allclose(h, h_ref, atol=1e-5)
    grads, ref = jax.grad(lambda p: loss(ours, p))(params), jax.grad(lambda p: loss(flax_gru, p))(params)
    for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(ref)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_gru_scan_backward_equals_autodiff_and_vmaps():
    """The hand-written backward pass of the GRU recurrence gives autodiff's gradients for
    every input (resets zero the carry and its gradient), one seed or vmapped over seeds."""
    from powerkit.agents.ppo.gru import gru_scan, gru_scan_reference

    T, B, H = 9, 4, 6
    keys = jax.random.split(jax.random.PRNGKey(3), 5)
    x_gates = jax.random.normal(keys[0], (T, B, 3 * H))
    h0 = jax.random.normal(keys[1], (B, H))
    resets = jnp.zeros((T, B), bool).at[0, 1].set(True).at[5, 3].set(True).at[5, 0].set(True)
    w_hidden = jax.random.normal(keys[2], (H, 3 * H)) / np.sqrt(H)
    b_hn = jax.random.normal(keys[3], (H,))
    weights = jax.random.normal(keys[4], (T, B, H))

    def loss(scan):
        def value(x_gates, h0, w_hidden, b_hn):
            h_last, hs = scan(x_gates, h0, resets, w_hidden, b_hn)
            return jnp.sum(weights * hs) + jnp.sum(jnp.cos(h_last))
        return jax.value_and_grad(value, argnums=(0, 1, 2, 3))

    (v, grads), (v_ref, ref) = loss(gru_scan)(x_gates, h0, w_hidden, b_hn), loss(gru_scan_reference)(
        x_gates, h0, w_hidden, b_hn)
    np.testing.assert_allclose(v, v_ref, rtol=1e-6)
    for g, g_ref in zip(grads, ref):
        np.testing.assert_allclose(g, g_ref, rtol=1e-5, atol=1e-5)
    assert float(jnp.abs(grads[1][1]).max()) == 0.0  # env 1's carry is reset at step 0

    seeds = jnp.stack([w_hidden, 0.5 * w_hidden])
    vmapped = jax.vmap(lambda w: loss(gru_scan)(x_gates, h0, w, b_hn)[1][2])(seeds)
    for s in range(2):
        np.testing.assert_allclose(vmapped[s], loss(gru_scan_reference)(x_gates, h0, seeds[s], b_hn)[1][2],
                                   rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------------------------------
# Behaviour regularisation: the dataset's actions, on windows of its episodes


def alternating_dataset(episodes: int, length: int, action_at_a: float, reward=None):
    """Episodes A, B, A, B, … (``alternating_obs``'s states) whose actions are
    ``+action_at_a`` in A and ``−action_at_a`` in B (one sign per episode when it is an
    array), with a per-step ``reward`` per episode (default 0): the frames chained as a
    curated dataset's are, so windows of rows follow each episode."""
    from powerkit.data.transitions import Transitions

    steps = np.arange(length + 1)
    frames = np.concatenate([np.eye(2, dtype=np.float32)[steps % 2]] * episodes)
    first = np.arange(episodes) * (length + 1)
    obs_index = (first[:, None] + np.arange(length)).ravel()
    in_a = (obs_index - np.repeat(first, length)) % 2 == 0
    at_a = np.repeat(np.broadcast_to(action_at_a, episodes), length)
    return Transitions(
        frames=frames, obs_index=obs_index, next_index=obs_index + 1,
        action=np.where(in_a, at_a, -at_a).astype(np.float32)[:, None],
        reward=np.repeat(np.zeros(episodes) if reward is None else reward, length).astype(np.float32),
        terminated=np.zeros(len(obs_index), bool),
        timeout=np.tile(np.arange(length) == length - 1, episodes),
        episode_id=np.repeat(np.arange(episodes), length), start_index=first)


def test_behaviour_term_pulls_the_recurrent_policy_to_the_datas_actions_state_by_state():
    """Guards ``bc_coef``: the env pays −a² (PPO alone keeps the Gaussian's mean near 0);
    the dataset acts +0.6 in A and −0.6 in B. With a strong behaviour term the GRU policy,
    run from a reset over A, B, A, B, moves its means to the data's sign in each state and
    the logged negative log-likelihood falls; without it the means stay near 0."""
    from powerkit.worldmodels.train import DeviceRows

    env = TimeLimitEnv(8, 8, alternating_obs, lambda t, a: -(a[:, 0] ** 2), CONTINUOUS, 2)
    data = DeviceRows.of(alternating_dataset(6, 10, 0.6), horizon=16)
    obs = alternating_obs(jnp.arange(8))[:, None]  # [T, 1, 2]
    means, nll = {}, {}
    for coef in (3.0, 0.0):
        cfg = RecurrentPPOParams(num_envs=8, num_steps=16, num_minibatches=2, update_epochs=4, hidden_size=16,
                                 lr=3e-3, anneal_lr=False, ent_coef=0.0, bc_coef=coef, total_timesteps=8 * 16 * 12,
                                 log_chunks=4)
        network = build_network(cfg, env)
        trained = train_ppo(cfg, env, jax.random.PRNGKey(0), network=network, behaviour=data if coef else None)
        pi = network.apply(trained.params, network.initial_hidden(1), (obs, jnp.zeros((8, 1), bool).at[0].set(True)))[1]
        means[coef] = np.asarray(pi.mean())[:, 0, 0]
        nll[coef] = [h.get("loss/behaviour_nll") for h in trained.history]
    # Measured (seed 0): means +0.56..0.65 in A, −0.48..−0.50 in B with the term, 0.03..0.06
    # without; its NLL 1.03 -> 0.68 over the four chunks.
    assert (means[3.0][0::2] > 0.3).all() and (means[3.0][1::2] < -0.3).all(), means
    assert np.abs(means[0.0]).max() < 0.2, means
    assert nll[0.0][-1] is None and nll[3.0][-1] < nll[3.0][0] - 0.2, nll


def test_behaviour_term_needs_a_dataset():
    """Guards the two ways to ask for it without data: the online PPO's params refuse the
    key, and ``train_ppo`` without ``behaviour`` names the stage."""
    from pydantic import ValidationError

    from powerkit.agents.ppo.params import OnlinePPOParams

    with pytest.raises(ValidationError, match="online PPO has no dataset"):
        OnlinePPOParams(bc_coef=0.1)
    env = TimeLimitEnv(8, 8, constant_obs, lambda t, a: -(a[:, 0] ** 2), CONTINUOUS, 1)
    cfg = RecurrentPPOParams(num_envs=8, num_steps=8, hidden_size=8, bc_coef=0.1, total_timesteps=64)
    with pytest.raises(PowerkitError, match="agent: agent.params.bc_coef .* no dataset"):
        train_ppo(cfg, env, jax.random.PRNGKey(0), network=build_network(cfg, env))


def test_the_agent_imitates_only_the_best_episodes_with_bc_episodes():
    """Guards ``bc_episodes`` through the agent: half the dataset's episodes act +0.6 in A
    and pay 1 a step, half act the opposite and pay 0; imitating the best half, the policy
    takes the paying episodes' signs (all episodes together would average to 0)."""
    from types import SimpleNamespace

    from powerkit.agents.base import AgentInputs
    from powerkit.agents.ppo.agent import PPOAgent

    env = TimeLimitEnv(8, 8, alternating_obs, lambda t, a: -(a[:, 0] ** 2), CONTINUOUS, 2)
    signs = np.tile([0.6, -0.6], 4)
    data = alternating_dataset(8, 10, signs, reward=(signs > 0).astype(float))
    cfg = RecurrentPPOParams(num_envs=8, num_steps=16, num_minibatches=2, update_epochs=4, hidden_size=16,
                             lr=3e-3, anneal_lr=False, ent_coef=0.0, bc_coef=3.0, bc_episodes=0.5,
                             total_timesteps=8 * 16 * 12, log_chunks=2)
    ctx = SimpleNamespace(key=jax.random.PRNGKey(0), seeds=1, first_seed=0, vmap_seeds=False, agent_monitor=None,
                          progress_callback=lambda stage, total: lambda i, summary, step=None: None)
    trained = PPOAgent(cfg).train(ctx, AgentInputs(env=env, dataset=data, batch_env=lambda n: env))
    network = build_network(cfg, env)
    obs = alternating_obs(jnp.arange(8))[:, None]
    pi = network.apply(trained.params, network.initial_hidden(1), (obs, jnp.zeros((8, 1), bool).at[0].set(True)))[1]
    means = np.asarray(pi.mean())[:, 0, 0]
    assert (means[0::2] > 0.3).all() and (means[1::2] < -0.3).all(), means


def test_behaviour_cloning_on_the_best_episodes_takes_their_actions():
    """Guards the bc agent's ``bc_episodes`` ('%BC', the reference for the behaviour term):
    on the dataset above, cloning the best half takes the paying episodes' signs; cloning
    every episode averages them to about 0."""
    from types import SimpleNamespace

    from powerkit.agents.base import AgentInputs
    from powerkit.agents.bc.agent import BCAgent
    from powerkit.agents.bc.params import BCParams

    env = TimeLimitEnv(8, 8, alternating_obs, lambda t, a: -(a[:, 0] ** 2), CONTINUOUS, 2)
    signs = np.tile([0.6, -0.6], 4)
    data = alternating_dataset(8, 10, signs, reward=(signs > 0).astype(float))
    ctx = SimpleNamespace(key=jax.random.PRNGKey(0), seeds=1, first_seed=0, vmap_seeds=False, agent_monitor=None,
                          progress_callback=lambda stage, total: lambda i, summary, step=None: None)
    means = {}
    for fraction in (0.5, 1.0):
        agent = BCAgent(BCParams(epochs=100, batch_size=16, hidden_size=16, bc_episodes=fraction, log_chunks=1))
        trained = agent.train(ctx, AgentInputs(env=env, dataset=data))
        means[fraction] = np.asarray(policy_of(agent.network(env), trained.params, jnp.eye(2)).mean())[0, :, 0]
    # Measured: +0.600 / −0.600 on the best half; +0.001 / −0.000 on every episode.
    assert means[0.5][0] > 0.4 and means[0.5][1] < -0.4, means
    assert np.abs(means[1.0]).max() < 0.2, means
