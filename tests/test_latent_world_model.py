"""`world_model: conv_latent` (worldmodels/latent.py, windows.py): a conv member that steps a
latent state, trained on windows of chained rows, and the env, routing and open loop that
carry its latent."""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from powerkit.envs.params import PixelParams
from powerkit.envs.spaces import ActionSpec
from powerkit.worldmodels.latent import LatentConvMember
from powerkit.worldmodels.member import init_ensemble, member_params, open_loop
from powerkit.worldmodels.params import EnsembleTrainingParams
from powerkit.worldmodels.train import DeviceRows, HostRows, member_keys_for, train_members
from powerkit.worldmodels.windows import gather_windows, successor_rows
from tests.test_conv_world_model import SIZE, STACK, rising_cheetah  # noqa: F401 (a fixture)

ACTION = ActionSpec(False, 2, (-1.0, -1.0), (1.0, 1.0))
EPISODE = 12  # rising_cheetah's episode length


def tiny(horizon: int = 3, **kw) -> LatentConvMember:
    return LatentConvMember((SIZE, SIZE, 3 * STACK), ACTION, (8, 16, 16), (64,), 16, 32, "subpixel",
                            latent_size=32, horizon=horizon, **kw)


def test_windows_chain_an_episode_and_stop_at_its_end(rising_cheetah):
    data = rising_cheetah
    succ = successor_rows(data)
    order = np.lexsort((data.obs_index, data.episode_id))  # rows in time order within episodes
    position = np.empty(len(data), np.int64)
    for e in np.unique(data.episode_id):
        rows = order[data.episode_id[order] == e]
        position[rows] = np.arange(len(rows))
        np.testing.assert_array_equal(succ[rows[:-1]], rows[1:])
        assert succ[rows[-1]] == -1  # the episode's last row leads nowhere in the data
    start = int(np.flatnonzero(position == EPISODE - 2)[0])  # two steps before its episode ends
    w = gather_windows(data, succ, np.array([start]), 4)
    np.testing.assert_array_equal(w.mask[0], [1, 1, 0, 0])
    chained = [start, int(succ[start])]
    np.testing.assert_array_equal(w.next_obs[0, :2], data.batch(np.array(chained)).next_obs)
    np.testing.assert_array_equal(w.obs[0], data.batch(np.array([start])).obs[0])
    np.testing.assert_array_equal(w.action[0, :2], data.action[chained])
    # A terminated row ends its window too; on the device the same windows are gathered.
    ended = dataclasses.replace(data, terminated=data.terminated | (np.arange(len(data)) == start))
    assert successor_rows(ended)[start] == -1
    idx = np.arange(0, len(data), 7)
    host = HostRows.of(data, 4).batch(idx)
    device = jax.jit(lambda rows, i: rows.batch(i))(DeviceRows.of(data, 4), jnp.asarray(idx))
    for a, b in zip(host, device):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_member_steps_its_latent_and_never_rereads_its_frames(rising_cheetah):
    member = tiny()
    batch = rising_cheetah.batch(np.arange(4))
    ensemble = init_ensemble(member, jax.random.split(jax.random.PRNGKey(1), 2), batch)
    params = member_params(ensemble, 1)
    obs, action = jnp.asarray(batch.obs, jnp.float32), jnp.asarray(batch.action)
    latent_of, apply_latent = jax.jit(member.latent_of), jax.jit(member.apply_latent)
    latent = latent_of(params, obs)
    assert latent.shape == (4, 32) and float(jnp.abs(latent).max()) < 1
    next_obs, reward, next_latent = apply_latent(params, latent, obs, action)
    np.testing.assert_array_equal(np.asarray(next_obs[..., :-3]), batch.obs[..., 3:])  # the stack moves on
    assert 0 <= float(next_obs.min()) and float(next_obs.max()) <= 255 and reward.shape == (4,)
    one_step, one_reward, _ = jax.jit(member.apply)(params, obs, action)
    np.testing.assert_allclose(np.asarray(one_step), np.asarray(next_obs), atol=1e-3)
    # The predicted frame depends on the latent and the action alone, not on the frames given.
    blank, _, _ = apply_latent(params, latent, jnp.zeros_like(obs), action)
    np.testing.assert_allclose(np.asarray(blank[..., -3:]), np.asarray(next_obs[..., -3:]), atol=1e-4)
    # Open loop steps the latent: three steps by hand give the same frames.
    actions = jnp.stack([action] * 3)
    rolled = jax.jit(open_loop, static_argnums=0)(member, ensemble, obs, actions)  # [M, T, B, ...]
    o, s = obs, latent
    for t in range(3):
        o, _, s = apply_latent(params, s, o, actions[t])
    np.testing.assert_allclose(np.asarray(rolled[1, 2]), np.asarray(o), atol=1e-2)
    assert LatentConvMember.from_json(member.to_json()) == member


