"""Several independent agents from one single-agent program: vmapped, or one after another."""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp


def stack(trees: list) -> Any:
    """Pytrees with equal structure → one pytree with a leading axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def seed_keys(key: jax.Array, seeds: int, first_seed: int = 0) -> jax.Array:
    """The PRNG keys of agent seeds ``first_seed … first_seed + seeds - 1``: one key for one
    seed, else ``[seeds]`` keys. Seed i's key is the same whatever ``seeds`` is (split is
    prefix-stable), so a run at ``first_seed=3, seeds=3`` trains seeds 3-5 of ``seeds=6``.
    A single seed at ``first_seed=0`` is the stage key itself, as it always was."""
    if seeds == 1 and first_seed == 0:
        return key
    keys = jax.random.split(key, first_seed + seeds)[first_seed:]
    return keys[0] if seeds == 1 else keys


def seed_programs(init: Callable, chunk: Callable, seeds: int, vmap_seeds: bool,
                  shared_args: int = 0) -> tuple[Callable, Callable]:
    """Jitted ``init(keys, *shared) -> state`` and ``chunk(state, *shared) -> (state, out)``
    for ``seeds`` agents from single-agent ``init(key, *shared)`` and ``chunk(state, *shared)``.

    The ``shared_args`` trailing arguments (e.g. world-model weights) are the same for every
    seed, never copied per seed. With several seeds the state and outputs gain a leading seed
    axis either way: ``vmap_seeds`` runs them in one vmapped program, else one after another
    through the single-seed program (faster for GRU agents on XLA:CPU, benchmarks/seeds.py).
    ``keys`` is one key for one seed, else ``[seeds]`` keys.
    """
    if seeds == 1:
        return jax.jit(init), jax.jit(chunk)
    if vmap_seeds:
        axes = (0,) + (None,) * shared_args
        return jax.jit(jax.vmap(init, axes)), jax.jit(jax.vmap(chunk, axes))
    one_init, one_chunk = jax.jit(init), jax.jit(chunk)

    def init_all(keys, *shared):
        return stack([one_init(k, *shared) for k in keys])

    def chunk_all(state, *shared):
        outs = [one_chunk(jax.tree.map(lambda x: x[s], state), *shared) for s in range(seeds)]
        return stack([o[0] for o in outs]), stack([o[1] for o in outs])

    return init_all, chunk_all
