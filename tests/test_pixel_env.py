"""Pixels end to end: `env: brax` with `pixels` (frames drawn by the side view), curated
frames, `world_model: conv`, a `conv_gru` agent trained in the models and evaluated on real
frames by the host loop — experiments/tiny/cheetah_visual.yaml, run once for the module."""

import json
import re
from pathlib import Path

import jax
import numpy as np
import pytest

from powerkit.data.transitions import Transitions
from powerkit.envs.brax_env import make_brax_env
from powerkit.envs.params import BraxEnvParams
from powerkit.errors import PowerkitError
from powerkit.registry import load_registry

TINY = Path(__file__).parents[1] / "experiments" / "tiny" / "cheetah_visual.yaml"


@pytest.fixture(scope="module")
def visual_run(tmp_path_factory, stage_cache) -> Path:
    from powerkit.manifest import load_manifest
    from powerkit.pipeline import run_pipeline

    return run_pipeline(load_manifest(TINY), out=tmp_path_factory.mktemp("runs") / "visual", show_progress=False,
                        cache=stage_cache)


def test_curated_episodes_are_stored_as_frames_each_once(visual_run, tmp_path):
    data = Transitions.load(visual_run / "dataset.npz")
    assert data.frames.dtype == np.uint8 and data.frames.shape[1:] == (64, 64, 3)
    assert data.frame_stack == 2 and data.obs_shape == (64, 64, 6) and len(data) >= 400
    episodes = len(np.unique(data.episode_id))
    assert len(data.frames) == len(data) + episodes  # each row's s, plus each episode's last s'
    batch = data.batch(np.arange(len(data)))
    np.testing.assert_array_equal(batch.next_obs[..., :3], batch.obs[..., 3:])  # stacks move on
    starts = data.start_obs
    np.testing.assert_array_equal(starts[..., :3], starts[..., 3:])  # a reset repeats its frame
    assert (batch.next_obs[..., 3:] != batch.obs[..., 3:]).any(axis=(1, 2, 3)).mean() > 0.9  # frames move
    assert "side view" in data.source


def test_the_conv_models_are_measured_in_pixels_beside_trivial_predictors(visual_run):
    wm = json.loads((visual_run / "results.json").read_text())["world_models"]
    assert len(wm["val_mse"]) == 2 and all(0 < m < 1 for m in wm["val_mse"])  # pixel MSE on [0, 1] frames
    assert 0 < wm["val_copy_last_frame_mse"] < 1 and 0 < wm["val_mean_frame_mse"] < 1
    assert wm["val_open_loop_error"]["horizons"][0] == 1


def test_the_pixel_agent_is_evaluated_on_real_frames(visual_run):
    r = json.loads((visual_run / "results.json").read_text())
    assert r["physics"]["pixels"]["size"] == 64 and r["physics"]["backend"] == "spring"
    assert r["eval"]["env"] == "halfcheetah" and r["eval"]["length_mean"] == 40  # never terminates
    assert np.isfinite(r["eval"]["return_mean"]) and np.isfinite(r["eval"]["random_return_mean"])
    # The real-env learning curve plays real frames through the host loop after each chunk.
    curve = r["agent"]["curve"]
    assert len(curve["real_return"]) == len(curve["in_model_return"]) >= 1
    assert np.isfinite(curve["real_return"]).all()


def test_the_zero_action_reference_and_forward_velocity_are_measured_on_the_same_starts(visual_run):
    """HalfCheetah's reward is forward velocity minus a control cost, so the zero-action
    policy's return is its episode's summed forward velocity: the two are measured apart
    (the reward by the env, the velocity from its x_velocity metric) and must agree."""
    ev = json.loads((visual_run / "results.json").read_text())["eval"]
    length = ev["length_mean"]
    assert len(ev["zero_action_returns"]) == ev["episodes"]
    np.testing.assert_allclose(ev["zero_action_return_mean"], ev["zero_action_forward_velocity_mean"] * length,
                               rtol=1e-3, atol=1e-3)
    assert ev["zero_action_return_mean"] > ev["random_return_mean"]  # no control cost
    assert np.isfinite(ev["forward_velocity_mean"]) and len(ev["seed_forward_velocity_means"]) == ev["seeds"]
    assert set(ev["forward_progress"]) == {"iqm_above_zero_action", "forward_velocity_positive"}
    zero = ev["zero_action_aggregate"]["iqm"]
    assert zero["ci_low"] <= zero["point"] <= zero["ci_high"]
    # The same references in each member's imagined frames, beside their real returns.
    imagined, members = ev["imagined"], json.loads((visual_run / "results.json").read_text())["world_models"]["members"]
    assert imagined["members"] == members and np.shape(imagined["agent"]) == (ev["seeds"], members)
    assert len(imagined["zero_action"]) == len(imagined["random"]) == members
    assert np.isfinite(imagined["agent"]).all() and np.isfinite(imagined["zero_action"]).all()
    assert imagined["real"]["zero_action"] == ev["zero_action_return_mean"]
    assert len(imagined["orders_zero_action_and_random_as_real"]) == members


def test_a_pixel_env_does_not_step_inside_jit_and_says_how_it_steps():
    env = make_brax_env(BraxEnvParams(env_id="halfcheetah", backend="spring", pixels={"size": 32}), load_registry())
    assert env.obs_shape == (32, 32, 9)
    with pytest.raises(PowerkitError, match="drawn on the host"):
        env.reset(jax.random.PRNGKey(0))


