"""powerkit: offline model-based RL by POWER (Policy Optimization with World-model Ensemble Rollouts)."""

import os as _os

__version__ = "0.1.0"

# XLA:CPU's concurrency-optimised scheduler deadlocks on our vmapped-seed PPO programs
# (jax 0.10.2: a GRU of width 128 under vmap over seeds never returns, every thread asleep;
# reproduced on CartPole and Pendulum, real env and world models). Turning it off costs
# nothing measurable for one seed (19.1 s vs 20.0 s for 65k Pendulum steps). Set before
# JAX starts its backend; a user's own XLA_FLAGS setting of it wins.
_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
if _FLAG not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = f"{_os.environ.get('XLA_FLAGS', '')} {_FLAG}=false".strip()