@pytest.mark.parametrize("reward_input", ["transition", "next_latent"])
def test_windowed_training_learns_motion_and_reward_over_several_steps(rising_cheetah, reward_input):
    """Two members trained on windows of 3: three latent steps from a real stack on held-out
    episodes predict the reward (the vertical speed, which no single frame shows) and each
    step's frame better than the mean frame — with the reward head on the transition, and on
    the stepped latent alone."""
    train = rising_cheetah.rows(np.flatnonzero(rising_cheetah.episode_id < 32))
    val = rising_cheetah.rows(np.flatnonzero(rising_cheetah.episode_id >= 32))
    member = dataclasses.replace(tiny(3, reward_input=reward_input), member_axis="map")
    cfg = EnsembleTrainingParams(lr=2e-3, batch_size=8, feed="host")
    init_keys, data_keys = member_keys_for(jax.random.PRNGKey(0), 2)
    params, history, _ = train_members(member, cfg, train, val, train.batch(np.arange(len(train))), init_keys,
                                       data_keys, fixed_steps=300)
    assert np.isfinite(history[-1]["val_loss"]).all()
    starts = np.flatnonzero(successor_rows(val)[successor_rows(val)] >= 0)  # three real steps ahead
    w = gather_windows(val, successor_rows(val), starts, 3)
    assert w.mask.min() == 1
    actions = jnp.swapaxes(jnp.asarray(w.action), 0, 1)  # [T, B, ...]
    rolled = np.asarray(jax.jit(open_loop, static_argnums=0)(member, params, jnp.asarray(w.obs, jnp.float32),
                                                              actions))  # [M, T, B, ...]
    target = np.swapaxes(np.asarray(w.next_obs, np.float32), 0, 1)[..., -3:] / 255
    # Above the ground line, where the body moves (each episode's ground stands still).
    body = slice(0, int(SIZE * (1.0 - PixelParams().ground_fraction)))
    pixel = ((rolled[..., body, :, -3:] / 255 - target[None, ..., body, :, :]) ** 2).mean((2, 3, 4, 5))  # [M, T]
    # Copying the window's first frame for every step: the body moves on, the copy does not.
    stale = ((np.asarray(w.obs, np.float32)[None, ..., body, :, -3:] / 255 - target[..., body, :, :]) ** 2
             ).mean((1, 2, 3, 4))  # [T]
    assert np.all(pixel[:, 1:] < stale[1:]), (pixel, stale)

    def reward_nmse(p):
        def step(s, a):
            s, r = member.dynamics_net.apply(p.dynamics, s, member.action.features(a))
            return s, p.reward.denormalize(r)
        _, rewards = jax.lax.scan(step, member.latent_of(p, jnp.asarray(w.obs, jnp.float32)), actions)
        truth = jnp.swapaxes(jnp.asarray(w.reward), 0, 1)
        return ((rewards - truth) ** 2).mean() / truth.var()

    nmse = np.asarray([reward_nmse(member_params(params, m)) for m in range(2)])
    assert np.all(nmse < 0.75), nmse
    # What the head reads: the latent (32 wide) under next_latent, the dynamics' hidden layer
    # over (latent, action) (64) under transition; the next latent comes from the latter either way.
    head_input = {"transition": 64, "next_latent": 32}[reward_input]
    shapes = sorted(v["kernel"].shape for v in member_params(params, 0).dynamics["params"].values())
    assert shapes == sorted([(32 + 2, 64), (64, 32), (head_input, 32), (32, 1)])


def test_an_env_in_latent_members_resets_from_their_start_latents_and_routes_them(rising_cheetah):
    from powerkit.worldmodels.env import WorldModelEnv, WorldModelEnvParams

    member = dataclasses.replace(tiny(), member_axis="map")
    example = rising_cheetah.batch(np.arange(8))
    params = init_ensemble(member, jax.random.split(jax.random.PRNGKey(0), 3), example)
    starts = jnp.asarray(rising_cheetah.start_obs[:5])
    env = WorldModelEnv(member, WorldModelEnvParams(params, starts), lambda obs: jnp.asarray(False), 20, None, None)
    table = env.default_params.start_latent
    assert table.shape == (3, 5, 32)
    np.testing.assert_allclose(np.asarray(table[2]), np.asarray(member.latent_of(member_params(params, 2),
                                                                               jnp.asarray(starts, jnp.float32))),
                               atol=1e-5)
    obs, state = env.reset_to_member(jax.random.PRNGKey(3), 2)
    match = [i for i in range(5) if np.array_equal(np.asarray(obs), np.asarray(starts[i], np.float32))]
    np.testing.assert_allclose(np.asarray(state.latent), np.asarray(table[2, match[0]]))
    n = 6
    keys = jax.random.split(jax.random.PRNGKey(4), n)
    _, states = jax.vmap(env.reset_to_member, (0, 0))(keys, jnp.asarray([0, 1, 2] * 2))
    actions = jnp.asarray(rising_cheetah.action[:n])
    # Capacity 2 (balanced): the three paths are one member, grouped, and overflow to the gather.
    routed = jax.jit(lambda s: env.step_batch(keys, s, actions, capacity=2))
    gathered = jax.jit(lambda s: env.step_batch(keys, s, actions))
    for members in ([0] * n, [0, 1, 2] * 2, [2] * (n - 1) + [0]):
        s = states._replace(member=jnp.asarray(members))
        for got, want in zip(jax.tree.leaves(routed(s)), jax.tree.leaves(gathered(s))):
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-3)
        after = routed(s)[1]
        assert not np.allclose(np.asarray(after.latent), np.asarray(s.latent))  # the latent moved on
    one = env.default_params.member_slice(1)
    assert one.start_latent.shape == (1, 5, 32)
    np.testing.assert_array_equal(np.asarray(one.start_latent[0]), np.asarray(table[1]))


