"""Known parts of real envs' rewards: terms that are a function of the action alone.

Brax's locomotion rewards are ``forward velocity (+ a healthy bonus) − w·|a|²``; the control
cost ``w·|a|²`` is known exactly from the action the agent chose, so a world model need
not learn it. With ``world_model.known_reward`` the members learn the reward less the
term, and the world-model env adds the term back on the agent's own action: an agent can
then buy nothing in the model by pushing its actions where the learned head is wrong (a
member that underprices saturated actions is what the conv_latent cheetah exploited).

Each term is a ``reward_term`` component named by the env id (registered in
``builtins.py``; a plugin adds one for another env the same way), built with no params.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from powerkit.envs.base import RewardTermFn

if TYPE_CHECKING:
    from powerkit.data.transitions import Transitions

# Brax 0.14's defaults (``ctrl_cost_weight`` of each env; every one reports the term as its
# ``reward_ctrl`` metric, which tests/test_brax.py checks these against on real rollouts).
BRAX_CONTROL_COST_WEIGHTS = {"halfcheetah": 0.1, "hopper": 1e-3, "walker2d": 1e-3, "ant": 0.5}


def control_cost(action: jax.Array, weight: float) -> jax.Array:
    """``−weight · Σ a²`` over the action's last axis (the reward's part, so negative)."""
    return -weight * jnp.sum(jnp.square(action), axis=-1)


def brax_control_cost(env_id: str) -> Callable[..., RewardTermFn]:
    """The ``reward_term`` factory of Brax's ``env_id``: its control cost at its default weight."""

    def build(params=None) -> RewardTermFn:
        return functools.partial(control_cost, weight=BRAX_CONTROL_COST_WEIGHTS[env_id])

    return build


halfcheetah_term = brax_control_cost("halfcheetah")
hopper_term = brax_control_cost("hopper")
walker2d_term = brax_control_cost("walker2d")
ant_term = brax_control_cost("ant")


def reward_term_for(env_id: str, registry=None) -> RewardTermFn | None:
    """The registered reward term of ``env_id``, or None if nobody registered one."""
    from powerkit.registry import env_rule

    return env_rule("reward_term", env_id, registry)


def without_reward_term(data: Transitions | None, term: RewardTermFn) -> Transitions | None:
    """``data`` (``Transitions``) with each row's reward less ``term`` of its action: what
    members learn under ``world_model.known_reward``. Frames are shared, not copied."""
    if data is None:
        return None
    known = np.asarray(jax.jit(term)(jnp.asarray(data.action, jnp.float32)), np.float32)
    return dataclasses.replace(data, reward=(data.reward - known).astype(np.float32))
