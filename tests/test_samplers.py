"""Every registered sampler satisfies the pure-JAX contract; DR is uniform per episode."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from powerkit.registry import load_registry
from powerkit.samplers.base import LevelScores, Sampler

REGISTRY = load_registry()
SAMPLERS = REGISTRY.names("sampler")


def build(name) -> Sampler:
    comp = REGISTRY.get("sampler", name)
    return comp.load()(comp.params())


@pytest.mark.parametrize("name", SAMPLERS)
def test_sampler_contract_is_pure_jittable_and_vmappable(name):
    sampler = build(name)
    num_levels = 5

    def episode(key):
        k_init, k_sample, k_step = jax.random.split(key, 3)
        state = sampler.init(k_init, num_levels)
        level, state = sampler.sample(state, k_sample)
        level = sampler.step_level(state, k_step, level)
        state = sampler.update(state, LevelScores(jnp.linspace(0, 1, num_levels), jnp.ones(num_levels, jnp.int32)))
        return level, state, sampler.weights(state)

    level, state, weights = jax.jit(episode)(jax.random.PRNGKey(0))
    assert 0 <= int(level) < num_levels
    assert weights.shape == (num_levels,)
    np.testing.assert_allclose(weights.sum(), 1.0, rtol=1e-5)
    assert all(isinstance(leaf, jax.Array) for leaf in jax.tree.leaves(state))
    # Pure: the same key gives the same result.
    again = jax.jit(episode)(jax.random.PRNGKey(0))
    assert int(again[0]) == int(level)
    # Works under vmap over seeds.
    levels, _, _ = jax.vmap(episode)(jax.random.split(jax.random.PRNGKey(1), 8))
    assert levels.shape == (8,)


def test_dr_is_uniform_over_members():
    sampler = build("dr")
    state = sampler.init(jax.random.PRNGKey(0), 4)
    levels = jax.vmap(lambda k: sampler.sample(state, k)[0])(jax.random.split(jax.random.PRNGKey(1), 8000))
    counts = np.bincount(np.asarray(levels), minlength=4)
    np.testing.assert_allclose(counts / counts.sum(), 0.25, atol=0.02)
    # DR chooses per episode: stepping never changes the level.
    assert int(sampler.step_level(state, jax.random.PRNGKey(2), jnp.asarray(3))) == 3
