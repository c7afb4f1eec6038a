"""Env-steps/s of rollouts in a world-model ensemble with envs spread over members, as a
ratio to the same rollout with every env in one member ("route data to weights").

A rollout is what PPO's collection does: the GRU policy acts, the ensemble steps, episodes
auto-reset and the sampler picks members. Cases, all with M members and the default
CartPole model: every env in one member (``wm``, the baseline); a random member per
episode (``dr``); a random member every step (``dr_step``, independent and stratified);
and the gather path (each env fetches its member's weights) for reference.

    .venv/bin/python benchmarks/world_model_step.py [--quick] [--json PATH]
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
import jax.numpy as jnp

from common import emit_summary, synthetic_ensemble
from powerkit.agents.ppo.networks import build_network
from powerkit.agents.ppo.params import RecurrentPPOParams
from powerkit.envs.spaces import ActionSpec
from powerkit.envs.termination import cartpole_terminated
from powerkit.samplers.dr import make_dr, make_dr_step
from powerkit.samplers.params import DRParams, DRStepParams, WMSamplerParams
from powerkit.samplers.wm import make_wm
from powerkit.worldmodels.env import EnsembleBatchEnv, WorldModelEnv, WorldModelEnvParams
from powerkit.worldmodels.mlp import MLPMember
from powerkit.worldmodels.params import MLPWorldModelParams


def synthetic_env(members: int) -> WorldModelEnv:
    cfg = MLPWorldModelParams()
    member = MLPMember((4,), ActionSpec(discrete=True, size=2), tuple(cfg.hidden_sizes), cfg.activation)
    # Small predicted changes keep episodes long, as a trained CartPole model's do.
    params = synthetic_ensemble(member, members, jax.random.PRNGKey(0), target_std=0.002)
    start = jax.random.uniform(jax.random.PRNGKey(1), (256, 4), minval=-0.05, maxval=0.05)
    return WorldModelEnv(member, WorldModelEnvParams(params, start), cartpole_terminated, 500, None, None)


def make_rollout(env: EnsembleBatchEnv, steps: int, with_policy: bool):
    cfg = RecurrentPPOParams()  # network: gru
    network = build_network(cfg, env)
    n = env.num_envs
    net_params = network.init(jax.random.PRNGKey(2), network.initial_hidden(n),
                              (jnp.zeros((1, n, *env.obs_shape)), jnp.zeros((1, n), bool)))

    def rollout(key, env_params):
        obs, state = env.reset(key, env_params)

        def step(carry, key):
            obs, state, hidden, done = carry
            k_act, k_env = jax.random.split(key)
            if with_policy:
                hidden, pi, _ = network.apply(net_params, hidden, (obs[None], done[None]))
                action = pi.sample(seed=k_act)[0]
            else:
                action = env.action_spec.random(k_act, n)
            out = env.step(k_env, state, action, env_params)
            return (out.obs, out.state, hidden, out.done), out.reward.sum()

        carry = (obs, state, network.initial_hidden(n), jnp.zeros(n, bool))
        _, rewards = jax.lax.scan(step, carry, jax.random.split(key, steps))
        return rewards.sum()

    # The ensemble's weights are an argument of the program, as in training (not constants).
    jitted = jax.jit(rollout)
    return lambda key: jitted(key, env.params)


def interleaved_medians(fns: list, repeats: int) -> list[float]:
    """Median seconds per call of each function, timed round-robin so that a machine whose
    speed drifts (as this VM's does) slows every case alike instead of a few."""
    for fn in fns:
        jax.block_until_ready(fn(jax.random.PRNGKey(0)))  # compile
    times = [[] for _ in fns]
    for r in range(repeats):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(jax.random.PRNGKey(r + 1)))
            times[i].append(time.perf_counter() - t0)
    return [statistics.median(t) for t in times]


CASES = [
    ("all envs in one member (wm)", lambda: make_wm(WMSamplerParams(member=0)), "grouped"),
    ("member per episode (dr)", lambda: make_dr(DRParams()), "grouped"),
    ("member every step (dr_step)", lambda: make_dr_step(DRStepParams()), "grouped"),
    ("member every step, stratified", lambda: make_dr_step(DRStepParams(stratified=True)), "grouped"),
    ("per episode, gather weights", lambda: make_dr(DRParams()), "gather"),
    ("every step, gather weights", lambda: make_dr_step(DRStepParams()), "gather"),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("--members", type=int, default=10)
    ap.add_argument("--envs", type=int, nargs="+", default=None, help="default: 32 (our PPO default) and 256")
    ap.add_argument("--no-gather", action="store_true",
                    help="skip the gather reference (it copies every env's weights: minutes per case at N >= 1024)")
    args = ap.parse_args()
    cases = [c for c in CASES if not (args.no_gather and c[2] == "gather")]
    envs = args.envs or ([32] if args.quick else [32, 256])
    steps, repeats = (64, 2) if args.quick else (500, 7)
    wm_env = synthetic_env(args.members)
    results = []
    print(f"jax {jax.__version__} on {jax.default_backend()}; M={args.members}; model {wm_env.member.sizes}; "
          f"{steps} steps per rollout, median of {repeats} interleaved repeats")
    for n in envs:
        for with_policy in (True, False):
            envs_ = [EnsembleBatchEnv(wm_env, make_sampler(), n, routing=routing) for _, make_sampler, routing in cases]
            seconds = interleaved_medians([make_rollout(e, steps, with_policy) for e in envs_], repeats)
            base = steps * n / seconds[0]
            for (name, _, routing), env, secs in zip(cases, envs_, seconds):
                sps = steps * n / secs
                row = {"envs": n, "policy": with_policy, "case": name, "routing": routing,
                       "capacity": env.capacity, "env_steps_per_s": sps, "ratio_to_one_member": sps / base}
                results.append(row)
                print(f"  N={n:4d} {'rollout (GRU policy)' if with_policy else 'env only (random actions)':27s} "
                      f"{name:32s} {sps:10.0f} env-steps/s  x{sps / base:.2f}", flush=True)
    summary = {"benchmark": "world_model_step", "members": args.members, "model": list(wm_env.member.sizes),
               "steps": steps, "results": results}
    emit_summary(summary, args.json)


if __name__ == "__main__":
    main()
