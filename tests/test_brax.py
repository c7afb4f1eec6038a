"""The Brax adapter: the batch-env contract (auto-reset, time limit kept apart from the
env's own termination, the observation the step reached), and the termination rules on
observations agreeing with the env's own ``done`` on real rollouts."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from powerkit.agents.ppo.batch_env import GymnaxBatchEnv
from powerkit.envs.brax_env import make_brax_env
from powerkit.envs.params import BraxEnvParams
from powerkit.registry import load_registry

NUM_ENVS, STEPS = 16, 200  # 3,200 real transitions per env


def random_rollout(env, num_envs: int, steps: int, seed: int = 0, vmapped_reference: bool = False):
    """Random actions in ``num_envs`` batched copies: every BatchStep field, stacked over time.
    ``vmapped_reference``: also ``vmap(env.step)``'s obs, reward, terminated and truncated
    from the same state and keys at every step (an eighth field; else None)."""
    batch = GymnaxBatchEnv(env, num_envs)

    @jax.jit
    def run(key):
        obs, state = batch.reset(key)

        def body(state, k):
            ka, ks = jax.random.split(k)
            action = env.action_spec.random(ka, num_envs)
            out = batch.step(ks, state, action)
            ref = None
            if vmapped_reference:  # the keys batch.step splits for batch_step
                ref = jax.vmap(env.step)(jax.random.split(ks, num_envs), state, action)
                ref = (ref[0], ref[2], ref[3], ref[4])
            # The root's x velocity in the physics state the step left (a fresh start's where it
            # ended), the action taken and the control cost the env paid for it (zero after a reset).
            measured = {"root_vx": out.state.physics.pipeline_state.qd[:, 0], "action": action,
                        "reward_ctrl": out.state.physics.metrics["reward_ctrl"]}
            return out.state, (out.obs, out.reward, out.done, out.truncated, out.final_obs, state.t, measured, ref)

        _, trace = jax.lax.scan(body, state, jax.random.split(key, steps))
        return obs, trace

    return jax.tree.map(np.asarray, run(jax.random.PRNGKey(seed)))


@pytest.fixture(scope="module")
def registry():
    return load_registry()


@pytest.fixture(scope="module")
def hopper_rollout(registry):
    env = make_brax_env(BraxEnvParams(env_id="hopper", episode_length=60), registry)
    return env, random_rollout(env, NUM_ENVS, STEPS, vmapped_reference=True)


@pytest.fixture(scope="module")
def rollout_of(registry, hopper_rollout):
    """``env_id -> (env, rollout)``: each env compiled and rolled out once for the module."""
    made = {"hopper": hopper_rollout}

    def get(env_id: str):
        if env_id not in made:
            env = make_brax_env(BraxEnvParams(env_id=env_id), registry)
            made[env_id] = env, random_rollout(env, NUM_ENVS, STEPS, seed=1)
        return made[env_id]

    return get


def test_the_adapter_obeys_the_batch_env_contract(hopper_rollout):
    env, (first_obs, (obs, reward, done, truncated, final_obs, t, _, _)) = hopper_rollout
    assert env.obs_shape == (11,) and env.action_spec.size == 3 and not env.action_spec.discrete
    assert first_obs.shape == (NUM_ENVS, 11) and obs.shape == (STEPS, NUM_ENVS, 11)
    assert reward.shape == done.shape == truncated.shape == (STEPS, NUM_ENVS) and np.isfinite(reward).all()
    terminated = done & ~truncated
    assert terminated.any() and truncated.any()  # random hoppers fall, and some last to the limit
    # The time limit is a truncation at exactly the episode length, never counted as a
    # termination; the step counter restarts after every end.
    assert (t[truncated] == 59).all() and (t[terminated] <= 59).all()
    np.testing.assert_array_equal(t[1:][done[:-1]], 0)
    # Auto-reset: after an end the next observation is a fresh start (torso near its initial
    # height 1.25), and final_obs is the observation the step reached; elsewhere they agree.
    assert np.abs(obs[done][:, 0] - 1.25).max() < 0.05
    np.testing.assert_array_equal(obs[~done], final_obs[~done])
    assert not np.allclose(obs[done], final_obs[done])


def test_batch_step_resets_only_where_needed_and_matches_the_vmapped_step(hopper_rollout):
    """``BraxEnv.batch_step`` (what every batched caller uses) skips the reset in steps where
    no episode ended; from the same state and keys it returns what ``vmap(step)`` returns."""
    env, (_, (obs, reward, done, truncated, _, _, _, ref)) = hopper_rollout
    terminated = done & ~truncated
    ended = ref[2] | ref[3]
    # Past the 60-step limit three times: terminations, truncations, steps where none ended.
    assert ref[2].any() and ref[3].any() and (~ended.any(axis=1)).any()
    # The adapter counts a time limit that coincides with a termination as a termination.
    expected = (ref[0], ref[1], ref[2], ref[3] & ~ref[2])
    for name, a, b in zip(("obs", "reward", "terminated", "truncated"), (obs, reward, terminated, truncated), expected):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5, err_msg=name)


def test_results_name_the_physics(registry):
    env = make_brax_env(BraxEnvParams(env_id="halfcheetah", backend="positional"), registry)
    described = env.describe()
    assert described["library"] == "brax" and described["backend"] == "positional"
    assert described["version"].count(".") >= 1 and env.max_steps == 1000
    # halfcheetah declares that its episodes never end before the time limit.
    assert not bool(env.termination_fn(jnp.zeros((3, 17))).any())


@pytest.mark.parametrize("env_id", ["hopper", "walker2d", "ant"])
def test_termination_rule_agrees_with_the_env_on_real_rollouts(rollout_of, env_id):
    env, (_, (_, _, done, truncated, final_obs, _, _, _)) = rollout_of(env_id)
    terminated = done & ~truncated
    predicted = np.asarray(env.termination_fn(jnp.asarray(final_obs)))
    assert terminated.sum() > 20 and (~terminated).sum() > 1000  # both sides of the rule are exercised
    # On every step of 3,200 real transitions: the rule on the observation the step reached
    # is the env's own done.
    np.testing.assert_array_equal(predicted, terminated)


@pytest.mark.parametrize("env_id", ["hopper", "walker2d", "ant"])
def test_the_declared_forward_velocity_dimension_is_the_roots_x_velocity(rollout_of, env_id):
    """What a world-model env reports as the body's forward velocity (its predicted
    observation at ``forward_velocity_index``) is, on the real env's own observations, the
    physics state's ``qd[0]`` on every step that did not end an episode."""
    env, (_, (_, _, done, _, final_obs, _, measured, _)) = rollout_of(env_id)
    root_vx = measured["root_vx"]
    assert np.abs(root_vx).max() > 0.1  # random bodies move
    np.testing.assert_array_equal(final_obs[~done][:, env.forward_velocity_index], root_vx[~done])


