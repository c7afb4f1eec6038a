"""How far Brax's cheaper backends drift from MuJoCo's own solver (``mjx``) on the same
episode: every backend resets with the same key (the same initial state) and takes the
same random actions; the observation error against ``mjx`` is measured at steps 1, 10, 50
and 200 (mean absolute error over envs and dimensions, over the mean absolute ``mjx``
observation), with the per-step reward error and how many envs terminated on each.
Nothing auto-resets: the first ``steps`` steps of one episode per env.

Short horizons compare the integrators; long ones are dominated by chaos (two runs of a
hopper that differ by 1e-6 part ways), so read step 1 and 10 as the fidelity figure.

    .venv/bin/python benchmarks/brax_fidelity.py [--envs hopper halfcheetah] [--batch 16]
        [--steps 200] [--json PATH]
"""

from __future__ import annotations

import argparse

from powerkit.xla import configure_xla

configure_xla()

import jax
import numpy as np

from common import emit_summary, print_table
from powerkit.envs.brax_env import make_brax_env
from powerkit.envs.params import BraxEnvParams

REFERENCE = "mjx"
BACKENDS = ("generalized", "positional", "spring")
AT_STEPS = (1, 10, 50, 200)


def episode(env_id: str, backend: str, batch: int, steps: int, key):
    """Observations, rewards and ``done`` of ``steps`` steps from reset, ``[T, N, ...]``."""
    env = make_brax_env(BraxEnvParams(env_id=env_id, backend=backend)).env  # brax's own env
    size = env.action_size

    @jax.jit
    def run(key):
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, batch))
        actions = jax.random.uniform(k_act, (steps, batch, size), minval=-1.0, maxval=1.0)

        def body(state, action):
            state = jax.vmap(env.step)(state, action)
            return state, (state.obs, state.reward, state.done)

        return jax.lax.scan(body, state, actions)[1]

    return jax.tree.map(np.asarray, run(key))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", nargs="+", default=["hopper", "halfcheetah"])
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    at = [t for t in AT_STEPS if t <= args.steps]
    key, summary = jax.random.PRNGKey(0), {}
    for env_id in args.envs:
        ref_obs, ref_reward, ref_done = episode(env_id, REFERENCE, args.batch, args.steps, key)
        scale = np.abs(ref_obs).mean()
        rows, summary[env_id] = [], {}
        for backend in BACKENDS:
            obs, reward, done = episode(env_id, backend, args.batch, args.steps, key)
            # Only steps before either episode ended compare like with like.
            alive = (np.cumsum(ref_done, 0) == 0) & (np.cumsum(done, 0) == 0)
            errors = {}
            for t in at:
                live = alive[t - 1]
                errors[t] = float(np.abs(obs[t - 1] - ref_obs[t - 1])[live].mean() / scale) if live.any() else None
            reward_error = float(np.abs(reward - ref_reward)[alive].mean())
            terminated = int(done.any(0).sum()), int(ref_done.any(0).sum())
            summary[env_id][backend] = {"relative_obs_error_at_step": errors, "reward_abs_error": reward_error,
                                        "envs_terminated": terminated[0], "envs_terminated_mjx": terminated[1]}
            rows.append([backend] + [("–" if errors[t] is None else f"{errors[t]:.2e}") for t in at]
                        + [f"{reward_error:.3f}", f"{terminated[0]} / {terminated[1]}"])
        print_table(f"{env_id}: observation error vs {REFERENCE} (same reset, same random actions, {args.batch} envs)",
                    ["backend"] + [f"step {t}" for t in at] + ["|reward err| / step", f"terminated (vs {REFERENCE})"],
                    rows)
    emit_summary({"reference": REFERENCE, "batch": args.batch, "steps": args.steps, "envs": summary}, args.json)


if __name__ == "__main__":
    main()
