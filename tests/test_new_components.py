"""Components added beside the built-ins without touching the pipeline: the behaviour-cloning
agent (no world model) and the linear world-model plugin (the generic gather path)."""

import json
from pathlib import Path

import numpy as np
import pytest

from powerkit.data.transitions import Transitions
from powerkit.manifest import load_manifest
from powerkit.pipeline import run_pipeline

TINY = Path(__file__).parents[1] / "experiments" / "tiny" / "cartpole.yaml"


@pytest.fixture(scope="module")
def own_cache(tmp_path_factory):
    """This module's stage cache: the session's is left to test_pipeline, which checks that
    its first run computes every stage."""
    return tmp_path_factory.mktemp("components-cache")


def results(run_dir: Path) -> dict:
    return json.loads((run_dir / "results.json").read_text())


def test_behaviour_cloning_reaches_most_of_the_behaviour_return(tmp_path, own_cache):
    resolved = load_manifest(TINY, overrides=["world_model=null", "sampler=null", "agent.plugin=bc",
                                              "agent.params=null", "evaluate.curve_episodes=0"])
    assert resolved.requires == {"dataset"} and not resolved.warnings
    run = run_pipeline(resolved, out=tmp_path / "bc", show_progress=False, cache=own_cache)
    r = results(run)
    assert "world_models" not in r and r["agent"]["sampler"] is None
    assert set(r["timings_s"]) == {"dataset", "agent", "evaluate"}
    behaviour = float(np.mean(r["dataset"]["behavior_returns"]))
    assert r["eval"]["return_mean"] >= 0.8 * behaviour, (r["eval"]["return_mean"], behaviour)
    assert r["eval"]["return_mean"] >= 3 * r["eval"]["random_return_mean"]
    # A report reads the sections a run has: no world models, the agent as its row's label.
    from powerkit.report import build_report

    report = build_report([run])
    assert not report["skipped"] and report["world_models"] == []
    assert [row["sampler"] for row in report["returns"]] == ["bc"]
    # Resuming a finished BC run loads the agent instead of training it again.
    again = run_pipeline(resolved, out=run, show_progress=False, cache=own_cache)
    assert results(again)["eval"]["return_mean"] == r["eval"]["return_mean"]


def test_bc_with_a_world_model_section_warns_that_it_is_unused():
    resolved = load_manifest(TINY, overrides=["agent.plugin=bc", "agent.params=null"])
    assert any(w.startswith("world_model:") and "ignored" in w for w in resolved.warnings)
    assert any(w.startswith("sampler:") for w in resolved.warnings)


def test_linear_world_model_plugin_beats_zero_change_and_trains_an_agent(tmp_path, own_cache):
    pytest.importorskip("powerkit_linear_wm", reason="pip install ./plugins/powerkit-linear-wm")
    resolved = load_manifest(TINY, overrides=["world_model.plugin=linear", "world_model.params=null",
                                              "agent.params.total_timesteps=50000", "evaluate.curve_episodes=0"])
    assert resolved.components["world_model"].distribution == "powerkit-linear-wm"
    run = run_pipeline(resolved, out=tmp_path / "linear", show_progress=False, cache=own_cache)
    r = results(run)
    data = Transitions.load(run / "dataset.npz")
    target = np.concatenate([data.next_obs - data.obs, (data.reward - data.reward.mean())[:, None]], 1)
    zero_change = float((target**2).mean())
    # val_mse_mean: the kept params' raw MSE over [next_obs, reward] on the validation split,
    # against predicting no change and the mean reward.
    assert r["world_models"]["val_mse_mean"] < 0.1 * zero_change, (r["world_models"]["val_mse_mean"], zero_change)
    assert r["world_models"]["stop_reason"] and len(r["world_models"]["steps"]) == r["world_models"]["members"]
    assert json.loads((run / "world_models.json").read_text())["member"]["obs_shape"] == [4]
    assert r["agent"]["env_steps"] > 0 and r["agent"]["in_model_return_mean"] > 0