@pytest.mark.parametrize("env_id", ["hopper", "walker2d", "ant", "halfcheetah"])
def test_the_known_reward_term_is_the_control_cost_the_env_pays(rollout_of, env_id):
    """``world_model.known_reward`` adds the env's ``reward_term`` of the action to what a
    member predicts: on real steps it must be the ``reward_ctrl`` the physics paid."""
    env, (_, (_, _, done, _, _, _, measured, _)) = rollout_of(env_id)
    paid = measured["reward_ctrl"][~done]
    term = np.asarray(env.reward_term(jnp.asarray(measured["action"][~done])))
    assert paid.size > 1000 and (paid < 0).all()  # random actions cost something every step
    np.testing.assert_allclose(term, paid, rtol=1e-5, atol=1e-7)


def test_halfcheetah_declares_its_forward_velocity_dimension(registry):
    """HalfCheetah's rollouts are the dearest to compile here: its layout (``q[1:]``, then
    ``qd``) is read off one reset instead."""
    env = make_brax_env(BraxEnvParams(env_id="halfcheetah", backend="positional"), registry)
    physics = jax.jit(env.env.reset)(jax.random.PRNGKey(0))  # eagerly: hundreds of tiny compiles
    assert float(jnp.abs(physics.pipeline_state.qd[0])) > 0  # the reset's velocity noise
    assert physics.obs[env.forward_velocity_index] == physics.pipeline_state.qd[0]


