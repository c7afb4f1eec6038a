"""Uniform samplers: `dr` (a random member per episode, Algorithm 1 line 13), `dr_step`
(a random member every step) and `dr_prob` (resample with probability p every step)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from powerkit.samplers.params import DRParams, DRProbParams, DRStepParams
from powerkit.samplers.base import (
    Sampler, ignore_scores, keep_level, uniform_init, uniform_sample, uniform_weights,
)


def make_dr(params: DRParams) -> Sampler:
    del params
    return Sampler(
        init=uniform_init, sample=uniform_sample, step_level=keep_level,
        update=ignore_scores, weights=uniform_weights,
    )


def _uniform_step(state, key, level):
    return jax.random.randint(key, (), 0, state.probs.shape[0])


def _stratified_levels(state, key, levels):
    """Each step a random permutation of envs over members: every member gets ⌊N/M⌋ or ⌈N/M⌉.

    The ``N mod M`` members that get one env more start at a random offset, so each env's
    member stays uniform when ``N`` is not a multiple of ``M`` (and with ``N < M`` every
    member is still used)."""
    m, n = state.probs.shape[0], levels.shape[0]
    k_offset, k_perm = jax.random.split(key)
    offset = jax.random.randint(k_offset, (), 0, m)
    return jax.random.permutation(k_perm, (jnp.arange(n) + offset) % m)


def make_dr_step(params: DRStepParams) -> Sampler:
    """DR-Step (Algorithm 1, lines 18–19): a new uniformly random member before every step."""
    return Sampler(
        init=uniform_init, sample=uniform_sample, step_level=_uniform_step,
        update=ignore_scores, weights=uniform_weights,
        step_levels=_stratified_levels if params.stratified else None,
    )


def make_dr_prob(params: DRProbParams) -> Sampler:
    """DR-Prob: DR-Step's resampling with probability ``p`` at each step, else keep the member."""
    p = params.p

    def step_level(state, key, level):
        k_coin, k_level = jax.random.split(key)
        return jnp.where(jax.random.uniform(k_coin) < p, _uniform_step(state, k_level, level), level)

    return Sampler(
        init=uniform_init, sample=uniform_sample, step_level=step_level,
        update=ignore_scores, weights=uniform_weights,
    )
