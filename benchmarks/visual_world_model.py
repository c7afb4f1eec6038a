"""Frames/s of the visual world model (``powerkit.worldmodels.conv``) for M members: one
vmapped program, one program that runs the members in turn (unrolled in one program, what
``member_axis: auto`` picks on a CPU) and a Python loop of M single-member programs, in
one process:

- training: one Adam step of every member on its own minibatch of 64x64 stacks (the
  training program's ``_step_all``), frames/s = M x batch / step time;
- rollout: one imagined step of N envs spread over the members (each member predicts its
  N/M envs' next stacks: encode, dynamics, decode), frames/s = N / step time; and the
  agent's case, each env in a uniformly random member: routed to the members
  (``predict_routed``) vs each env gathering its member's weights (``predict_gathered``).

Both decoders (``subpixel``, ``transposed``) at the CPU manifest's widths and at Table 6's.
``--models conv_latent`` measures ``world_model: conv_latent`` (``worldmodels/latent.py``)
the same way: a training step is a window of ``--horizon`` latent steps per row (frames/s
counts every step's predicted frame: M x batch x horizon), and an imagined step is the
latent's dynamics and the decoder (no encoder: the latent is carried).

    .venv/bin/python benchmarks/visual_world_model.py [--members 1 5 10] [--batch 8]
        [--envs 64] [--widths cpu paper] [--decoders subpixel transposed] [--repeats 5]
        [--models conv conv_latent] [--horizon 4] [--json PATH]
"""

from __future__ import annotations

import argparse
import statistics
import time

from powerkit.xla import configure_xla

configure_xla()

import jax
import jax.numpy as jnp
import numpy as np
import optax

from common import emit_summary, print_table
from powerkit.data.transitions import Batch
from powerkit.envs.spaces import ActionSpec
from powerkit.worldmodels.conv import ConvMember
from powerkit.worldmodels.latent import LatentConvMember
from powerkit.worldmodels.member import init_ensemble, member_params, over_members, step_gathered, step_member
from powerkit.worldmodels.routing import group_capacity, route_members
from powerkit.worldmodels.train import _step_all
from powerkit.worldmodels.windows import WindowBatch

# (encoder channels, dynamics widths, decoder channels): experiments/cheetah_visual.yaml's
# ("narrow"), the first CPU sizing ("cpu"), and Table 6's ("paper").
WIDTHS = {"narrow": ((16, 32, 32), (256,), 16), "cpu": ((16, 32, 64), (256,), 32),
          "paper": ((64, 128, 256), (256, 256), 64)}
ACTION = ActionSpec(False, 6, (-1.0,) * 6, (1.0,) * 6)
SHAPE = (64, 64, 9)  # three stacked 64x64 RGB frames


def _median_time(fn, repeats: int) -> float:
    jax.block_until_ready(fn())  # compiles
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _batch(rng, lead: tuple[int, ...]) -> Batch:
    return Batch(jnp.asarray(rng.integers(0, 256, (*lead, *SHAPE), dtype=np.uint8)),
                 jnp.asarray(rng.uniform(-1, 1, (*lead, 6)).astype(np.float32)),
                 jnp.asarray(rng.normal(size=lead).astype(np.float32)),
                 jnp.asarray(rng.integers(0, 256, (*lead, *SHAPE), dtype=np.uint8)))


def _windows(rng, lead: tuple[int, ...], horizon: int) -> WindowBatch:
    steps = _batch(rng, (*lead, horizon))
    return WindowBatch(steps.obs[..., 0, :, :, :], steps.action, steps.reward, steps.next_obs,
                       jnp.ones((*lead, horizon), jnp.float32))