def test_unknown_env_or_backend_is_a_validation_error_listing_the_choices():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="'hoper' is not a Brax environment .*hopper"):
        BraxEnvParams(env_id="hoper")
    with pytest.raises(ValidationError, match="'cuda' is not a Brax backend .*generalized, positional, spring, mjx"):
        BraxEnvParams(backend="cuda")


def test_a_tiny_hopper_pipeline_runs_end_to_end(tmp_path_factory, stage_cache):
    import json
    from pathlib import Path

    from powerkit.data.transitions import Transitions
    from powerkit.manifest import load_manifest
    from powerkit.pipeline import run_pipeline
    from tests.test_transitions import assert_whole_episodes

    tiny = Path(__file__).parents[1] / "experiments" / "tiny" / "hopper.yaml"
    run = run_pipeline(load_manifest(tiny), out=tmp_path_factory.mktemp("runs") / "hopper", show_progress=False,
                       cache=stage_cache)
    r = json.loads((run / "results.json").read_text())
    assert r["physics"] == {"env_id": "hopper", "library": "brax", "version": r["physics"]["version"],
                            "backend": "generalized"}
    data = Transitions.load(run / "dataset.npz")
    assert len(data) >= 4000 and data.obs_shape == (11,) and data.action.shape[1] == 3
    assert_whole_episodes(data)
    # Random hoppers fall: the dataset holds terminations (the env's rule), and episodes cut
    # by the 200-step limit are timeouts, not terminations.
    assert data.terminated.sum() > 0
    assert not (data.terminated & data.timeout).any()
    assert len(r["world_models"]["val_mse"]) == 2 and np.isfinite(r["world_models"]["val_mse"]).all()
    # Evaluated in the real physics.
    assert r["eval"]["env"] == "hopper" and np.isfinite(r["eval"]["return_mean"])
    # Brax's locomotion envs report the body's forward velocity; continuous actions get the
    # zero-action reference beside the random one.
    assert np.isfinite(r["eval"]["forward_velocity_mean"]) and np.isfinite(r["eval"]["zero_action_return_mean"])
    # ... and the members predict it: the agent's imagined velocity per seed and member,
    # beside its real one.
    imagined = r["eval"]["imagined"]
    assert np.shape(imagined["agent_forward_velocity"]) == (1, 2)
    assert np.isfinite(imagined["agent_forward_velocity"]).all()
    assert imagined["real"]["agent_forward_velocity"] == r["eval"]["seed_forward_velocity_means"]


@pytest.mark.parametrize("env_id", ["hopper", "halfcheetah"])
def test_the_brax_study_runs_the_single_run_manifests_settings(env_id):
    # The study's header promises the single run's dataset, models and agent (so a run of
    # experiments/<env>.yaml leaves the study its dataset and 100% ensemble in the cache).
    from pathlib import Path

    import yaml

    root = Path(__file__).parents[1] / "experiments"
    single = yaml.safe_load((root / f"{env_id}.yaml").read_text())
    study = yaml.safe_load((root / "study" / f"brax_{env_id}.yaml").read_text())
    # What only the agent sees (the imagined episodes' length, the behaviour term) may differ
    # from the study's base, which keeps Algorithm 1's agent: it is not in the ensemble's cache
    # key, and the study then has the single run's own cell among its includes.
    agent_side = {("world_model", "episode_steps"), ("agent", "bc_coef"), ("agent", "bc_episodes")}
    single_cell = {}
    for section in ("seed", "env", "dataset", "world_model", "sampler", "agent"):
        base, own = study[section], single[section]
        if section in ("world_model", "agent"):
            own = dict(own, params=dict(own.get("params") or {})) if section == "agent" else dict(own)
            where = own["params"] if section == "agent" else own
            for stage, key in agent_side:
                if stage == section and key in where:
                    single_cell[f"{stage}.{'params.' if stage == 'agent' else ''}{key}"] = where.pop(key)
        assert base == own, section
    includes = study["sweep"]["include"]
    if single_cell:
        assert any(single_cell.items() <= cell.items() and cell.get("dataset.params.ratio") == 100
                   for cell in includes), single_cell
    online = includes[-1]
    assert online["agent.plugin"] == "ppo_online"  # the reference row, same agent params and budget
