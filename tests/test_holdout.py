import numpy as np

from powerkit.evaluate.holdout import EarlyStopping
from powerkit.manifest import EarlyStoppingSpec


def test_lcb_prefers_agreement_across_holdout_members():
    stop = EarlyStopping(EarlyStoppingSpec(watch="holdout_lcb"))
    stop.observe(100, np.array([200.0, 210.0]))  # lcb 200
    stop.observe(200, np.array([100.0, 500.0]))  # mean 300 but std 200: lcb 100
    assert stop.best_step == 100
    mean_only = EarlyStopping(EarlyStoppingSpec(watch="holdout_mean"))
    mean_only.observe(100, np.array([200.0, 210.0]))
    mean_only.observe(200, np.array([100.0, 500.0]))
    assert mean_only.best_step == 200


def test_patience_stops_after_intervals_without_improvement():
    stop = EarlyStopping(EarlyStoppingSpec(watch="holdout_mean", patience=2))
    assert not stop.observe(1, np.array([10.0]))
    assert not stop.observe(2, np.array([20.0]))
    assert not stop.observe(3, np.array([15.0]))
    assert stop.observe(4, np.array([19.0]))
    assert stop.best_step == 2 and "stopped after 2 intervals" in stop.reason
    no_patience = EarlyStopping(EarlyStoppingSpec())
    assert not any(no_patience.observe(i, np.array([10.0 - i])) for i in range(5))
    assert no_patience.best_step == 0 and "trained to the end" in no_patience.reason


class AlwaysLeft:
    """A ``Policy`` that always pushes left (no carry)."""

    def initial_carry(self, n):
        import jax.numpy as jnp

        return jnp.zeros((n, 0))

    def act(self, params, carry, obs, key, deterministic):
        import jax.numpy as jnp

        return jnp.zeros(obs.shape[0], jnp.int32), carry


def test_holdout_rollout_returns_are_each_members_own_episode_returns():
    """Two synthetic hold-out members: one keeps the pole up (every step until the time
    limit earns reward 1), one knocks it over on the first step (return 1). The evaluator
    must return each member's own return, not a mix."""
    import jax
    import jax.numpy as jnp

    from powerkit.envs.spaces import ActionSpec
    from powerkit.envs.termination import cartpole_terminated
    from powerkit.evaluate.episodes import run_episodes
    from powerkit.evaluate.holdout import make_holdout_evaluator
    from powerkit.worldmodels.env import WorldModelEnv, WorldModelEnvParams
    from powerkit.worldmodels.mlp import MLPMember, MLPParams, Normalizer, init_layers

    member = MLPMember((4,), ActionSpec(discrete=True, size=2), (8,), "relu")
    layers = jax.vmap(lambda k: init_layers(member, k))(jax.random.split(jax.random.PRNGKey(0), 2))
    # Output = the last bias alone; targets are (Δobs, reward) = mean + std * output.
    layers[-1] = {"w": jnp.zeros_like(layers[-1]["w"]),
                  "b": jnp.array([[0.0, 0, 0, 0, 0], [10.0, 10, 10, 10, 0]])}
    # Every leaf is stacked per member, the normalisers too (copied).
    params = MLPParams(layers, Normalizer(jnp.zeros((2, 4)), jnp.ones((2, 4))),
                       Normalizer(jnp.tile(jnp.array([0.0, 0, 0, 0, 1]), (2, 1)), jnp.ones((2, 5))))
    start = jnp.zeros((4, 4))
    env = WorldModelEnv(member, WorldModelEnvParams(params, start), cartpole_terminated, 20, None, None)
    policy = AlwaysLeft()

    returns = np.asarray(make_holdout_evaluator(env, policy, 3)(None, jax.random.PRNGKey(0)))
    assert returns.shape == (2,)  # one mean return per hold-out member
    np.testing.assert_allclose(returns[0], 20.0)  # alive until the 20-step limit
    np.testing.assert_allclose(returns[1], 1.0)  # x jumps to 10 > 2.4: over after one step
    # Every single episode, not only the means: member m's episodes are m's own.
    for m, expected in [(0, 20.0), (1, 1.0)]:
        reset = jax.vmap(lambda k: env.reset_to_member(k, m))
        episode_returns, lengths = run_episodes(reset, jax.vmap(env.step), env.action_spec, env.max_steps, policy,
                                                None, jax.random.PRNGKey(m), 3, True)
        np.testing.assert_allclose(episode_returns, expected)
        np.testing.assert_allclose(lengths, expected)
    stop = EarlyStopping(EarlyStoppingSpec(watch="holdout_lcb"))
    stop.observe(1, returns)
    assert stop.curve[0]["mean"] == 10.5 and stop.curve[0]["std"] == 9.5
