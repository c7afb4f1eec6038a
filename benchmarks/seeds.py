"""Vmapped seeds vs one seed at a time: env-steps/s of recurrent PPO in the CartPole
world-model ensemble, measured in one process.

  (a) ``S`` agents vmapped in one program (``evaluate.seeds: S``: what the pipeline does)
  (b) the same ``S`` agents trained one after another with the single-seed program

Both use the pipeline's own code (``make_ppo``/``make_chunk`` on an ``EnsembleBatchEnv``
with the dr sampler) and the default agent settings; the ensemble is a freshly initialised
M-member MLP (speed does not depend on what it learned). Each program is compiled and
warmed up first; times are medians over ``--repeats`` chunks.

    .venv/bin/python benchmarks/seeds.py            # S = 5 (a few minutes on 2 CPU cores)
    .venv/bin/python benchmarks/seeds.py --quick    # smoke check
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp

import powerkit  # noqa: F401  (XLA flags before JAX starts)
from powerkit.agents.ppo.train import make_chunk, make_network, make_ppo
from powerkit.config import DRParams, GymnaxEnvParams, RecurrentPPOParams
from powerkit.envs.gymnax_env import make_env
from powerkit.samplers.dr import make_dr
from powerkit.worldmodels.env import EnsembleBatchEnv, WorldModelEnv, WorldModelEnvParams
from powerkit.worldmodels.mlp import EnsembleParams, MLPSpec, Normalizer, init_layers

from common import emit_summary, print_table


def ensemble_env(real_env, members: int, num_envs: int) -> EnsembleBatchEnv:
    spec = MLPSpec(real_env.obs_dim, real_env.action_spec, (256, 256, 256))
    params = EnsembleParams(init_layers(spec, jax.random.split(jax.random.PRNGKey(0), members)),
                            Normalizer(jnp.zeros(spec.obs_dim), jnp.ones(spec.obs_dim)),
                            Normalizer(jnp.zeros(spec.out_dim), jnp.ones(spec.out_dim)))
    start = jax.random.uniform(jax.random.PRNGKey(1), (256, spec.obs_dim), minval=-0.05, maxval=0.05)
    wm = WorldModelEnv(spec, WorldModelEnvParams(params, start), real_env.termination_fn, real_env.max_steps,
                       real_env.observation_space(), real_env.action_space())
    return EnsembleBatchEnv(wm, make_dr(DRParams()), num_envs)


def timed_chunks(chunk, state, repeats: int) -> float:
    state, _ = chunk(state)  # compile + warm-up
    jax.block_until_ready(state)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        state, metrics = chunk(state)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--updates", type=int, default=4, help="PPO updates per timed chunk")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--json", help="also write the summary line here")
    args = parser.parse_args()
    if args.quick:
        args.seeds, args.updates, args.repeats = 2, 1, 1

    cfg = RecurrentPPOParams()
    real_env = make_env(GymnaxEnvParams(env_id="CartPole-v1"))
    env = ensemble_env(real_env, 10, cfg.num_envs)
    init, update = make_ppo(cfg, env, make_network(cfg, env, recurrent=True))
    chunk = make_chunk(update, args.updates)
    keys = jax.random.split(jax.random.PRNGKey(0), args.seeds)
    steps = args.updates * cfg.num_envs * cfg.num_steps

    vmapped = timed_chunks(jax.jit(jax.vmap(chunk)), jax.jit(jax.vmap(init))(keys), args.repeats)
    single_chunk, single_init = jax.jit(chunk), jax.jit(init)
    one = timed_chunks(single_chunk, single_init(keys[0]), args.repeats)
    looped = one * args.seeds  # the same program for every seed: one compile, S runs

    sps_v, sps_l = args.seeds * steps / vmapped, args.seeds * steps / looped
    print_table(f"{args.seeds} seeds of recurrent PPO in a 10-member CartPole ensemble "
                f"({cfg.num_envs} envs x {cfg.num_steps} steps, {args.updates} updates per chunk)",
                ["", "s per chunk (all seeds)", "env-steps/s"],
                [["vmapped (one program)", f"{vmapped:.2f}", f"{sps_v:,.0f}"],
                 ["one seed at a time", f"{looped:.2f}", f"{sps_l:,.0f}"]])
    emit_summary({"benchmark": "seeds", "seeds": args.seeds, "vmapped_sps": sps_v, "looped_sps": sps_l,
                  "vmapped_over_looped": sps_v / sps_l}, args.json)


if __name__ == "__main__":
    main()
