"""Known termination functions of real envs, applied to *predicted* observations.

The world model never learns termination where the env's rule is known: a rule evaluated
on the predicted next observation is exact where the prediction is, and a time limit is a
step counter, never a prediction.

Each rule is a ``termination`` component named by the env id it belongs to (registered in
``builtins.py``; a plugin adds one for another env the same way), built with no params.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from powerkit.envs.base import TerminationFn


def cartpole_terminated(obs: jax.Array) -> jax.Array:
    """gymnax CartPole-v1: the cart leaves ±2.4 or the pole tilts past ±12°."""
    x, theta = obs[..., 0], obs[..., 2]
    theta_limit = 12 * 2 * jnp.pi / 360
    return (jnp.abs(x) > 2.4) | (jnp.abs(theta) > theta_limit)


def acrobot_terminated(obs: jax.Array) -> jax.Array:
    """gymnax Acrobot-v1: the tip rises above the bar, -cos θ1 - cos(θ1 + θ2) > 1.

    The observation is (cos θ1, sin θ1, cos θ2, sin θ2, θ1', θ2'), so cos(θ1 + θ2) comes
    from the angle-sum identity rather than from angles the model does not predict.
    """
    c1, s1, c2, s2 = obs[..., 0], obs[..., 1], obs[..., 2], obs[..., 3]
    return -c1 - (c1 * c2 - s1 * s2) > 1.0


def mountain_car_terminated(obs: jax.Array) -> jax.Array:
    """gymnax MountainCar-v0: the car reaches the flag (position ≥ 0.5) moving right (velocity ≥ 0)."""
    return (obs[..., 0] >= 0.5) & (obs[..., 1] >= 0.0)


def never_terminates(obs: jax.Array) -> jax.Array:
    """gymnax Pendulum-v1, Brax halfcheetah: episodes end only at the time limit."""
    return jnp.zeros(obs.shape[:-1], bool)


# Brax's healthy-state rules (brax 0.14, the envs' defaults), on observations that exclude
# the x (and for ant the y) position: obs[0] is the torso's height.

def hopper_terminated(obs: jax.Array) -> jax.Array:
    """Brax hopper: unhealthy when the torso is at or below 0.7, its angle leaves (-0.2, 0.2)
    or a joint position leaves (-100, 100). The env also bounds the velocities at ±100,
    which the observation cannot show (it clips them to ±10): that part of the rule is not
    applied; on real rollouts it has not fired (tests/test_brax.py)."""
    z, angle, joints = obs[..., 0], obs[..., 1], obs[..., 1:5]
    healthy = (z > 0.7) & (angle > -0.2) & (angle < 0.2) & jnp.all(jnp.abs(joints) < 100.0, axis=-1)
    return ~healthy


def walker2d_terminated(obs: jax.Array) -> jax.Array:
    """Brax walker2d: unhealthy when the torso leaves (0.8, 2.0) or its angle leaves (-1, 1)."""
    z, angle = obs[..., 0], obs[..., 1]
    return ~((z > 0.8) & (z < 2.0) & (angle > -1.0) & (angle < 1.0))


def ant_terminated(obs: jax.Array) -> jax.Array:
    """Brax ant: unhealthy when the torso's height leaves [0.2, 1.0]."""
    z = obs[..., 0]
    return (z < 0.2) | (z > 1.0)


def cartpole_rule(params=None) -> TerminationFn:
    return cartpole_terminated


def acrobot_rule(params=None) -> TerminationFn:
    return acrobot_terminated


def mountain_car_rule(params=None) -> TerminationFn:
    return mountain_car_terminated


def never_rule(params=None) -> TerminationFn:
    return never_terminates


def termination_for(env_id: str, registry=None) -> TerminationFn | None:
    """The registered termination rule of ``env_id``, or None if nobody registered one."""
    from powerkit.registry import env_rule

    return env_rule("termination", env_id, registry)


def hopper_rule(params=None) -> TerminationFn:
    return hopper_terminated


def walker2d_rule(params=None) -> TerminationFn:
    return walker2d_terminated


def ant_rule(params=None) -> TerminationFn:
    return ant_terminated
