"""Seconds per epoch of world-model ensemble training: vmapped over members vs a Python loop.

Uses the real training code (``powerkit.worldmodels.train.make_epoch``) with the default
CartPole model from ``MLPWorldModelParams`` on synthetic data, and relates the vmapped
throughput to the rate of one large float32 matmul measured in the same process.

    .venv/bin/python benchmarks/ensemble_training.py            # full (minutes on 2 CPU cores)
    .venv/bin/python benchmarks/ensemble_training.py --quick    # smoke check
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Callable

# XLA reads its flags once, when JAX starts its backend, and importing gymnax starts it:
# set them before anything else is imported.
from powerkit.xla import configure_xla

configure_xla()

import jax
import jax.numpy as jnp
import numpy as np
import optax

from powerkit.data.transitions import Transitions
from powerkit.envs.spaces import ActionSpec
from powerkit.worldmodels.member import init_ensemble
from powerkit.worldmodels.mlp import MLPMember
from powerkit.worldmodels.params import MLPWorldModelParams
from powerkit.worldmodels.train import make_epoch, member_keys_for, training_rows

from common import emit_summary, print_table


def median_time(fn: Callable[[], object], repeats: int) -> tuple[float, list[float]]:
    """One warm-up call (compiles), then ``repeats`` timed calls; each result is blocked on."""
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def matmul_gflops(n: int, repeats: int) -> float:
    ka, kb = jax.random.split(jax.random.key(123))
    a = jax.random.normal(ka, (n, n), jnp.float32)
    b = jax.random.normal(kb, (n, n), jnp.float32)
    mm = jax.jit(lambda a, b: a @ b)
    t, _ = median_time(lambda: mm(a, b), repeats)
    return 2 * n**3 / t / 1e9


def layer_matmul_gflops(members: int, rows: int, width: int, repeats: int) -> float:
    """The rate of the model's own widest matmul shape, batched over members as in training
    ([M, rows, width] @ [M, width, width]), ten chained in one program so dispatch is amortised."""
    kx, kw = jax.random.split(jax.random.key(321))
    x = jax.random.normal(kx, (members, rows, width), jnp.float32)
    w = jax.random.normal(kw, (members, width, width), jnp.float32) / width**0.5

    @jax.jit
    def chain(x, w):
        for _ in range(10):
            x = jnp.einsum("mbi,mio->mbo", x, w)
        return x

    t, _ = median_time(lambda: chain(x, w), repeats)
    return 10 * 2 * members * rows * width * width / t / 1e9


def epoch_flops(spec: MLPMember, rows_used: int, members: int) -> float:
    """2*in*out per layer and row forward, x3 for forward+backward, x rows used, x members."""
    per_row = sum(2 * i * o for i, o in zip(spec.sizes[:-1], spec.sizes[1:]))
    return 3.0 * per_row * rows_used * members


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes for a smoke check")
    ap.add_argument("--json", metavar="PATH", help="also write the summary JSON here")
    ap.add_argument("--rows", type=int, default=None, help="dataset rows N (default 90000; quick 4096)")
    ap.add_argument("--members", type=int, nargs="+", default=None, help="ensemble sizes (default 1 5 10 25; quick 1 5)")
    ap.add_argument("--repeats", type=int, default=None, help="timed repeats per measurement (default 3; quick 2)")
    ap.add_argument("--matmul-n", type=int, default=None, help="matmul size (default 2048; quick 512)")
    ap.add_argument("--hidden-sizes", type=int, nargs="+", default=None,
                    help="hidden layer widths (default: MLPWorldModelParams().hidden_sizes, the CartPole default)")
    args = ap.parse_args()

    rows = args.rows or (4096 if args.quick else 90_000)
    member_counts = args.members or ([1, 5] if args.quick else [1, 5, 10, 25])
    repeats = args.repeats or (2 if args.quick else 3)
    n_mm = args.matmul_n or (512 if args.quick else 2048)

    cfg = MLPWorldModelParams()
    hidden = tuple(args.hidden_sizes or cfg.hidden_sizes)
    spec = MLPMember(obs_shape=(4,), action=ActionSpec(discrete=True, size=2), hidden_sizes=hidden,
                     activation=cfg.activation)
    batch_size = cfg.batch_size
    width = max(spec.hidden_sizes)  # the layer shape whose matmul rate bounds training's
    n_batches = rows // batch_size
    rows_used = n_batches * batch_size

    print(f"jax {jax.__version__} on {jax.devices()[0].platform} ({jax.devices()}); "
          f"model {list(spec.sizes)} ({spec.activation}), batch {batch_size}, rows {rows} "
          f"({n_batches} minibatches, {rows_used} rows used per epoch), repeats {repeats}")

    mm_rate = matmul_gflops(n_mm, repeats=max(repeats, 5))
    print(f"float32 matmul {n_mm}x{n_mm}: {mm_rate:.1f} GFLOP/s")

    # A synthetic dataset laid out as powerkit stores one (one long episode, each observation
    # stored once, rows naming their two frames by index), fed as train_members feeds it:
    # through the member's ``encode`` when it has one (the MLP: features and normalised
    # targets of the whole split, once), else as frames gathered per minibatch.
    rng = np.random.default_rng(0)
    frames = rng.normal(size=(rows + 1, spec.obs_dim)).astype(np.float32)
    index = np.arange(rows, dtype=np.int64)
    dataset = Transitions(
        frames=frames, obs_index=index, next_index=index + 1,
        action=rng.integers(0, spec.action.size, rows).astype(np.int32),
        reward=rng.normal(size=rows).astype(np.float32), terminated=np.zeros(rows, bool),
        timeout=np.zeros(rows, bool), episode_id=np.zeros(rows, np.int64), start_index=np.zeros(1, np.int64),
    )
    example = dataset.batch(index)  # what members fit their fixed normalisers on, as in train_ensemble
    kmodel = jax.random.key(0)
    first = init_ensemble(spec, member_keys_for(kmodel, 1)[0], example)
    data = training_rows(spec, jax.tree.map(lambda x: x[0], first), dataset)
    tx = optax.adam(cfg.lr)
    # One jitted function; it retraces per leading member axis M (M members, or 1 for the loop).
    epoch_fn = jax.jit(make_epoch(spec, tx, batch_size, rows))

    results = []
    for m in member_counts:
        init_keys, data_keys = member_keys_for(kmodel, m)
        params = init_ensemble(spec, init_keys, example)
        opt_state = jax.vmap(tx.init)(params)

        vmapped_s, _ = median_time(lambda: epoch_fn(params, opt_state, data_keys, 0, data), repeats)

        # The loop: each member alone, as a stack of one, through the M=1 program.
        singles = [
            (jax.tree.map(lambda p: p[i : i + 1], params), jax.tree.map(lambda p: p[i : i + 1], opt_state),
             data_keys[i : i + 1])
            for i in range(m)
        ]
        jax.block_until_ready(singles)

        def loop():
            return [epoch_fn(p, o, k, 0, data) for p, o, k in singles]

        loop_s, _ = median_time(loop, repeats)

        flops = epoch_flops(spec, rows_used, m)
        gflops = flops / vmapped_s / 1e9
        layer_rate = layer_matmul_gflops(m, batch_size, width, repeats=max(repeats, 5))
        results.append({
            "members": m, "vmapped_s": vmapped_s, "loop_s": loop_s, "speedup": loop_s / vmapped_s,
            "gflops": gflops, "fraction_of_matmul": gflops / mm_rate,
            "layer_matmul_gflops": layer_rate, "fraction_of_layer_matmul": gflops / layer_rate,
            "loop_gflops": flops / loop_s / 1e9, "gflop_per_epoch": flops / 1e9,
        })
        print(f"  M={m}: vmapped {vmapped_s:.3f}s, loop {loop_s:.3f}s", flush=True)

    print_table(
        f"World-model ensemble training, s/epoch (rows {rows}, batch {batch_size}, model {list(spec.sizes)})",
        ["members", "GFLOP/epoch", "vmapped s/epoch", "loop s/epoch", "loop/vmapped",
         "vmapped GFLOP/s", "of matmul rate", "layer-shape matmul GFLOP/s", "of layer-shape rate"],
        [[str(r["members"]), f"{r['gflop_per_epoch']:.1f}", f"{r['vmapped_s']:.3f}", f"{r['loop_s']:.3f}",
          f"{r['speedup']:.2f}x", f"{r['gflops']:.1f}", f"{r['fraction_of_matmul']:.0%}",
          f"{r['layer_matmul_gflops']:.1f}", f"{r['fraction_of_layer_matmul']:.0%}"] for r in results],
    )
    print(f"matmul reference: float32 {n_mm}x{n_mm} at {mm_rate:.1f} GFLOP/s; layer-shape reference: "
          f"[M, {batch_size}, {width}] @ [M, {width}, {width}]")

    summary = {
        "benchmark": "ensemble_training", "quick": args.quick, "platform": jax.devices()[0].platform,
        "matmul_n": n_mm, "matmul_gflops": mm_rate, "rows": rows, "rows_used": rows_used,
        "model": list(spec.sizes), "activation": spec.activation, "batch_size": batch_size,
        "repeats": repeats, "results": results,
    }
    emit_summary(summary, args.json)


if __name__ == "__main__":
    main()
