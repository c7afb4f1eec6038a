"""`world_model: conv` (worldmodels/conv.py): a member over stacks of frames."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from powerkit.data.transitions import Transitions, frames_once
from powerkit.envs.spaces import ActionSpec
from powerkit.errors import PowerkitError
from powerkit.worldmodels.conv import ConvMember, check_frame_shape
from powerkit.worldmodels.params import ConvWorldModelParams, EnsembleTrainingParams
from powerkit.worldmodels.train import member_keys_for, train_members

ACTION = ActionSpec(False, 2, (-1.0, -1.0), (1.0, 1.0))
SIZE, STACK = 32, 2


def tiny(decoder: str = "subpixel") -> ConvMember:
    return ConvMember((SIZE, SIZE, 3 * STACK), ACTION, (8, 16, 16), (64,), 16, 32, decoder)


@pytest.fixture(scope="module")
def rising_cheetah() -> Transitions:
    """Episodes of a rigid cheetah drawn by the side view, rising or sinking at its own
    vertical speed each: the next frame is the body moved by a speed that only a stack of two
    frames shows, and the reward is that speed. Actions are noise."""
    from brax import envs

    from powerkit.envs.params import PixelParams
    from powerkit.envs.pixels import side_view

    sys = envs.get_environment("halfcheetah", backend="generalized").sys
    view = side_view(sys, PixelParams(size=SIZE, view_width=2.0, mark_spacing=0.25), env_id="halfcheetah")
    rng = np.random.default_rng(0)
    obs, next_obs, links, rewards, episode = [], [], [], [], []
    length = 12
    for e in range(40):
        speed = rng.uniform(-0.06, 0.06)  # metres per step: up to 1 px at 16 px per metre
        q = np.repeat(np.asarray(sys.init_q)[None], length + 1, 0)
        # Whole pixels along x (16 per metre): the ground's stripes stay crisp, the body is the task.
        q[:, 0] += np.floor(rng.uniform(0, 1) * 16) / 16
        q[:, 1] += rng.uniform(-0.2, 0.2) + speed * np.arange(length + 1)
        frames = view.render(q)
        obs.append(frames[:-1])
        next_obs.append(frames[1:])
        links.append(np.arange(length) < length - 1)
        rewards.append(np.full(length, speed * 10, np.float32))
        episode.append(np.full(length, e))
    obs, next_obs, links = np.concatenate(obs), np.concatenate(next_obs), np.concatenate(links)
    frames, obs_index, next_index = frames_once(obs, next_obs, links)
    n = len(obs_index)
    return Transitions(frames=frames, obs_index=obs_index, next_index=next_index,
                       action=rng.uniform(-1, 1, (n, 2)).astype(np.float32), reward=np.concatenate(rewards),
                       terminated=np.zeros(n, bool), timeout=~links, episode_id=np.concatenate(episode),
                       start_index=np.flatnonzero(np.concatenate([[True], ~links[:-1]])), frame_stack=STACK)


def test_apply_moves_the_stack_on_by_the_predicted_frame(rising_cheetah):
    member = tiny()
    batch = rising_cheetah.batch(np.arange(4))
    assert batch.obs.shape == (4, SIZE, SIZE, 3 * STACK) and batch.obs.dtype == np.uint8
    params = member.init(jax.random.PRNGKey(0), batch)
    next_obs, reward, _ = member.apply(params, jnp.asarray(batch.obs), jnp.asarray(batch.action))
    assert next_obs.shape == batch.obs.shape and reward.shape == (4,)
    np.testing.assert_array_equal(np.asarray(next_obs[..., :-3]), batch.obs[..., 3:])  # the older frames, moved
    assert float(next_obs.min()) >= 0 and float(next_obs.max()) <= 255
    one, one_reward, _ = member.apply(params, jnp.asarray(batch.obs[0]), jnp.asarray(batch.action[0]))
    np.testing.assert_allclose(np.asarray(one), np.asarray(next_obs[0]), atol=1e-3)
    for decoder in ("subpixel", "transposed"):  # both decoders map back onto the frame
        m = tiny(decoder)
        out, _, _ = m.apply(m.init(jax.random.PRNGKey(1), batch), jnp.asarray(batch.obs), jnp.asarray(batch.action))
        assert out.shape == batch.obs.shape


def test_an_ensemble_reads_motion_from_the_stack_on_held_out_episodes(rising_cheetah):
    """Two members trained vmapped: the reward (the vertical speed, which no single frame
    shows) is learned from the stack, and the next frame is no worse than copying the last.
    (Whether a model beats copying on real data is measured in the pipeline's results.)"""
    train = rising_cheetah.rows(np.flatnonzero(rising_cheetah.episode_id < 32))
    val = rising_cheetah.rows(np.flatnonzero(rising_cheetah.episode_id >= 32))
    member = tiny()
    cfg = EnsembleTrainingParams(lr=2e-3, batch_size=16, feed="device")
    init_keys, data_keys = member_keys_for(jax.random.PRNGKey(0), 2)
    params, _, _ = train_members(member, cfg, train, val, train.batch(np.arange(len(train))), init_keys,
                                 data_keys, fixed_steps=300)
    batch = val.batch(np.arange(len(val)))
    target = batch.next_obs[..., -3:].astype(np.float32) / 255
    copy_last = float(((batch.obs[..., -3:].astype(np.float32) / 255 - target) ** 2).mean())
    pixel = np.asarray(jax.vmap(lambda p: member.loss(p, batch)[1])(params))

    def reward_nmse(p):
        _, reward = member.predict(p, jnp.asarray(batch.obs), jnp.asarray(batch.action))
        return ((reward - batch.reward) ** 2).mean() / batch.reward.var()

    assert np.all(np.asarray(jax.vmap(reward_nmse)(params)) < 0.75)
    assert np.all(pixel < copy_last), (pixel, copy_last)


def test_frames_that_the_strides_cannot_map_and_vectors_are_refused():
    with pytest.raises(PowerkitError, match="36x36 do not divide by 8"):
        check_frame_shape((36, 36, 9))
    with pytest.raises(PowerkitError, match="vector observations need world_model: mlp"):
        check_frame_shape((17,))
    with pytest.raises(PowerkitError, match="use 3 layers"):
        ConvMember((32, 32, 3), ACTION, (8, 8))


def test_params_follow_table_6_by_default():
    p = ConvWorldModelParams()
    assert p.encoder_channels == [64, 128, 256] and p.lr == 1e-4 and p.batch_size == 8
    assert dataclasses.is_dataclass(tiny()) and ConvMember.from_json(tiny().to_json()) == tiny()


def test_members_in_turn_compute_what_vmapped_members_do(rising_cheetah):
    """On a CPU the ensemble runs its members one after another in one program (vmapped
    convolutions are slow there); both ways give the same losses."""
    from powerkit.worldmodels.member import init_ensemble, over_members

    batch = rising_cheetah.batch(np.arange(8))
    vmapped, in_turn = (dataclasses.replace(tiny(), member_axis=axis) for axis in ("vmap", "map"))
    assert in_turn.map_members and not vmapped.map_members
    params = init_ensemble(vmapped, jax.random.split(jax.random.PRNGKey(0), 3), batch)
    a = jax.jit(over_members(vmapped, lambda p: vmapped.loss(p, batch)[0]))(params)
    b = jax.jit(over_members(in_turn, lambda p: in_turn.loss(p, batch)[0]))(params)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5)
    assert a.shape == (3,) and len(set(np.asarray(a).round(6))) == 3  # each member its own init


