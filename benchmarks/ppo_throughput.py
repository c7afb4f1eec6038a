"""Env-steps/s of recurrent (GRU) PPO on the real CartPole-v1 (gymnax), and its learning curve.

Two settings, measured in one process with the real training code
(``powerkit.agents.ppo.train.make_ppo`` / ``make_chunk``):

  (a) PureJaxRL ``ppo_rnn``: 4 envs x 128 steps, 4 epochs x 4 minibatches, GRU 128, lr 2.5e-4, relu
  (b) our defaults, ``powerkit.agents.ppo.params.RecurrentPPOParams()``

Both train for the same total env steps in chunks of the same env-step count, so their
learning curves line up at matched env steps. Throughput is the median time of the training
chunks (after one discarded warm-up chunk from the same initial state, which compiles).
The share of time in the update (backprop through time) vs the rollout is *estimated* from a
second config with ``update_epochs=1`` (train.py has no rollout-only entry point): with
t(E) = R + E*u, u = (t(E) - t(1)) / (E - 1).

    .venv/bin/python benchmarks/ppo_throughput.py            # full (minutes on 2 CPU cores)
    .venv/bin/python benchmarks/ppo_throughput.py --quick    # smoke check
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

# XLA reads its flags once, when JAX starts its backend, and importing gymnax starts it:
# set them before anything else is imported.
from powerkit.xla import configure_xla

configure_xla()

import jax
import numpy as np

from powerkit.agents.ppo.batch_env import GymnaxBatchEnv
from powerkit.agents.ppo.networks import build_network
from powerkit.agents.ppo.params import PPOParams, RecurrentPPOParams
from powerkit.agents.ppo.train import make_chunk, make_ppo, summarise_chunk
from powerkit.envs.gymnax_env import make_env
from powerkit.envs.params import GymnaxEnvParams

from common import emit_summary, print_table

# PureJaxRL's own ppo_rnn script on this CPU, last measured 2026-12-17 (5,016 and 4,652 env-steps/s back to
# back with this benchmark); this VM's speed drifts, so the goal's ratio is against a run in the same sitting.
PUREJAXRL_REFERENCE_SPS = 4834.0

# purejaxrl/ppo_rnn.py's __main__ config; its ActorCriticRNN uses relu (ours defaults to tanh).
# The remaining PPOParams defaults (gamma, GAE lambda, clip, coefs, grad norm, anneal) equal its config.
PUREJAXRL_PPO_RNN = dict(num_envs=4, num_steps=128, update_epochs=4, num_minibatches=4, hidden_size=128, lr=2.5e-4,
                         activation="relu", network="gru")


def finite_or_none(x):
    """Strict JSON: NaN (a chunk with no finished episode) becomes null."""
    if isinstance(x, dict):
        return {k: finite_or_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite_or_none(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def with_fields(cfg: PPOParams, **fields) -> PPOParams:
    return type(cfg).model_validate({**cfg.model_dump(), **fields})


def build_chunk(cfg: PPOParams, real_env, updates_per_chunk: int):
    """Jitted ``init(key)`` and ``chunk(state)`` on the real env (whose ``env_params`` is None)."""
    env = GymnaxBatchEnv(real_env, cfg.num_envs)
    init, update = make_ppo(cfg, env, build_network(cfg, real_env))  # cfg.network: gru in both settings
    init, chunk = jax.jit(init), jax.jit(make_chunk(update, updates_per_chunk))
    return (lambda key: init(key, env.params)), (lambda state: chunk(state, env.params))


def train_timed(cfg: PPOParams, real_env, updates_per_chunk: int, num_chunks: int, seed: int):
    """Warm-up chunk (discarded), then the training run itself chunk by chunk, each timed."""
    init, chunk = build_chunk(cfg, real_env, updates_per_chunk)
    state0 = jax.block_until_ready(init(jax.random.PRNGKey(seed)))
    t0 = time.perf_counter()
    jax.block_until_ready(chunk(state0))  # compile + one run; its result is thrown away
    warmup_s = time.perf_counter() - t0
    chunk_steps = updates_per_chunk * cfg.num_envs * cfg.num_steps
    state, times, curve = state0, [], []
    for i in range(num_chunks):
        t0 = time.perf_counter()
        state, metrics = jax.block_until_ready(chunk(state))
        times.append(time.perf_counter() - t0)
        s = summarise_chunk(jax.device_get(metrics))  # sums episode_return_sum / episodes over the chunk
        curve.append({"env_steps": (i + 1) * chunk_steps, "episode_return_mean": s["episode_return_mean"],
                      "episodes": s["episodes"], "loss_total": s["loss/total"]})
    return {"warmup_s": warmup_s, "chunk_times_s": times, "chunk_s": statistics.median(times),
            "sps": chunk_steps / statistics.median(times), "curve": curve}


def mean_run(runs: list[dict], chunk_steps: int) -> dict:
    """One seed's run as it is; several: chunk times pooled (median), curves averaged per chunk
    with each seed's return kept."""
    if len(runs) == 1:
        return runs[0]
    times = [t for r in runs for t in r["chunk_times_s"]]
    curve = []
    for points in zip(*(r["curve"] for r in runs)):
        returns = [p["episode_return_mean"] for p in points]
        curve.append({"env_steps": points[0]["env_steps"], "episode_return_mean": float(np.mean(returns)),
                      "episode_return_per_seed": returns, "episodes": float(np.mean([p["episodes"] for p in points])),
                      "loss_total": float(np.mean([p["loss_total"] for p in points]))})
    return {"warmup_s": runs[0]["warmup_s"], "chunk_times_s": times, "chunk_s": statistics.median(times),
            "sps": chunk_steps / statistics.median(times), "curve": curve, "seeds": len(runs)}


