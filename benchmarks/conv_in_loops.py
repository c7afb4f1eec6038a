"""The pixel agent's PPO epoch: the conv GRU's minibatch gradients inside a scan, with
``flax.linen.Conv`` and with ``powerkit.layers.Conv`` (the same network, params and values;
a backward pass whose convolutions XLA:CPU keeps on its fast path inside loops).

One epoch as ``powerkit.agents.ppo.train`` runs it: the rollout's ``[T, N]`` frames split
over the envs into minibatches, one Adam step per minibatch in a ``lax.scan``; beside it the
same minibatch step as a program of its own, called from Python. Frames/s of gradient,
median of the repeats after one compiling call, all in one process.

    .venv/bin/python benchmarks/conv_in_loops.py                   # experiments/cheetah_visual.yaml's agent
    .venv/bin/python benchmarks/conv_in_loops.py --torso arlbench  # ARLBench's torso on stacks
"""

from __future__ import annotations

import argparse
import statistics
import time

from powerkit.xla import configure_xla

configure_xla()

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

import powerkit.agents.ppo.networks as networks
from powerkit.envs.spaces import ActionSpec
from powerkit.layers import Conv

from common import emit_summary, print_table

TORSOS = {  # name: (channels, dense, newest frame only)
    "cpu": ((16, 32, 32), 256, True),  # experiments/cheetah_visual.yaml
    "arlbench": ((32, 64, 64), 512, False),
}


def timed(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def measure(conv_cls, torso: str, steps: int, envs: int, minibatches: int, repeats: int) -> dict[str, float]:
    channels, dense, newest = TORSOS[torso]
    networks.Conv = conv_cls  # the module ConvRecurrentActorCritic builds its torso from
    try:
        net = networks.ConvRecurrentActorCritic(ActionSpec(False, 6, (-1.0,) * 6, (1.0,) * 6), 128,
                                                newest_frame_only=newest, torso_channels=channels,
                                                torso_dense=dense)
        per_mb = envs // minibatches
        key = jax.random.PRNGKey(0)
        obs = jax.random.uniform(key, (steps, envs, 64, 64, 9), maxval=255.0)
        resets = jnp.zeros((steps, envs), bool)
        actions = jax.random.normal(key, (steps, envs, 6))
        hidden = jnp.zeros((envs, 128))
        params = net.init(key, hidden[:per_mb], (obs[:1, :per_mb], resets[:1, :per_mb]))
        tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(1e-3))

        def loss(p, h, o, r, a):
            _, pi, value = net.apply(p, h, (o, r))
            return -pi.log_prob(a).mean() + (value ** 2).mean()

        def step(p, opt, h, o, r, a):
            grads = jax.grad(loss)(p, h, o, r, a)
            updates, opt = tx.update(grads, opt, p)
            return optax.apply_updates(p, updates), opt

        def epoch(p, opt, h, o, r, a):
            def split(x):  # [T, N, ...] -> [minibatches, T, N / minibatches, ...]
                return jnp.swapaxes(x.reshape(x.shape[0], minibatches, per_mb, *x.shape[2:]), 0, 1)

            mbs = (h.reshape(minibatches, per_mb, -1), split(o), split(r), split(a))
            return jax.lax.scan(lambda c, mb: (step(*c, *mb), None), (p, opt), mbs)[0]

        opt = tx.init(params)
        alone = timed(jax.jit(step), params, opt, hidden[:per_mb], obs[:, :per_mb], resets[:, :per_mb],
                      actions[:, :per_mb], repeats=repeats)
        in_scan = timed(jax.jit(epoch), params, opt, hidden, obs, resets, actions, repeats=repeats)
    finally:
        networks.Conv = Conv
    return {"alone": steps * per_mb / alone, "in_scan": steps * envs / in_scan}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--torso", choices=sorted(TORSOS), default="cpu")
    parser.add_argument("--steps", type=int, default=64)
    parser.add_argument("--envs", type=int, default=32)
    parser.add_argument("--minibatches", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", help="also write the summary line here")
    args = parser.parse_args()
    results = {name: measure(cls, args.torso, args.steps, args.envs, args.minibatches, args.repeats)
               for name, cls in (("flax", nn.Conv), ("powerkit", Conv))}
    rows = [[name, f"{r['alone']:,.0f}", f"{r['in_scan']:,.0f}", f"{r['in_scan'] / r['alone']:.2f}x"]
            for name, r in results.items()]
    print_table(f"conv GRU gradient frames/s, torso {args.torso}, {args.steps} steps x {args.envs} envs, "
                f"{args.minibatches} minibatches", ["conv", "step alone", "epoch (scan)", "scan / alone"], rows)
    summary = {"benchmark": "conv_in_loops", "torso": args.torso, **{
        f"{name}_{k}_frames_per_s": round(v, 1) for name, r in results.items() for k, v in r.items()},
        "speedup_in_scan": round(results["powerkit"]["in_scan"] / results["flax"]["in_scan"], 2)}
    emit_summary(summary, args.json)


if __name__ == "__main__":
    main()