def test_host_fed_minibatches_train_the_same_members_as_device_fed(random_cartpole_data, cartpole_env):
    """feed: host keeps the frames in host memory and sends each minibatch (for pixel datasets
    larger than the device); the members match those trained with the split on the device."""
    import jax

    linear = pytest.importorskip("powerkit_linear_wm", reason="pip install ./plugins/powerkit-linear-wm")
    from powerkit.manifest import EnsembleSpec
    from tests.conftest import StubContext

    data = random_cartpole_data.rows(np.arange(4000))
    trained = {}
    for feed in ("device", "host"):
        # Two measurements, one epoch (~28 minibatches of 128) apart.
        params = linear.LinearWorldModelParams(feed=feed, max_steps=40, eval_every=28, batch_size=128)
        wm = linear.make_linear_world_model(params)
        trained[feed] = wm.train(StubContext(cartpole_env, jax.random.PRNGKey(0)), data, EnsembleSpec(members=3))
    for a, b in zip(jax.tree.leaves(trained["device"].params), jax.tree.leaves(trained["host"].params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(trained["device"].val_loss, trained["host"].val_loss, rtol=1e-5)
    assert len(trained["host"].history) == len(trained["device"].history) == 2
    for key in ("steps", "best_step", "stop_reason"):
        assert trained["host"].training[key] == trained["device"].training[key]
    for a, b in zip(trained["host"].history, trained["device"].history):
        assert a["step"] == b["step"]
        np.testing.assert_allclose(a["val_loss"], b["val_loss"], rtol=1e-5)


def test_an_mlp_member_refuses_host_feed(random_cartpole_data, cartpole_env):
    import jax

    from powerkit.errors import PowerkitError
    from powerkit.manifest import EnsembleSpec
    from powerkit.worldmodels.mlp import make_mlp_world_model
    from powerkit.worldmodels.params import MLPWorldModelParams
    from tests.conftest import StubContext

    wm = make_mlp_world_model(MLPWorldModelParams(hidden_sizes=[8], max_steps=1, feed="host"))
    with pytest.raises(PowerkitError, match="feed: device"):
        wm.train(StubContext(cartpole_env, jax.random.PRNGKey(0)), random_cartpole_data, EnsembleSpec(members=2))


def test_online_ppo_needs_no_dataset_and_trains_in_the_real_env(tmp_path):
    resolved = load_manifest(TINY, overrides=["dataset=null", "world_model=null", "sampler=null",
                                              "agent.plugin=ppo_online", "agent.params.total_timesteps=4096",
                                              "agent.params.log_chunks=2", "evaluate.curve_episodes=2"])
    assert resolved.requires == {"real_env"} and not resolved.warnings
    run = run_pipeline(resolved, out=tmp_path / "online", show_progress=False, cache=None)
    r = results(run)
    assert set(r["timings_s"]) == {"agent", "evaluate"} and "dataset" not in r
    assert not (run / "dataset.npz").exists()
    assert r["agent"]["env_steps"] == 4096 and len(r["agent"]["curve"]["real_return"]) == 2
    assert r["eval"]["episodes"] == 20


def test_a_world_model_agent_without_a_dataset_section_is_a_manifest_error():
    from powerkit.manifest import ManifestError

    with pytest.raises(ManifestError, match=r"dataset: agent 'ppo_rnn' learns from a dataset"):
        load_manifest(TINY, overrides=["dataset=null"])


def test_bc_seeds_looped_and_vmapped_train_the_same_agents(random_cartpole_data, cartpole_env):
    """evaluate.seed_parallelism is honoured by bc too: either way, the same independent agents."""
    import dataclasses

    import jax

    from powerkit.agents.base import AgentInputs
    from powerkit.agents.bc.agent import make_bc_agent
    from powerkit.agents.bc.params import BCParams
    from powerkit.stages import StageContext

    @dataclasses.dataclass
    class QuietContext(StageContext):  # no run directory to log into
        def progress_callback(self, stage, total):
            return lambda i, metrics, step=None: None

    agent = make_bc_agent(BCParams(epochs=2, log_chunks=1, hidden_size=16))
    inputs = AgentInputs(env=cartpole_env, dataset=random_cartpole_data.rows(np.arange(2048)))
    ctx = QuietContext(env=cartpole_env, key=jax.random.PRNGKey(4), run_dir=Path("."), logger=None, seeds=2)
    vmapped = agent.train(dataclasses.replace(ctx, vmap_seeds=True), inputs)
    looped = agent.train(dataclasses.replace(ctx, vmap_seeds=False), inputs)
    for a, b in zip(jax.tree.leaves(vmapped.params), jax.tree.leaves(looped.params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    seed0, seed1 = (jax.tree.leaves(vmapped.seed_params(i))[0] for i in (0, 1))
    assert not np.allclose(seed0, seed1)  # independent inits
