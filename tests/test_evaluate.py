"""The real-env evaluation: greedy and sampled returns reported apart, on the same starts."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from powerkit.agents.policy import TrainedAgent
from powerkit.evaluate.params import RealEnvEvalParams
from powerkit.evaluate.real_env import evaluate_real_env


class BalancerOrCoin:
    """Greedy: a pole-balancing controller (CartPole lasts to its 500-step limit); sampled:
    a fair coin. A trained policy's mode and samples can differ this much."""

    def initial_carry(self, n):
        return jnp.zeros((n, 0))

    def act(self, params, carry, obs, key, deterministic):
        if deterministic:
            return (obs[:, 2] + 0.5 * obs[:, 3] > 0).astype(jnp.int32), carry
        return jax.random.randint(key, (obs.shape[0],), 0, 2), carry


class Ctx:
    def __init__(self, env):
        self.env, self.key = env, jax.random.PRNGKey(0)


def test_greedy_and_sampled_returns_are_reported_apart(cartpole_env):
    """``return_*`` is the greedy policy's, ``*_sampled`` the sampled one's, each aggregated
    over seeds; a policy whose mode balances and whose samples do not shows both."""
    agent = TrainedAgent(BalancerOrCoin(), None)
    ev = evaluate_real_env(RealEnvEvalParams(episodes=16), Ctx(cartpole_env), agent)
    assert ev["return_mean"] > 400 and ev["return_mean_sampled"] < 60, ev
    assert ev["aggregate"]["iqm"]["point"] > 400 > 60 > ev["aggregate_sampled"]["iqm"]["point"]
    assert np.asarray(ev["returns_sampled"]).shape == (1, 16)
    # A coin and the random policy are the same kind of play: close returns on the same starts.
    assert abs(ev["return_mean_sampled"] - ev["random_return_mean"]) < 15
    # CartPole measures no forward velocity and its actions are discrete: no zero-action reference.
    assert "forward_velocity_mean" not in ev and "zero_action_return_mean" not in ev
    # With deterministic: false the plain fields are the sampled evaluation too.
    sampled = evaluate_real_env(RealEnvEvalParams(episodes=16, deterministic=False), Ctx(cartpole_env), agent)
    assert sampled["return_mean"] == sampled["return_mean_sampled"] == ev["return_mean_sampled"]


def test_episodes_stop_at_the_last_episodes_end_with_the_fixed_length_loops_results(cartpole_env):
    """``run_episodes`` stops once every episode has ended (a coin-flipping CartPole falls in
    tens of its 500 steps), with the returns and lengths a loop over all 500 steps gives."""
    from powerkit.evaluate.episodes import run_episodes

    env, policy, episodes, key = cartpole_env, BalancerOrCoin(), 8, jax.random.PRNGKey(3)
    calls = []

    def counted_step(keys, state, action):
        jax.debug.callback(lambda: calls.append(1))
        return jax.vmap(env.step)(keys, state, action)

    returns, lengths, _ = jax.jit(lambda k: run_episodes(jax.vmap(env.reset), counted_step, env.action_spec,
                                                      env.max_steps, policy, None, k, episodes, False))(key)

    def fixed_length(key):  # every env steps max_steps times, ended episodes masked
        k_reset, k_run = jax.random.split(key)
        obs, state = jax.vmap(env.reset)(jax.random.split(k_reset, episodes))

        def body(c, k):
            obs, state, alive, ret, length = c
            k_act, k_env = jax.random.split(k)
            action, _ = policy.act(None, None, obs, k_act, False)
            obs, state, reward, terminated, truncated, _ = jax.vmap(env.step)(
                jax.random.split(k_env, episodes), state, env.action_spec.to_env(action))
            return (obs, state, alive * (1.0 - (terminated | truncated)), ret + reward * alive, length + alive), None

        init = (obs, state, jnp.ones(episodes), jnp.zeros(episodes), jnp.zeros(episodes))
        return jax.lax.scan(body, init, jax.random.split(k_run, env.max_steps))[0][3:]

    ref_returns, ref_lengths = jax.jit(fixed_length)(key)
    np.testing.assert_array_equal(returns, ref_returns)
    np.testing.assert_array_equal(lengths, ref_lengths)
    assert len(calls) == int(np.max(lengths)) < env.max_steps