def test_envs_in_different_members_are_routed_to_their_member(rising_cheetah):
    """Grouping envs by member (each member on its own group) predicts what each env's own
    member does, on every path: all in one member, grouped, and overflowing to the gather."""
    from powerkit.worldmodels.member import init_ensemble, predict_gathered
    from powerkit.worldmodels.routing import group_capacity

    batch = rising_cheetah.batch(np.arange(12))
    member = dataclasses.replace(tiny(), member_axis="map")
    params = init_ensemble(member, jax.random.split(jax.random.PRNGKey(0), 3), batch)
    obs, action = jnp.asarray(batch.obs, jnp.float32), jnp.asarray(batch.action)
    routed = jax.jit(lambda m: member.predict_routed(params, m, obs, action, group_capacity(12, 3)))
    for members in ([0] * 12, [0, 1, 2] * 4, [2] * 11 + [0]):
        m = jnp.asarray(members)
        expected = predict_gathered(member, params, m, obs, action)
        for got, want in zip(routed(m), expected):
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-3)


def test_an_ensemble_too_large_for_memory_is_refused_up_front_with_the_estimate(rising_cheetah, monkeypatch):
    """The estimate is XLA's own for one training step (it grows with the batch), plus
    frames kept on the device; above the free memory nothing is allocated or trained."""
    import optax

    from powerkit.worldmodels import train as train_module
    from powerkit.worldmodels.train import fitting_example, training_step_bytes

    member = tiny()
    example = fitting_example(member, rising_cheetah)
    from powerkit.worldmodels.train import FITTING_STACKS

    assert example.obs.shape[0] == FITTING_STACKS < len(rising_cheetah)  # no stack per row
    assert len(example.reward) == len(rising_cheetah)
    keys, data_keys = member_keys_for(jax.random.PRNGKey(0), 2)
    tx = optax.adam(1e-3)
    small, large = (training_step_bytes(member, tx, example, keys, b) for b in (4, 64))
    assert 0 < small < large
    monkeypatch.setattr(train_module, "available_memory_bytes", lambda: small // 2)
    cfg = EnsembleTrainingParams(batch_size=4, feed="device")
    with pytest.raises(PowerkitError, match=r"2 members at batch_size 4 need about .* GiB .*lower "
                                            r"world_model.params.batch_size"):
        train_members(member, cfg, rising_cheetah, rising_cheetah, example, keys, data_keys, fixed_steps=1)


def test_a_host_epoch_of_members_one_at_a_time_trains_what_one_program_of_all_does(rising_cheetah):
    """On a CPU a conv ensemble fed from the host steps each member by its own program
    (faster there than all members in one); the members' params after an epoch are the ones
    the single program of all members gives."""
    import optax

    from powerkit.worldmodels.member import init_ensemble
    from powerkit.worldmodels.train import HostRows, make_host_epoch

    vmapped, in_turn = (dataclasses.replace(tiny(), member_axis=axis) for axis in ("vmap", "map"))
    tx = optax.adam(1e-3)
    example = rising_cheetah.batch(np.arange(8))
    params = init_ensemble(vmapped, jax.random.split(jax.random.PRNGKey(0), 3), example)
    opt_state = jax.vmap(tx.init)(params)
    _, data_keys = member_keys_for(jax.random.PRNGKey(1), 3)
    rows = HostRows(rising_cheetah)
    outs = [make_host_epoch(m, tx, 64, len(rising_cheetah))(params, opt_state, data_keys, 0, rows)
            for m in (vmapped, in_turn)]
    (p_all, _, loss_all), (p_each, _, loss_each) = outs
    assert loss_all.shape == loss_each.shape == (3,)
    np.testing.assert_allclose(np.asarray(loss_each), np.asarray(loss_all), rtol=1e-4)
    # A grouped convolution sums in another order than each member's own, and Adam scales
    # such float differences up on near-zero gradients: up to ~3e-5 on some CPUs, a few % of
    # one step (lr 1e-3); training on another member's rows would differ by whole steps.
    for a, b in zip(jax.tree.leaves(p_all), jax.tree.leaves(p_each)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-3, atol=1e-4)
    moved = [float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in zip(jax.tree.leaves(p_each),
                                                                               jax.tree.leaves(params))]
    assert max(moved) > 1e-3  # the epoch trained
