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


def test_holdout_rollout_returns_are_each_members_own_episode_returns():
    """Two synthetic hold-out members: one keeps the pole up (every step until the time
    limit earns reward 1), one knocks it over on the first step (return 1). The evaluator
    must return each member's own return, not a mix."""
    import jax
    import jax.numpy as jnp

    from powerkit.envs.spaces import ActionSpec
    from powerkit.envs.termination import cartpole_terminated
    from powerkit.evaluate.holdout import model_episodes
    from powerkit.worldmodels.env import WorldModelEnv, WorldModelEnvParams
    from powerkit.worldmodels.mlp import EnsembleParams, MLPSpec, Normalizer, init_layers

    spec = MLPSpec(4, ActionSpec(discrete=True, size=2), (8,), "relu")
    layers = init_layers(spec, jax.random.split(jax.random.PRNGKey(0), 2))
    # Output = the last bias alone; targets are (Δobs, reward) = mean + std * output.
    layers[-1] = {"w": jnp.zeros_like(layers[-1]["w"]),
                  "b": jnp.array([[0.0, 0, 0, 0, 0], [10.0, 10, 10, 10, 0]])}
    params = EnsembleParams(layers, Normalizer(jnp.zeros(4), jnp.ones(4)),
                            Normalizer(jnp.array([0.0, 0, 0, 0, 1]), jnp.ones(5)))
    start = jnp.zeros((4, 4))
    env = WorldModelEnv(spec, WorldModelEnvParams(params, start), cartpole_terminated, 20, None, None)

    def always_left(carry, obs, key):
        return jnp.zeros(obs.shape[0], jnp.int32), carry

    returns = [np.asarray(model_episodes(env, env.default_params, always_left, (), jax.random.PRNGKey(m), m, 3))
               for m in (0, 1)]
    np.testing.assert_allclose(returns[0], 20.0)  # alive until the 20-step limit
    np.testing.assert_allclose(returns[1], 1.0)  # x jumps to 10 > 2.4: over after one step
    stop = EarlyStopping(EarlyStoppingSpec(watch="holdout_lcb"))
    stop.observe(1, np.array([r.mean() for r in returns]))
    assert stop.curve[0]["mean"] == 10.5 and stop.curve[0]["std"] == 9.5
