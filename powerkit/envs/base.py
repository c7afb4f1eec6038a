"""The real-env contract: what curation, evaluation and the learning-curve monitor step.

An ``Env`` is a single env with pure ``reset``/``step`` (vmapped by callers), so gymnax
today and Brax tomorrow both jit with the agent. Its termination rule on observations —
what a world-model env applies to *predicted* observations — is a registered
``termination`` component named by the env id (``envs/termination.py``), looked up by the
env's factory, so a plugin can add the rule of an env without touching the adapter.
"""

from __future__ import annotations

from typing import Any, Callable, Protocol

import jax

from powerkit.envs.spaces import ActionSpec, ObsScale

TerminationFn = Callable[[jax.Array], jax.Array]  # obs [..., *obs_shape] -> terminated [...]
# action [..., A] -> the part of the reward that is a known function of the action [...]
RewardTermFn = Callable[[jax.Array], jax.Array]

# The step-info key of the body's forward velocity (m/s), for envs that measure one (Brax's
# locomotion envs: their ``x_velocity`` metric): evaluation reports each episode's mean.
FORWARD_VELOCITY = "forward_velocity"


class Env(Protocol):
    env_id: str
    obs_shape: tuple[int, ...]
    action_spec: ActionSpec
    obs_scale: ObsScale | None  # from finite observation bounds, for PPOParams.normalize_obs
    max_steps: int  # the time limit: a truncation, never a termination
    # The env's own rule on observations; None when no rule is known (a world model then
    # cannot tell when its episodes end).
    termination_fn: TerminationFn | None

    def reset(self, key: jax.Array) -> tuple[jax.Array, Any]:
        """``(obs, state)`` of one env."""

    def step(self, key: jax.Array, state: Any, action: jax.Array) -> tuple:
        """gymnax's six values: ``obs, state, reward, terminated, truncated, info`` with
        auto-reset; ``info["final_observation"]`` is the observation the step reached, and
        ``info[FORWARD_VELOCITY]``, where the env has one, the body's forward velocity."""

    # Optional: ``batch_step(keys [N], state, action)``, the same as ``vmap(step)``, for an
    # env that can do a batch cheaper than its vmapped step (see ``batch_step`` below).
    # Optional: ``forward_velocity_index: int | None``, the observation dimension that holds
    # the body's forward velocity, so that a world-model env reports it from its predicted
    # observations as the real env reports its own (``FORWARD_VELOCITY``).
    # Optional: ``reward_term: RewardTermFn | None``, the part of the reward known from the
    # action alone (Brax's control cost; a ``reward_term`` component named by the env id,
    # ``envs/reward_terms.py``), for ``world_model.known_reward``.

    def observation_space(self) -> Any: ...

    def action_space(self) -> Any: ...

    def describe(self) -> dict[str, Any]:
        """What identifies the physics (id, backend, library version), for results.json."""


def batch_step(env: Env) -> Callable[[jax.Array, Any, jax.Array], tuple]:
    """``step`` over a batch (keys, states and actions ``[N, ...]``): the env's own
    ``batch_step`` where it has one (Brax resets only in the steps where an episode ended),
    else ``vmap(env.step)``. Both return the same values."""
    return getattr(env, "batch_step", None) or jax.vmap(env.step)