def time_chunks(cfg: PPOParams, real_env, updates_per_chunk: int, repeats: int, seed: int) -> float:
    """Median seconds of one chunk (after a warm-up call), always from the same state."""
    init, chunk = build_chunk(cfg, real_env, updates_per_chunk)
    state0 = jax.block_until_ready(init(jax.random.PRNGKey(seed)))
    jax.block_until_ready(chunk(state0))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(chunk(state0))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny run for a smoke check")
    ap.add_argument("--json", metavar="PATH", help="also write the summary JSON here")
    ap.add_argument("--steps", type=int, default=None, help="env steps per setting (default 500000; quick 20000)")
    ap.add_argument("--chunks", type=int, default=None, help="about this many chunks (default 10; quick 4)")
    ap.add_argument("--repeats", type=int, default=None, help="timed repeats of the update_epochs=1 config (default 3; quick 2)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", type=int, default=1,
                    help="train each setting from this many seeds (seed, seed+1, ...): the curve is their mean and "
                         "env-steps/s the median over every seed's chunks (default 1)")
    ap.add_argument("--settings", default="ab", help="which settings to run: a, b or ab (default ab)")
    args = ap.parse_args()

    steps = args.steps or (20_000 if args.quick else 500_000)
    chunks_wanted = args.chunks or (4 if args.quick else 10)
    repeats = args.repeats or (2 if args.quick else 3)

    real_env = make_env(GymnaxEnvParams())
    settings = {
        "a": ("PureJaxRL ppo_rnn", PPOParams(**PUREJAXRL_PPO_RNN)),
        "b": ("RecurrentPPOParams()", RecurrentPPOParams()),
    }
    unknown = set(args.settings) - set(settings)
    if unknown or not args.settings:
        ap.error(f"--settings takes letters from {sorted(settings)}, got {args.settings!r}")
    # Chunks of the same env-step count for both settings: a multiple of both update sizes.
    spu = {k: c.num_envs * c.num_steps for k, (_, c) in settings.items()}
    unit = math.lcm(*spu.values())
    units_per_chunk = max(1, round(steps / (chunks_wanted * unit)))
    chunk_steps = units_per_chunk * unit
    num_chunks = max(1, round(steps / chunk_steps))
    total = num_chunks * chunk_steps
    # total_timesteps sets the lr annealing horizon: make it the run's actual length.
    settings = {k: (n, with_fields(c, total_timesteps=total)) for k, (n, c) in settings.items() if k in args.settings}

    print(f"jax {jax.__version__} on {jax.devices()[0].platform}; env {real_env.env_id}; "
          f"{total} env steps per setting (asked {steps}) in {num_chunks} chunks of {chunk_steps}")
    for k, (name, c) in settings.items():
        print(f"  ({k}) {name}: num_envs={c.num_envs} num_steps={c.num_steps} update_epochs={c.update_epochs} "
              f"num_minibatches={c.num_minibatches} hidden_size={c.hidden_size} lr={c.lr} "
              f"anneal_lr={c.anneal_lr} activation={c.activation} network={c.network}; {chunk_steps // spu[k]} updates per chunk")

    out = {}
    for k, (name, cfg) in settings.items():
        upc = chunk_steps // spu[k]
        print(f"({k}) training ...", flush=True)
        runs = [train_timed(cfg, real_env, upc, num_chunks, args.seed + i) for i in range(args.seeds)]
        run = mean_run(runs, chunk_steps)
        print(f"({k}) timing update_epochs=1 ...", flush=True)
        t_e = run["chunk_s"]
        t_1 = time_chunks(with_fields(cfg, update_epochs=1), real_env, upc, repeats, args.seed)
        e = cfg.update_epochs
        per_epoch = (t_e - t_1) / (e - 1) if e > 1 else float("nan")
        update_share = e * per_epoch / t_e  # unclamped: outside [0, 1] means the linear model failed
        out[k] = {
            "name": name, "config": cfg.model_dump(), "updates_per_chunk": upc,
            "env_steps_per_s": run["sps"], "chunk_s": t_e, "chunk_times_s": run["chunk_times_s"],
            "warmup_chunk_s": run["warmup_s"],
            "chunk_s_update_epochs_1": t_1, "env_steps_per_s_update_epochs_1": chunk_steps / t_1,
            "update_share_est": update_share, "rollout_share_est": 1 - update_share,
            "curve": run["curve"],
        }
        print(f"({k}) {run['sps']:.0f} env-steps/s", flush=True)

    seeds_note = f", {args.seeds} seeds" if args.seeds > 1 else ""
    print_table(
        f"Recurrent PPO on real {real_env.env_id}: throughput (median of {num_chunks} chunks of {chunk_steps} env steps{seeds_note})",
        ["setting", "env-steps/s", "s/chunk", "warm-up chunk s", "env-steps/s (1 epoch)",
         "update share (est.)", "rollout+GAE share (est.)"],
        [[f"({k}) {r['name']}", f"{r['env_steps_per_s']:.0f}", f"{r['chunk_s']:.2f}", f"{r['warmup_chunk_s']:.2f}",
          f"{r['env_steps_per_s_update_epochs_1']:.0f}", f"{r['update_share_est']:.0%}",
          f"{r['rollout_share_est']:.0%}"] for k, r in out.items()],
    )
    print("update/rollout shares are estimated from t(E)=R+E*u with the same config at update_epochs=1 "
          "(R: rollout, GAE, overheads; u: one epoch of minibatch BPTT updates), not measured directly.")
    for k, r in out.items():
        if not 0.0 <= r["update_share_est"] <= 1.0:
            print(f"  ({k}): the estimate is outside [0, 1] (t(E) > E*t(1) or t(E) < t(1)): timing noise or a "
                  "non-linear cost swamps the rollout's share; use longer chunks / a quiet machine")
    columns = ["env steps"]
    for k in out:
        columns += [f"({k}) return" + (f" (mean of {args.seeds} seeds)" if args.seeds > 1 else ""), f"({k}) episodes"]
    rows = []
    for points in zip(*(r["curve"] for r in out.values())):
        row = [str(points[0]["env_steps"])]
        for p in points:
            row += [f"{p['episode_return_mean']:.1f}", f"{p['episodes']:.0f}"]
        rows.append(row)
    print_table("Episode return per chunk (return sum / episodes)", columns, rows)
    summary = {
        "benchmark": "ppo_throughput", "quick": args.quick, "platform": jax.devices()[0].platform,
        "env": real_env.env_id, "total_env_steps": total, "chunk_env_steps": chunk_steps, "chunks": num_chunks,
        "seeds": args.seeds, "purejaxrl_reference_sps": PUREJAXRL_REFERENCE_SPS, "settings": out,
    }
    for k, r in out.items():
        summary[f"{k}_env_steps_per_s"] = r["env_steps_per_s"]
        summary[f"{k}_over_reference"] = r["env_steps_per_s"] / PUREJAXRL_REFERENCE_SPS
    if {"a", "b"} <= out.keys():
        summary["b_over_a"] = out["b"]["env_steps_per_s"] / out["a"]["env_steps_per_s"]
    print(", ".join(f"({k}) / PureJaxRL's script as last measured ({PUREJAXRL_REFERENCE_SPS:.0f}/s): "
                    f"{summary[f'{k}_over_reference']:.2f}x" for k in out)
          + (f"; (b)/(a): {summary['b_over_a']:.2f}x" if "b_over_a" in summary else "")
          + " (the goal's ratio is against the anchor run in the same sitting)")
    emit_summary(finite_or_none(summary), args.json)


if __name__ == "__main__":
    main()
