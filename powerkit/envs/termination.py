"""Known termination functions of real envs, applied to *predicted* observations.

The world model never learns termination where the env's rule is known: a rule evaluated
on the predicted next observation is exact where the prediction is, and a time limit is a
step counter, never a prediction.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

TerminationFn = Callable[[jax.Array], jax.Array]


def cartpole_terminated(obs: jax.Array) -> jax.Array:
    """gymnax CartPole-v1: the cart leaves ±2.4 or the pole tilts past ±12°."""
    x, theta = obs[..., 0], obs[..., 2]
    theta_limit = 12 * 2 * jnp.pi / 360
    return (jnp.abs(x) > 2.4) | (jnp.abs(theta) > theta_limit)


TERMINATION_FNS: dict[str, TerminationFn] = {
    "CartPole-v1": cartpole_terminated,
}


def termination_fn_for(env_id: str) -> TerminationFn | None:
    """The known termination function of ``env_id``, or None if it has none registered."""
    return TERMINATION_FNS.get(env_id)