class LinearPolicy:
    """Push right where ``obs @ w > 0`` (greedy) or with probability ``sigmoid(obs @ w)``;
    its carry counts steps (a stand-in for a GRU's hidden state, per seed and env)."""

    def initial_carry(self, n):
        return jnp.zeros((n, 1))

    def act(self, w, carry, obs, key, deterministic):
        logit = obs @ w
        action = (logit > 0) if deterministic else jax.random.bernoulli(key, jax.nn.sigmoid(logit))
        return action.astype(jnp.int32), carry + 1


def test_one_program_plays_each_policy_as_it_plays_alone(cartpole_env):
    """``play_together`` (the evaluation's one compiled program: seeded agents greedy and
    sampling, and the random policy, each on its own block of envs) gives every policy the
    episodes its own program gives it, on the same start states."""
    from powerkit.agents.policy import RandomPolicy
    from powerkit.evaluate.real_env import make_real_env_evaluator, play_together

    env, policy, episodes, key = cartpole_env, LinearPolicy(), 8, jax.random.PRNGKey(5)
    w = jnp.array([[0.0, 0.3, 1.0, 0.5], [0.0, 0.0, -1.0, 0.0]])  # two seeds: a balancer, a pusher
    played = play_together(env, {"greedy": (policy, w, True, 2), "sampled": (policy, w, False, 2),
                                 "one seed": (policy, w[0], True, 1),
                                 "random": (RandomPolicy(env.action_spec), None, False, None)}, episodes, key)
    alone = {"greedy": make_real_env_evaluator(env, policy, episodes, True, 2)(w, key),
             "sampled": make_real_env_evaluator(env, policy, episodes, False, 2)(w, key),
             "one seed": make_real_env_evaluator(env, policy, episodes, True, 1)(w[0], key),
             "random": make_real_env_evaluator(env, RandomPolicy(env.action_spec), episodes, False, 1)(None, key)}
    for name, ref in alone.items():
        np.testing.assert_array_equal(played[name].returns, ref.returns, err_msg=name)
        np.testing.assert_array_equal(played[name].lengths, ref.lengths, err_msg=name)
    # The blocks really differ: the balancer outlasts the pusher, greedy and sampled differ.
    greedy = played["greedy"].returns
    assert greedy.shape == (2, episodes) and greedy[0].mean() > 2 * greedy[1].mean()
    assert not np.array_equal(greedy, played["sampled"].returns)


def test_recording_an_episode_keeps_its_frames_not_every_steps_batch():
    """``host_env_episodes(record=True)`` keeps the first episode's newest frames; a slice of a
    step's observations would be a view holding every env's stack alive until that episode
    ends (the 14 GB peak of a pixel cheetah evaluation). A host env that counts how many of the
    observation batches it returned are still alive sees at most a few at once."""
    import weakref

    from powerkit.agents.policy import ZeroActionPolicy
    from powerkit.envs.spaces import ActionSpec
    from powerkit.evaluate.episodes import host_env_episodes

    class HostEnv:
        action_spec = ActionSpec(False, 1, (-1.0,), (1.0,))
        max_steps = 30

        def __init__(self):
            self.returned, self.most_alive, self.t = [], 0, 0

        def _obs(self, n):
            obs = np.full((n, 4, 4, 6), self.t, np.uint8)
            self.returned.append(weakref.ref(obs))
            self.most_alive = max(self.most_alive, sum(r() is not None for r in self.returned))
            return obs

        def host_reset(self, keys):
            return self._obs(len(keys)), None

        def host_step(self, keys, state, action):
            self.t += 1
            n = len(keys)
            done = np.full(n, self.t == self.max_steps)
            return self._obs(n), None, np.ones(n), done, np.zeros(n, bool), {}

    env = HostEnv()
    result, frames = host_env_episodes(env, ZeroActionPolicy(env.action_spec), None, jax.random.PRNGKey(0), 8,
                                       True, record=True)
    assert frames.shape == (31, 4, 4, 3) and frames[-1, 0, 0, 0] == 30  # every step's newest frame
    np.testing.assert_array_equal(result.returns, np.full((1, 8), 30.0))
    assert env.most_alive <= 3, f"{env.most_alive} observation batches alive at once"
