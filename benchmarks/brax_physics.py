"""Env-steps/s of Brax physics through powerkit's adapter (``powerkit.envs.brax_env``), per
env, backend and batch size: random actions, every env auto-resetting, ``T`` steps in one
jitted ``lax.scan`` (what curation and evaluation run), and the same scan with the
``BatchStep`` the pipeline uses (``GymnaxBatchEnv``, whose ``batch_step`` resets only in
steps where an episode ended). Also, in the same process: brax's own ``env.step`` without
our wrapper (the adapter's cost as a ratio) and, with ``--reset-every-step``, the adapter's
single-env ``step`` vmapped, which computes the reset at every step (the gain of resetting
only where needed).

    .venv/bin/python benchmarks/brax_physics.py [--envs hopper halfcheetah] [--backends ...]
        [--batch 16 64 256] [--steps 100] [--repeats 3] [--no-raw] [--reset-every-step] [--json PATH]
"""

from __future__ import annotations

import argparse
import statistics
import time

from powerkit.xla import configure_xla

configure_xla()

import jax

from common import emit_summary, print_table
from powerkit.agents.ppo.batch_env import GymnaxBatchEnv
from powerkit.envs.brax_env import make_brax_env
from powerkit.envs.params import BraxEnvParams


def timed(fn, key, repeats: int) -> tuple[float, float]:
    """(compile + first run seconds, median seconds of ``repeats`` further runs)."""
    start = time.perf_counter()
    jax.block_until_ready(fn(key))
    first = time.perf_counter() - start
    times = []
    for i in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(jax.random.fold_in(key, i + 1)))
        times.append(time.perf_counter() - start)
    return first, statistics.median(times)


def adapter_scan(env, batch: int, steps: int):
    envs = GymnaxBatchEnv(env, batch)

    @jax.jit
    def run(key):
        _, state = envs.reset(key)

        def body(state, k):
            ka, ks = jax.random.split(k)
            out = envs.step(ks, state, env.action_spec.random(ka, batch))
            return out.state, out.reward.sum()

        return jax.lax.scan(body, state, jax.random.split(key, steps))[1]

    return run


def reset_every_step_scan(env, batch: int, steps: int):
    """``vmap(env.step)``: the reset computed for every env at every step, selected where
    an episode ended (what ``batch_step`` avoids)."""
    step = jax.vmap(env.step)

    @jax.jit
    def run(key):
        _, state = jax.vmap(env.reset)(jax.random.split(key, batch))

        def body(state, k):
            ka, ks = jax.random.split(k)
            out = step(jax.random.split(ks, batch), state, env.action_spec.random(ka, batch))
            return out[1], out[2].sum()

        return jax.lax.scan(body, state, jax.random.split(key, steps))[1]

    return run


def raw_scan(env, batch: int, steps: int):
    """Brax's own step, vmapped, no time limit or reset: what the physics alone costs."""
    brax_env = env.env

    @jax.jit
    def run(key):
        state = jax.vmap(brax_env.reset)(jax.random.split(key, batch))

        def body(state, k):
            state = jax.vmap(brax_env.step)(state, env.action_spec.random(k, batch))
            return state, state.reward.sum()

        return jax.lax.scan(body, state, jax.random.split(key, steps))[1]

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["hopper", "halfcheetah"])
    parser.add_argument("--backends", nargs="+", default=["generalized", "positional", "spring", "mjx"])
    parser.add_argument("--batch", nargs="+", type=int, default=[16, 64, 256])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-raw", action="store_true", help="skip brax's own step without the adapter")
    parser.add_argument("--reset-every-step", action="store_true",
                        help="also time vmap(step), which resets every env at every step")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    rows, summary = [], {"steps": args.steps, "cases": []}
    key = jax.random.PRNGKey(0)
    for env_id in args.envs:
        for backend in args.backends:
            env = make_brax_env(BraxEnvParams(env_id=env_id, backend=backend))
            for batch in args.batch:
                compile_s, run_s = timed(adapter_scan(env, batch, args.steps), key, args.repeats)
                rate = batch * args.steps / run_s
                raw_rate = None
                if not args.no_raw:
                    raw_rate = batch * args.steps / timed(raw_scan(env, batch, args.steps), key, args.repeats)[1]
                every_rate = None
                if args.reset_every_step:
                    every_rate = batch * args.steps / timed(reset_every_step_scan(env, batch, args.steps), key,
                                                            args.repeats)[1]
                rows.append([env_id, backend, str(batch), f"{compile_s:.1f}", f"{rate:,.0f}",
                             "–" if raw_rate is None else f"{raw_rate:,.0f}",
                             "–" if raw_rate is None else f"{rate / raw_rate:.2f}",
                             "–" if every_rate is None else f"{every_rate:,.0f}",
                             "–" if every_rate is None else f"{rate / every_rate:.2f}"])
                summary["cases"].append({"env": env_id, "backend": backend, "batch": batch, "compile_s": compile_s,
                                         "steps_per_s": rate, "raw_steps_per_s": raw_rate,
                                         "reset_every_step_steps_per_s": every_rate})
                print(f"{env_id} {backend} x{batch}: {rate:,.0f} steps/s (compile {compile_s:.1f} s)", flush=True)
    print_table("Brax physics, random actions, one jitted scan",
                ["env", "backend", "envs", "compile + first (s)", "adapter steps/s", "brax step only", "ratio",
                 "reset every step", "adapter / that"], rows)
    emit_summary(summary, args.json)


if __name__ == "__main__":
    main()
