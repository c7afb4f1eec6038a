"""Vmapped seeds vs one seed at a time: env-steps/s of recurrent PPO in the CartPole
world-model ensemble, measured in one process.

  (a) ``S`` agents vmapped in one program (``evaluate.seeds: S``, ``seed_parallelism: vmap``)
  (b) the same ``S`` agents trained one after another with the single-seed program
      (``seed_parallelism: loop``, what ``auto`` picks on a CPU)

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

# XLA reads its flags once, when JAX starts its backend, and importing gymnax starts it:
# set them before anything else is imported.
from powerkit.xla import configure_xla

configure_xla()

import jax

from powerkit.agents.ppo.networks import build_network
from powerkit.agents.ppo.params import RecurrentPPOParams
from powerkit.agents.ppo.train import make_chunk, make_ppo
from powerkit.envs.gymnax_env import make_env
from powerkit.envs.params import GymnaxEnvParams
from powerkit.samplers.dr import make_dr
from powerkit.samplers.params import DRParams
from powerkit.worldmodels.env import EnsembleBatchEnv, WorldModelEnv, WorldModelEnvParams
from powerkit.worldmodels.mlp import MLPMember

from common import emit_summary, print_table, synthetic_ensemble


def ensemble_env(real_env, members: int, num_envs: int) -> EnsembleBatchEnv:
    member = MLPMember(tuple(real_env.obs_shape), real_env.action_spec, (256, 256, 256))
    params = synthetic_ensemble(member, members, jax.random.PRNGKey(0))
    start = jax.random.uniform(jax.random.PRNGKey(1), (256, *member.obs_shape), minval=-0.05, maxval=0.05)
    wm = WorldModelEnv(member, WorldModelEnvParams(params, start), real_env.termination_fn, real_env.max_steps,
                       real_env.observation_space(), real_env.action_space())
    return EnsembleBatchEnv(wm, make_dr(DRParams()), num_envs)


def timed_chunks(chunk, state, env_params, repeats: int) -> float:
    state, _ = chunk(state, env_params)  # compile + warm-up
    jax.block_until_ready(state)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        state, metrics = chunk(state, env_params)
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
    init, update = make_ppo(cfg, env, build_network(cfg, env))  # cfg.network: gru
    chunk = make_chunk(update, args.updates)
    keys = jax.random.split(jax.random.PRNGKey(0), args.seeds)
    steps = args.updates * cfg.num_envs * cfg.num_steps
    env_params = env.params  # the ensemble's weights: shared by every seed, not vmapped over

    vmapped_init, vmapped_chunk = jax.jit(jax.vmap(init, (0, None))), jax.jit(jax.vmap(chunk, (0, None)))
    vmapped = timed_chunks(vmapped_chunk, vmapped_init(keys, env_params), env_params, args.repeats)
    single_chunk, single_init = jax.jit(chunk), jax.jit(init)
    one = timed_chunks(single_chunk, single_init(keys[0], env_params), env_params, args.repeats)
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
