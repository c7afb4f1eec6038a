"""The whole POWER pipeline on experiments/tiny/cartpole.yaml: outputs, learning, determinism,
and resuming after a crash."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from powerkit.errors import PowerkitError
from powerkit.manifest import load_manifest
from powerkit.pipeline import run_pipeline
from powerkit.registry import load_registry

TINY = Path(__file__).parents[1] / "experiments" / "tiny" / "cartpole.yaml"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, stage_cache) -> Path:
    out = tmp_path_factory.mktemp("runs") / "tiny"
    return run_pipeline(load_manifest(TINY), out=out, show_progress=False, cache=stage_cache)


def results(run_dir: Path) -> dict:
    return json.loads((run_dir / "results.json").read_text())


def test_run_directory_holds_every_output(tiny_run):
    names = {p.name for p in tiny_run.iterdir()}
    assert {"manifest.yaml", "metrics.jsonl", "results.json", "dataset.npz", "ensemble.msgpack",
            "world_models.json", "agent.msgpack", "agent.json", "stages.json", "tensorboard"} <= names
    assert any(p.name.startswith("events.out.tfevents") for p in (tiny_run / "tensorboard").iterdir())
    stages = {json.loads(line)["stage"] for line in (tiny_run / "metrics.jsonl").read_text().splitlines()}
    assert {"dataset", "world_model", "agent", "evaluate"} <= stages
    # The resolved manifest is saved and is itself a valid manifest.
    assert load_manifest(tiny_run / "manifest.yaml").manifest.name == "tiny-cartpole"


def test_results_json_has_the_documented_shape(tiny_run):
    r = results(tiny_run)
    # Whole episodes until each checkpoint's share: at least the requested rows, less than an
    # episode (500 steps) more per checkpoint.
    assert 20000 <= r["dataset"]["transitions"] < 20000 + 5 * 500
    assert len(r["dataset"]["behavior_returns"]) == 5
    # Behaviour spans random play to a trained policy (the paper's Figure 2).
    assert r["dataset"]["behavior_returns"][0] < 50 < max(r["dataset"]["behavior_returns"])
    wm = r["world_models"]
    assert wm["members"] == 4 and len(wm["train_mse"]) == 4 and len(wm["val_mse"]) == 4
    assert wm["val_mse_median"] == pytest.approx(float(np.median(wm["val_mse"])))
    np.testing.assert_allclose(wm["val_half_mse"], 0.5 * np.asarray(wm["val_mse"]), rtol=1e-6)
    assert len(wm["val_mse_per_dim"]) == 4 and len(wm["val_mse_per_dim"][0]) == 5  # 4 obs dims, reward
    # Open-loop error on validation episodes: per member and horizon, growing with the horizon.
    loop = wm["val_open_loop_error"]
    assert loop["horizons"][0] == 1 and len(loop["per_member"]) == 4 and loop["episodes"] >= 1
    assert loop["median"][-1] > loop["median"][0] >= 0
    # The tiny manifest's short cap stops its members (recorded as such), each at the cap.
    assert wm["stop_reason"] == ["cap"] * 4 and all(s >= 400 for s in wm["steps"]) and wm["diverged"] == [False] * 4
    assert r["agent"]["env_steps"] > 0
    # The agent learned inside the models: CartPole pays +1 a step, so any return is > 0; a
    # random policy lasts ~24 steps (the eval's random_return_mean). Measured: in-model 317
    # at the end, the curve 96 → 317 over the 4 chunks.
    in_model = r["agent"]["curve"]["in_model_return"]
    assert r["agent"]["in_model_return_mean"] == in_model[-1]
    assert in_model[-1] >= 4 * r["eval"]["random_return_mean"], (in_model, r["eval"]["random_return_mean"])
    assert in_model[-1] > in_model[0] + 100, in_model
    assert r["eval"]["env"] == "CartPole-v1" and r["eval"]["episodes"] == 20
    assert set(r["timings_s"]) == {"dataset", "world_models", "agent", "evaluate"}
    assert r["physics"]["library"] == "gymnax" and r["physics"]["env_id"] == "CartPole-v1"
    assert r["host"]["cores"] >= 1 and r["host"]["cpu"] and r["host"]["jax"] == jax.__version__
    assert r["host"]["devices"] == sorted({d.device_kind for d in jax.devices()})


def test_agent_trained_only_in_world_models_beats_random_in_the_real_env(tiny_run):
    ev = results(tiny_run)["eval"]
    assert ev["random_return_mean"] < 40
    assert ev["return_mean"] >= 100, ev
    assert ev["return_mean"] >= 3 * ev["random_return_mean"]
    # The members imagine the trained agent outlasting the random policy, as the real env has it
    # (tiny: 4 members x 8 whole episodes; measured 500 vs 16-22).
    imagined = ev["imagined"]
    assert np.shape(imagined["agent"]) == (1, imagined["members"]) and "zero_action" not in imagined
    assert min(imagined["agent"][0]) > 2 * max(imagined["random"]), imagined


def test_a_crashed_run_resumes_and_matches_an_uninterrupted_one(tiny_run, tmp_path, monkeypatch):
    from powerkit.agents.ppo.agent import PPOAgent

    def crash(*args, **kwargs):
        raise RuntimeError("simulated crash in the agent stage")

    out = tmp_path / "resumed"
    with monkeypatch.context() as m:
        m.setattr(PPOAgent, "train", crash)
        with pytest.raises(RuntimeError, match="simulated crash"):
            run_pipeline(load_manifest(TINY, registry=load_registry()), out=out, show_progress=False, cache=None)
    stages = json.loads((out / "stages.json").read_text())
    assert set(stages) == {"dataset", "world_models"}  # finished stages are kept
    assert (out / "dataset.npz").exists() and (out / "ensemble.msgpack").exists()

    run_pipeline(load_manifest(TINY, registry=load_registry()), out=out, show_progress=False, cache=None)
    a, b = results(tiny_run), results(out)
    assert b["cached_stages"] == []  # computed again, not copied: the numbers are reproduced
    for r in (a, b):
        r.pop("timings_s")
    # Same manifest and seed: the same numbers.
    assert a == b


def test_curated_dataset_stores_each_observation_once_and_keeps_whole_episodes(tiny_run):
    """The tiny pipeline's curated dataset (5 behaviour policies × 64 envs, shuffled rows):
    every row carries its episode and whether it was cut, each episode's rows are consistent,
    and each observation is stored once (frames_once)."""
    from powerkit.data.transitions import Transitions
    from tests.test_transitions import assert_each_observation_stored_once, assert_whole_episodes

    data = Transitions.load(tiny_run / "dataset.npz")
    assert len(data) >= 20000 and data.obs_shape == (4,)
    assert_whole_episodes(data)  # curation records whole episodes, never a window's first steps
    # A timeout is CartPole's 500-step limit, never a collection window's end.
    lengths = np.bincount(data.episode_id - data.episode_id.min())
    timed_out = np.unique(data.episode_id[data.timeout]) - data.episode_id.min()
    assert (lengths[timed_out] == 500).all() and data.terminated.sum() > 0
    assert_each_observation_stored_once(data)
    # The rows were shuffled at transition level: collection order is not the stored order.
    assert not (np.diff(data.obs_index) > 0).all()
    # Episodes start at reset states: the start frames are exactly the episodes' first rows' s.
    order = np.argsort(data.obs_index)
    first = np.r_[True, data.episode_id[order][1:] != data.episode_id[order][:-1]]
    assert sorted(data.start_index.tolist()) == sorted(data.obs_index[order][first].tolist())


def test_another_sampler_reuses_the_cached_dataset_and_ensemble(tiny_run, stage_cache, tmp_path):
    # save_to names where to copy the dataset, not what it is: still a cache hit, and the copy is made.
    saved = tmp_path / "saved" / "cartpole.npz"
    out = run_pipeline(load_manifest(TINY, overrides=["sampler.plugin=dr_step", f"dataset.params.save_to={saved}"]),
                       out=tmp_path / "dr_step", show_progress=False, cache=stage_cache)
    r, base = results(out), results(tiny_run)
    assert r["cached_stages"] == ["dataset", "world_models"]
    from powerkit.data.transitions import Transitions

    copy, made = Transitions.load(saved), Transitions.load(out / "dataset.npz")
    np.testing.assert_array_equal(copy.obs, made.obs)
    np.testing.assert_array_equal(copy.action, made.action)
    assert r["world_models"]["val_mse"] == base["world_models"]["val_mse"]
    assert r["agent"]["sampler"] == "dr_step"
    # Another world-model setting (and ratio) is a different ensemble: only the dataset is reused.
    out2 = run_pipeline(load_manifest(TINY, overrides=["world_model.params.max_steps=100", "dataset.params.ratio=50",
                                                      "agent.params.total_timesteps=8192"]),
                        out=tmp_path / "steps100", show_progress=False, cache=stage_cache)
    r2 = results(out2)
    assert r2["cached_stages"] == ["dataset"]
    # Below 100% the members are also measured on the rows the subsample left out.
    wm2, d2 = r2["world_models"], r2["dataset"]
    assert wm2["test_transitions"] == d2["full_transitions"] - d2["transitions"] > 0
    assert len(wm2["test_mse"]) == 4 and wm2["test_mse_median"] == pytest.approx(float(np.median(wm2["test_mse"])))
    assert wm2["train_transitions"] + wm2["val_transitions"] == d2["transitions"]
    # ... and stepped open loop on the left-out rows' episodes (a subsample of rows has few chains).
    assert wm2["test_open_loop_error"]["horizons"][0] == 1 and len(wm2["test_open_loop_error"]["per_member"]) == 4
    assert not any(k.startswith("test_") for k in base["world_models"])  # 100%: nothing left out


def test_out_dir_of_another_manifest_is_refused(tiny_run):
    other = load_manifest(TINY, overrides=["seed=1"])
    with pytest.raises(PowerkitError, match="different manifest"):
        run_pipeline(other, out=tiny_run, show_progress=False)


def test_out_dir_of_an_attempt_that_finished_no_stage_takes_the_fixed_manifest(tmp_path):
    from powerkit.pipeline import prepare_run_dir

    out = tmp_path / "run"
    typo = load_manifest(TINY, overrides=["env.params.env_id=CartPol-v1"])
    with pytest.raises(PowerkitError, match="CartPol-v1"):
        run_pipeline(typo, out=out, show_progress=False, cache=None)
    assert (out / "manifest.yaml").exists() and not (out / "stages.json").exists()
    fixed = load_manifest(TINY)
    assert prepare_run_dir(fixed, out) == out  # nothing finished: starting over is safe
    assert (out / "manifest.yaml").read_text() == fixed.to_yaml()
    (out / "not-a-dir").write_text("x")
    with pytest.raises(PowerkitError, match="is a file"):
        prepare_run_dir(fixed, out / "not-a-dir")


def test_file_dataset_reloads_a_saved_dataset(tiny_run, cartpole_env):
    import jax

    from powerkit.data.files import load_dataset
    from powerkit.data.params import FileDatasetParams
    from powerkit.data.transitions import Transitions
    from tests.conftest import StubContext

    ctx = StubContext(cartpole_env, jax.random.PRNGKey(0))
    data = load_dataset(FileDatasetParams(path=str(tiny_run / "dataset.npz")), ctx)
    original = Transitions.load(tiny_run / "dataset.npz")
    np.testing.assert_array_equal(data.obs, original.obs)
    assert len(data) == len(original) >= 20000 and data.behavior_returns == original.behavior_returns


def test_holdout_members_select_the_checkpoint_that_is_evaluated(tiny_run, stage_cache, tmp_path):
    out = run_pipeline(
        load_manifest(TINY, overrides=["world_model.ensemble.holdout=2", "agent.early_stopping.episodes=4"]),
        out=tmp_path / "holdout", show_progress=False, cache=stage_cache,
    )
    r = results(out)
    assert r["cached_stages"] == ["dataset"]  # hold-out members make it another ensemble
    h = r["holdout"]
    wm = r["world_models"]
    assert h["members"] == 2 and len(wm["holdout_mse_on_val_split"]) == 2 and len(wm["holdout_mse_on_train_split"]) == 2
    # Hold-out members get the median training member's steps (whole epochs of their split).
    assert abs(wm["holdout_steps"][0] - np.median(wm["best_step"])) <= 2000 // 256 + 1
    steps = [point["step"] for point in h["curve"]]
    assert h["selected_step"] in steps and len(steps) == 4  # one point per interval (log_chunks)
    best = max(h["curve"], key=lambda p: p["holdout_lcb"])
    assert best["step"] == h["selected_step"]
    assert all(len(p["member_returns"]) == 2 for p in h["curve"])
    assert (out / "checkpoints" / f"agent-{h['selected_step']}.msgpack").exists()
    assert r["eval"]["checkpoint"] == f"selected (step {h['selected_step']})"
    assert "last_checkpoint_return_mean" in r["eval"]
    last_means = r["eval"]["last_checkpoint_seed_return_means"]
    assert len(last_means) == 1 and abs(np.mean(last_means) - r["eval"]["last_checkpoint_return_mean"]) < 1e-3
    assert "iqm" in r["eval"]["last_checkpoint_aggregate"]
    # The main members are unchanged by adding hold-out ones.
    assert r["world_models"]["members"] == 4

    # Two seeds: each selects its own checkpoint from the same hold-out members (now cached).
    out2 = run_pipeline(
        load_manifest(TINY, overrides=["world_model.ensemble.holdout=2", "agent.early_stopping.episodes=4",
                                       "evaluate.seeds=2"]),
        out=tmp_path / "holdout_seeds", show_progress=False, cache=stage_cache,
    )
    r2 = results(out2)
    assert r2["cached_stages"] == ["dataset", "world_models"]
    h2 = r2["holdout"]
    assert h2["seeds"] == 2 and len(h2["selected_steps"]) == 2
    for seed, chosen in enumerate(h2["per_seed"]):
        assert chosen["selected_step"] == h2["selected_steps"][seed]
        assert chosen["selected_step"] == max(chosen["curve"], key=lambda p: p["holdout_lcb"])["step"]
    steps = h2["selected_steps"]
    assert r2["eval"]["checkpoint"] == ("selected (steps " + ", ".join(map(str, steps)) + ")")
    assert len(r2["eval"]["seed_return_means"]) == 2
    assert len(r2["agent"]["curve"]["holdout_return_per_seed"][0]) == 2


def test_rerun_computes_a_finished_runs_stage_again_and_keeps_its_earlier_results(tiny_run, stage_cache, tmp_path,
                                                                                 capsys):
    """`powerkit run M --out DIR --rerun evaluate` on a finished run: the evaluation runs
    again (the same numbers: same manifest and seed), the stages before it are loaded, and
    the earlier results.json is kept beside the new one."""
    import shutil

    from powerkit.cli import main

    run = tmp_path / "rerun"
    shutil.copytree(tiny_run, run)
    before = json.loads((run / "stages.json").read_text())
    args = ["run", str(TINY), "--out", str(run), "--cache", str(stage_cache)]
    assert main(args) == 0
    assert "already finished" in capsys.readouterr().err  # without --rerun a finished run is skipped

    assert main([*args, "--rerun", "evaluate"]) == 0
    after = json.loads((run / "stages.json").read_text())
    assert {k: after[k] for k in ("dataset", "world_models", "agent")} == \
        {k: before[k] for k in ("dataset", "world_models", "agent")}  # loaded, not run again
    assert after["evaluate"]["seconds"] != before["evaluate"]["seconds"]  # this one ran again
    previous = json.loads((run / "results.previous.json").read_text())
    assert previous == results(tiny_run)
    assert results(run)["eval"] == previous["eval"]

    capsys.readouterr()
    assert main([*args, "--rerun", "sampling"]) == 1
    err = capsys.readouterr().err
    assert "--rerun sampling" in err and "dataset, world_models, agent, evaluate" in err
    assert (run / "results.json").exists()  # a bad stage name moves nothing