TINY = Path(__file__).parents[1] / "experiments" / "tiny" / "cheetah_visual_latent.yaml"


@pytest.fixture(scope="module")
def latent_run(tmp_path_factory, stage_cache) -> Path:
    from powerkit.manifest import load_manifest
    from powerkit.pipeline import run_pipeline

    return run_pipeline(load_manifest(TINY), out=tmp_path_factory.mktemp("runs") / "latent", show_progress=False,
                        cache=stage_cache)


def test_the_latent_pipeline_trains_an_agent_in_latent_members_and_saves_them(latent_run):
    """experiments/tiny/cheetah_visual_latent.yaml end to end (its dataset is the tiny conv
    run's, from the shared stage cache): the members' latents carry imagined episodes for the
    agent and eval.imagined, and the saved ensemble reads back as latent members."""
    from powerkit.registry import load_registry
    from powerkit.worldmodels.checkpoint import load_ensemble

    r = json.loads((latent_run / "results.json").read_text())
    wm = r["world_models"]
    assert all(0 < m < 1 for m in wm["val_mse"]) and wm["val_open_loop_error"]["horizons"][0] == 1
    assert (latent_run / "open_loop.png").exists()
    imagined = r["eval"]["imagined"]
    assert imagined["members"] == 2 and np.isfinite(imagined["agent"]).all()
    assert np.isfinite(r["eval"]["return_mean"])
    factory = load_registry().get("world_model", "conv_latent")
    world_model = factory.build(factory.params.model_validate(
        {"encoder_channels": [8, 16, 16], "dynamics_hidden": [64], "decoder_channels": 8, "reward_hidden": 32,
         "latent_size": 32, "horizon": 4}))
    ensemble = load_ensemble(latent_run, world_model)
    assert isinstance(ensemble.member, LatentConvMember) and ensemble.member.horizon == 4
    assert ensemble.params.mean_logits.shape == (2, 64, 64, 3)


@pytest.mark.parametrize("sampler_name", ["dr", "dr_step"])
def test_a_latent_is_always_its_own_members_when_envs_change_level(rising_cheetah, sampler_name):
    """An env that starts an episode in a new member starts from *that* member's latent of the
    start frames, and (DR-Step) an env moved to another member mid-episode is handed over by
    the new member's encoding of the frames it sees: a member never steps another's latent."""
    from powerkit.samplers.dr import make_dr, make_dr_step
    from powerkit.samplers.params import DRParams, DRStepParams
    from powerkit.worldmodels.env import EnsembleBatchEnv, WorldModelEnv, WorldModelEnvParams
    from powerkit.worldmodels.member import step_member

    member = dataclasses.replace(tiny(), member_axis="map")
    params = init_ensemble(member, jax.random.split(jax.random.PRNGKey(0), 3),
                           rising_cheetah.batch(np.arange(8)))
    starts = jnp.asarray(rising_cheetah.start_obs[:5])
    wm_env = WorldModelEnv(member, WorldModelEnvParams(params, starts), lambda obs: jnp.asarray(False), 2, None, None)
    sampler = make_dr(DRParams()) if sampler_name == "dr" else make_dr_step(DRStepParams())
    env = EnsembleBatchEnv(wm_env, sampler, num_envs=6, routing="gather")
    assert env.switches_latents == (sampler_name == "dr_step")
    env_params = env.params
    encode = lambda m, obs: member.latent_of(member_params(env_params.ensemble, m), obs)
    step = jax.jit(env.step)
    _, state = env.reset(jax.random.PRNGKey(1), env_params)
    actions = jnp.asarray(rising_cheetah.action[:6])
    moved = 0
    for t in range(6):
        out = step(jax.random.PRNGKey(10 + t), state, actions, env_params)
        new = out.state.env
        for i in range(6):
            m = int(new.member[i])
            if bool(out.done[i]):  # a new episode: its member's latent of its start frames
                moved += m != int(out.level[i])
                np.testing.assert_allclose(np.asarray(new.latent[i]), np.asarray(encode(m, new.obs[i])), atol=1e-5)
            else:  # stepped by the member it was in, from that member's latent
                stepped_in = int(out.level[i])
                before = state.env.latent[i]
                if stepped_in != int(state.env.member[i]):
                    before = encode(stepped_in, state.env.obs[i])
                _, _, want = step_member(member, member_params(env_params.ensemble, stepped_in), before,
                                         state.env.obs[i], actions[i])
                np.testing.assert_allclose(np.asarray(new.latent[i]), np.asarray(want), atol=1e-4)
        state = out.state
    assert moved > 0  # some episode did start in another member than the one before it