def _members(model: str, width: str, decoder: str, horizon: int):
    """The member vmapped and the member in turn (``member_axis``) at these widths."""
    encoder, dynamics, decoder_channels = WIDTHS[width]
    if model == "conv":
        return [ConvMember(SHAPE, ACTION, encoder, dynamics, decoder_channels, 256, decoder, axis)
                for axis in ("vmap", "map")]
    return [LatentConvMember(SHAPE, ACTION, encoder, dynamics, decoder_channels, 256, decoder, latent_size=256,
                             horizon=horizon, member_axis=axis) for axis in ("vmap", "map")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--members", nargs="+", type=int, default=[1, 5, 10])
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--widths", nargs="+", default=["cpu", "paper"], choices=sorted(WIDTHS))
    parser.add_argument("--decoders", nargs="+", default=["subpixel", "transposed"])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--models", nargs="+", default=["conv"], choices=["conv", "conv_latent"])
    parser.add_argument("--horizon", type=int, default=4, help="conv_latent's training window")
    parser.add_argument("--json")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    rows, summary = [], {"batch": args.batch, "envs": args.envs, "device": jax.devices()[0].device_kind}
    for model, width, decoder in [(m, w, d) for m in args.models for w in args.widths for d in args.decoders]:
        member, mapped = _members(model, width, decoder, args.horizon)
        latent = model == "conv_latent"
        frames_per_row = args.horizon if latent else 1  # predicted frames per training row
        tx = optax.adam(1e-4)
        step = jax.jit(_step_all(member, tx))
        step_map = jax.jit(_step_all(mapped, tx))
        # One imagined step: from the carried latent (dynamics, decoder) or from the stack (all of it).
        predict = jax.jit(jax.vmap(lambda p, s, o, a: step_member(member, p, s, o, a)))
        predict_map = jax.jit(over_members(mapped, lambda p, s, o, a: step_member(mapped, p, s, o, a)))
        one_predict = jax.jit(lambda p, s, o, a: step_member(member, p, s, o, a))
        for m in args.members:
            params = init_ensemble(member, jax.random.split(jax.random.PRNGKey(0), m), _batch(rng, (2,)))
            opt = jax.vmap(tx.init)(params)
            batch = _windows(rng, (m, args.batch), args.horizon) if latent else _batch(rng, (m, args.batch))
            vmapped = _median_time(lambda: step(params, opt, batch)[2], args.repeats)
            in_turn = _median_time(lambda: step_map(params, opt, batch)[2], args.repeats)
            singles = [jax.tree.map(lambda x: x[i:i + 1], (params, opt, batch)) for i in range(m)]
            looped = _median_time(lambda: [step(*s)[2] for s in singles], args.repeats)
            per = max(1, args.envs // m)
            envs = _batch(rng, (m, per))
            lat = (jax.jit(jax.vmap(member.latent_of))(params, jnp.asarray(envs.obs, jnp.float32))
                   if latent else None)  # [M, per, D]
            roll_v = _median_time(lambda: predict(params, lat, envs.obs, envs.action), args.repeats)
            roll_m = _median_time(lambda: predict_map(params, lat, envs.obs, envs.action), args.repeats)
            # The agent's case: N envs each in a uniformly random member, routed to their members.
            flat_obs = envs.obs.reshape(m * per, *SHAPE)
            flat_act = envs.action.reshape(m * per, 6)
            flat_lat = None if lat is None else lat.reshape(m * per, -1)
            ids = jax.random.randint(jax.random.PRNGKey(m), (m * per,), 0, m)
            routed = jax.jit(lambda p, i, s, o, a: route_members(mapped, p, i, o, a, group_capacity(m * per, m),
                                                                 latent=s))
            gathered = jax.jit(lambda p, i, s, o, a: step_gathered(member, p, i, s, o, a))
            roll_r = _median_time(lambda: routed(params, ids, flat_lat, flat_obs, flat_act), args.repeats)
            roll_g = _median_time(lambda: gathered(params, ids, flat_lat, flat_obs, flat_act), args.repeats)
            members = [member_params(params, i) for i in range(m)]
            roll_l = _median_time(lambda: [one_predict(members[i], None if lat is None else lat[i], envs.obs[i],
                                                       envs.action[i]) for i in range(m)], args.repeats)
            train_v, train_m, train_l = (m * args.batch * frames_per_row / t for t in (vmapped, in_turn, looped))
            roll_fv, roll_fm, roll_fl = (m * per / t for t in (roll_v, roll_m, roll_l))
            rows.append([f"{model} {width} {decoder}", str(m), f"{train_v:,.1f}", f"{train_m:,.1f}",
                         f"{train_l:,.1f}", f"{looped / vmapped:.2f}x", f"{looped / in_turn:.2f}x", f"{roll_fv:,.0f}",
                         f"{roll_fm:,.0f}", f"{roll_fl:,.0f}", f"{roll_l / roll_v:.2f}x", f"{roll_l / roll_m:.2f}x",
                         f"{m * per / roll_r:,.0f}", f"{m * per / roll_g:,.0f}"])
            key = f"{width}/{decoder}/M{m}" if model == "conv" else f"{model}/{width}/{decoder}/M{m}"
            summary[key] = {
                "train_frames_per_s": {"vmap": round(train_v, 1), "in_turn": round(train_m, 1), "loop": round(train_l, 1)},
                "rollout_frames_per_s": {"vmap": round(roll_fv), "in_turn": round(roll_fm), "loop": round(roll_fl),
                                         "random_members_routed": round(m * per / roll_r),
                                         "random_members_gathered": round(m * per / roll_g)}}
    print_table(f"visual world model, 64x64x9 stacks, batch {args.batch} per member, {args.envs} envs",
                ["model / widths / decoder", "M", "train frames/s: vmap", "in turn", "loop", "vmap ÷ loop",
                 "in turn ÷ loop", "rollout frames/s: vmap", "in turn", "loop", "vmap ÷ loop", "in turn ÷ loop",
                 "random members: routed", "gathered"], rows)
    emit_summary(summary, args.json)


if __name__ == "__main__":
    main()
