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
        episode_returns, lengths, _ = run_episodes(reset, jax.vmap(env.step), env.action_spec, env.max_steps, policy,
                                                None, jax.random.PRNGKey(m), 3, True)
        np.testing.assert_allclose(episode_returns, expected)
        np.testing.assert_allclose(lengths, expected)


class PushPolicy:
    """A ``Policy`` whose params are the action: 0 (stay) or 1 (push), every step."""

    def initial_carry(self, n):
        import jax.numpy as jnp

        return jnp.zeros((n, 0))

    def act(self, params, carry, obs, key, deterministic):
        import jax.numpy as jnp

        return jnp.full(obs.shape[0], params, jnp.int32), carry


def push_members_env():
    """Two hold-out members in which pushing (action 1) moves the cart 0.5 or 0.25 per step
    (over 2.4 after 5 or 10 steps) and staying keeps it up to the 20-step limit."""
    from dataclasses import dataclass

    import jax.numpy as jnp

    from powerkit.envs.spaces import ActionSpec
    from powerkit.envs.termination import cartpole_terminated
    from powerkit.worldmodels.env import WorldModelEnv, WorldModelEnvParams

    @dataclass(frozen=True)
    class PushMember:
        obs_shape: tuple = (4,)
        action: ActionSpec = None

        def apply(self, params, obs, action):
            return obs.at[0].add(params["push"] * action), jnp.ones(()), {}

    members = WorldModelEnvParams({"push": jnp.array([0.5, 0.25])}, jnp.zeros((1, 4)))
    return WorldModelEnv(PushMember(action=ActionSpec(discrete=True, size=2)), members, cartpole_terminated, 20,
                         None, None)


def test_holdout_monitor_selects_the_checkpoint_the_members_agree_is_best(tmp_path):
    """HoldoutMonitor picks the checkpoint with the best lcb, stops by patience, saves what it evaluated."""
    # In push_members_env's two members checkpoints alternate push, stay, push, push: the
    # monitor's lcb (mean - population std) picks the "stay" one, patience 2 stops after the second push
    # after it, and the selected step's saved params are the ones it was evaluated with.
    from types import SimpleNamespace

    import jax
    import jax.numpy as jnp

    from powerkit.evaluate.monitors import HoldoutMonitor
    from powerkit.rundir import load_checkpoint

    env = push_members_env()
    logged = []
    monitor = HoldoutMonitor(env, EarlyStoppingSpec(watch="holdout_lcb", patience=2, episodes=2), tmp_path,
                             SimpleNamespace(log=lambda *row: logged.append(row)), jax.random.PRNGKey(0))
    stops = [monitor({"env_steps": step}, jnp.int32(action), PushPolicy())
             for step, action in [(100, 1), (200, 0), (300, 1), (400, 1)]]
    assert stops == [False, False, False, True]
    curve = monitor.stopping[0].curve
    assert [c["member_returns"] for c in curve] == [[5.0, 10.0], [20.0, 20.0], [5.0, 10.0], [5.0, 10.0]]
    assert curve[0]["holdout_lcb"] == 7.5 - 2.5  # population std of [5, 10]: 2.5 (the sample std is 3.54)
    result = monitor.result()
    assert result["selected_step"] == 200 and result["selected_steps"] == [200] and result["members"] == 2
    assert "stopped after 2 intervals" in result["reason"]
    assert int(load_checkpoint(tmp_path / "checkpoints" / "agent-200.msgpack", jnp.int32(7))) == 0
    assert int(load_checkpoint(tmp_path / "checkpoints" / "agent-300.msgpack", jnp.int32(7))) == 1
    assert [row[:2] for row in logged] == [("holdout", 100), ("holdout", 200), ("holdout", 300), ("holdout", 400)]


def test_holdout_monitor_selects_each_seeds_own_checkpoint_and_stops_when_all_are_patient(tmp_path):
    """Two seeds in the push/stay members: seed 0 stays at step 100, seed 1 at step 200. Each
    seed gets its own selection; patience 2 ends seed 0 at step 300 but training goes on until
    seed 1's patience runs out too (step 400), and seed 0's choice stands though it stays at
    400 again. One checkpoint per step holds both seeds, and the evaluate stage's
    ``selected_params`` stacks seed 0 from step 100 with seed 1 from step 200."""
    from types import SimpleNamespace

    import jax
    import jax.numpy as jnp

    from powerkit.agents.policy import TrainedAgent
    from powerkit.evaluate.monitors import HoldoutMonitor, learning_curve
    from powerkit.stages import selected_params, selected_steps

    env = push_members_env()
    logged = []
    monitor = HoldoutMonitor(env, EarlyStoppingSpec(watch="holdout_mean", patience=2, episodes=2), tmp_path,
                             SimpleNamespace(log=lambda *row: logged.append(row)), jax.random.PRNGKey(0), seeds=2)
    history = []
    stops = []
    for step, actions in [(100, (0, 1)), (200, (1, 0)), (300, (1, 1)), (400, (0, 1))]:
        summary = {"env_steps": step}
        stops.append(monitor(summary, jnp.array(actions, jnp.int32), PushPolicy()))
        history.append(summary)
    assert stops == [False, False, False, True]  # seed 0 is done at 300, seed 1 only at 400
    result = monitor.result()
    assert result["selected_steps"] == [100, 200] and result["seeds"] == 2
    assert all("stopped after 2 intervals" in s["reason"] for s in result["per_seed"])
    assert [p["mean"] for p in result["per_seed"][0]["curve"]] == [20.0, 7.5, 7.5, 20.0]
    assert history[0]["holdout_return_mean_per_seed"] == [20.0, 7.5]
    assert history[0]["holdout_return_mean"] == 13.75
    assert learning_curve(history)["holdout_return_per_seed"][1] == [7.5, 20.0]
    assert logged[0][2]["return_mean_per_seed"] == [20.0, 7.5]

    trained = TrainedAgent(PushPolicy(), jnp.array([1, 1], jnp.int32), [{"env_steps": 400}], seeds=2)
    steps = selected_steps(result, trained)
    assert steps == [100, 200]
    np.testing.assert_array_equal(selected_params(tmp_path, trained, steps), [0, 0])
    # A holdout.json from before several seeds: selected_step alone.
    assert selected_steps({"selected_step": 200}, trained) == [200]
