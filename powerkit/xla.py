"""XLA settings the training programs need, applied where a program is about to run.

XLA:CPU's concurrency-optimised scheduler deadlocks on our vmapped-seed PPO programs
(jax 0.10.2: a GRU of width 128 under vmap over seeds never returns, every thread asleep;
reproduced on CartPole and Pendulum, real env and world models). Turning it off costs
nothing measurable for one seed (19.1 s vs 20.0 s for 65k Pendulum steps). XLA reads
``XLA_FLAGS`` once, when JAX starts its backend, so the pipeline, the benchmarks and the
test suite call ``configure_xla()`` before their first computation; importing powerkit
changes nothing in the process's environment.
"""

from __future__ import annotations

import os
import warnings

FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"


def configure_xla() -> None:
    """Turn the scheduler off unless the user's own ``XLA_FLAGS`` sets it. If JAX's backend
    already started without it (a Python-API user ran JAX code first), say how to fix it."""
    flags = os.environ.get("XLA_FLAGS", "")
    if FLAG in flags:
        return
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        warnings.warn(
            f"powerkit: JAX started its backend before powerkit could set {FLAG}=false; vmapped-seed "
            "training (evaluate.seeds > 1 with seed_parallelism: vmap) can hang on XLA:CPU. Call "
            "powerkit.xla.configure_xla() before your first JAX computation, or export "
            f"XLA_FLAGS='{FLAG}=false'.", RuntimeWarning, stacklevel=2)
        return
    os.environ["XLA_FLAGS"] = f"{flags} {FLAG}=false".strip()


def use_compilation_cache(folder) -> None:
    """Keep compiled programs in ``folder`` (JAX's persistent compilation cache), unless the
    user chose a cache already. The cells of a study compile the same programs (an
    evaluation, a Brax physics scan, curation's collection) with the same shapes: on 2 cores
    a Brax program takes a minute to compile and seconds to load."""
    import jax

    if jax.config.jax_compilation_cache_dir:
        return
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # Small programs compile faster than they load; keep only the costly ones.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