def test_pixels_for_an_env_that_can_terminate_is_a_validation_error():
    with pytest.raises(ValueError, match="hopper can terminate"):
        BraxEnvParams(env_id="hopper", pixels={})


@pytest.mark.parametrize("manifest, overrides, path, message", [
    ("cheetah_visual", ["world_model.plugin=mlp", "world_model.params=null"], "world_model.plugin",
     "'mlp' models state vectors, but the env observes 64x64 frames"),
    ("cheetah_visual", ["env.params.pixels.size=60"], "env.params.pixels.size", "60 is not divisible by 8.* 56 or 64"),
    ("cheetah_visual", ["agent.params.network=gru"], "agent.params.network", "'gru' is an actor-critic over state"),
    ("hopper", ["world_model.plugin=conv", "world_model.params=null"], "world_model.plugin",
     "'conv' is over frames, but env 'brax' observes state vectors: set env.params.pixels"),
    ("hopper", ["agent.params.network=conv_gru"], "agent.params.network", "'conv_gru' is an actor-critic over frames"),
    ("hopper", ["agent.params.frames_seen=newest"], "agent.params.frames_seen",
     "sets the actor-critic over frames, but the env observes state vectors"),
    ("hopper", ["dataset.plugin=vd4rl", "dataset.params=null", "dataset.params.path=."], "dataset.plugin",
     "dataset 'vd4rl' is over frames, but env 'brax' observes state vectors"),
])
def test_stages_that_disagree_on_frames_or_vectors_are_validation_errors(manifest, overrides, path, message):
    """Caught by `validate`, before a dataset is curated or a model trained."""
    from powerkit.manifest import ManifestError, load_manifest

    tiny = Path(__file__).parents[1] / "experiments" / "tiny" / f"{manifest}.yaml"
    with pytest.raises(ManifestError) as e:
        load_manifest(tiny, overrides=overrides)
    errors = [p for p in e.value.records if p.severity == "error"]
    assert [p.path for p in errors] == [path]
    assert re.search(message, errors[0].message), errors[0].message


def test_a_torso_on_the_newest_frame_sees_nothing_of_the_older_ones():
    """frames_seen: newest (with narrower torso layers): older frames of the stack do not
    move the policy or the value; the newest does."""
    import jax.numpy as jnp

    from powerkit.agents.ppo.networks import build_network
    from powerkit.agents.ppo.params import RecurrentPPOParams

    env = make_brax_env(BraxEnvParams(env_id="halfcheetah", backend="spring", pixels={"size": 64}), load_registry())
    cfg = RecurrentPPOParams(network="conv_gru", frames_seen="newest", torso_channels=[8, 16, 16], torso_dense=32,
                             hidden_size=16)
    net = build_network(cfg, env, load_registry())
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.integers(0, 256, (1, 2, 64, 64, 9)), jnp.uint8)
    resets, hidden = jnp.zeros((1, 2), bool), net.initial_hidden(2)
    params = net.init(jax.random.PRNGKey(0), hidden, (obs, resets))
    assert params["params"]["Conv_0"]["kernel"].shape == (8, 8, 3, 8)

    def value(o):
        return np.asarray(net.apply(params, hidden, (o, resets))[2])

    older = obs.at[..., :6].set(jnp.asarray(rng.integers(0, 256, (1, 2, 64, 64, 6)), jnp.uint8))
    newest = obs.at[..., 6:].set(jnp.asarray(rng.integers(0, 256, (1, 2, 64, 64, 3)), jnp.uint8))
    np.testing.assert_array_equal(value(older), value(obs))
    assert not np.allclose(value(newest), value(obs))


def test_a_dense_network_on_frames_is_refused():
    from powerkit.agents.ppo.networks import build_network
    from powerkit.agents.ppo.params import RecurrentPPOParams

    env = make_brax_env(BraxEnvParams(env_id="halfcheetah", backend="spring", pixels={"size": 64}), load_registry())
    with pytest.raises(PowerkitError, match="frames need network: conv_gru"):
        build_network(RecurrentPPOParams(network="gru"), env, load_registry())


def test_a_visual_run_draws_its_pictures_and_the_report_shows_them(visual_run, tmp_path):
    import cv2
    from PIL import Image

    from powerkit.report import write_report

    r = json.loads((visual_run / "results.json").read_text())
    strip = cv2.imread(str(visual_run / r["world_models"]["open_loop_picture"]))
    # A label row, then the real frames and one row per member, each frame drawn at 2x.
    assert strip.shape[0] == 14 + 3 * 128 and strip.shape[1] >= 28 + 128
    gif = Image.open(visual_run / r["eval"]["episode_gif"])
    assert gif.n_frames == 41 and gif.size == (128, 128)  # reset + 40 steps, never terminating
    md = write_report([visual_run], tmp_path / "report").read_text()
    assert "## Pictures" in md and "open_loop.png" in md and "episode.gif" in md
    # The imagined section: one row per policy, the members' returns beside the real one.
    imagined = r["eval"]["imagined"]
    section = md.split("## Imagined whole episodes")[1]
    zero_row = next(line for line in section.splitlines() if "| zero_action |" in line)
    assert f"{imagined['zero_action'][0]:.1f}" in zero_row and f"{r['eval']['zero_action_return_mean']:.1f}" in zero_row
