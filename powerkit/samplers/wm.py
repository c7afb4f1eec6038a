"""`sampler: wm` — the single-world-model baseline: one member for the whole run."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from powerkit.samplers.params import WMSamplerParams
from powerkit.samplers.base import Sampler, ignore_scores, keep_level


class WMState(NamedTuple):
    member: jax.Array
    weights: jax.Array  # [num_levels] one-hot of member: what `weights` logs


def make_wm(params: WMSamplerParams) -> Sampler:
    fixed = params.member

    def init(key, num_levels):
        if fixed is not None and fixed >= num_levels:
            from powerkit.errors import PowerkitError

            raise PowerkitError(f"sampler.params.member: {fixed} is not a member of a {num_levels}-member ensemble")
        member = jnp.asarray(fixed, jnp.int32) if fixed is not None else jax.random.randint(key, (), 0, num_levels)
        return WMState(member, jax.nn.one_hot(member, num_levels))

    def sample(state, key):
        return state.member, state

    def weights(state):
        return state.weights

    return Sampler(init=init, sample=sample, step_level=keep_level, update=ignore_scores, weights=weights)
