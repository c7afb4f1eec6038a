"""The real-env adapter over Brax: continuous-control physics behind the same ``Env``
contract as gymnax, so curation, evaluation and the online baseline step it jitted end to
end (a Brax step is a pure JAX function, vmapped by the callers like a gymnax one).

The adapter owns what Brax's training wrappers would add: the step counter, the time
limit (a truncation, kept apart from the env's own ``done``, which is a termination) and
the auto-reset, returning the observation the step reached as ``final_observation``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from importlib.metadata import version
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from powerkit.envs.base import FORWARD_VELOCITY, RewardTermFn, TerminationFn
from powerkit.envs.params import BraxEnvParams
from powerkit.envs.pixels import SIDE_VIEW_VERSION
from powerkit.envs.reward_terms import reward_term_for
from powerkit.envs.spaces import ActionSpec, ObsScale
from powerkit.envs.termination import termination_for
from powerkit.errors import PowerkitError


class BraxEnvState(NamedTuple):
    physics: Any  # brax.envs.base.State
    t: jax.Array  # steps taken in this episode


@dataclass(frozen=True)
class BraxEnv:
    """A Brax env plus what the rest of the pipeline needs to know about it (an ``Env``)."""

    env_id: str
    backend: str
    env: Any  # brax.envs.Env, unwrapped
    obs_shape: tuple[int, ...]
    action_spec: ActionSpec
    obs_scale: ObsScale
    max_steps: int
    termination_fn: TerminationFn | None
    # The observation dimension of the root's x velocity (``qd[0]``), where the env is known.
    forward_velocity_index: int | None = None
    # The reward's part known from the action (the control cost), where one is registered.
    reward_term: RewardTermFn | None = None

    def reset(self, key: jax.Array) -> tuple[jax.Array, BraxEnvState]:
        # Brax's reset leaves some fields weakly typed (``done``, metrics) that a step makes
        # strong: a jitted loop fed a fresh reset, then its own output, would compile twice.
        physics = jax.tree.map(lambda x: jax.lax.convert_element_type(x, jnp.result_type(x)), self.env.reset(key))
        return physics.obs, BraxEnvState(physics, jnp.zeros((), jnp.int32))

    def step(self, key: jax.Array, state: BraxEnvState, action: jax.Array):
        physics, t, terminated, truncated = self._advance(state, action)
        obs, next_state = _reset_where(terminated | truncated, self.reset(key), (physics.obs, BraxEnvState(physics, t)))
        return obs, next_state, physics.reward, terminated, truncated, self._info(physics)

    def batch_step(self, keys: jax.Array, state: BraxEnvState, action: jax.Array):
        """``vmap(step)`` with the reset computed only in steps where some env's episode
        ended: a reset is a physics init (forward kinematics, contacts), up to a fifth of
        a HalfCheetah step, and vmapped ``step`` computes it at every step for every env.
        Under an outer ``vmap`` (seeds vmapped) the cond becomes a select: no gain, no loss."""
        physics, t, terminated, truncated = jax.vmap(self._advance)(state, action)
        done = terminated | truncated
        stepped = (physics.obs, BraxEnvState(physics, t))
        obs, next_state = jax.lax.cond(
            jnp.any(done), lambda: _reset_where(done, jax.vmap(self.reset)(keys), stepped), lambda: stepped)
        return obs, next_state, physics.reward, terminated, truncated, self._info(physics)

    @staticmethod
    def _info(physics) -> dict[str, jax.Array]:
        # The generalized positions the step reached (before an auto-reset): what the side
        # view draws the next observation from (envs/pixels.py); the body's forward velocity
        # where the env measures it (Brax's locomotion envs: ``x_velocity``).
        info = {"final_observation": physics.obs, "final_q": physics.pipeline_state.q}
        if "x_velocity" in physics.metrics:
            info[FORWARD_VELOCITY] = physics.metrics["x_velocity"]
        return info

    def render_state(self, state: BraxEnvState) -> jax.Array:
        """The generalized positions ``q`` of ``state`` (``[..., q_size]``), for the side view."""
        return state.physics.pipeline_state.q

    def _advance(self, state: BraxEnvState, action: jax.Array):
        physics = self.env.step(state.physics, action)
        t = state.t + 1
        return physics, t, physics.done > 0.5, t >= self.max_steps

    def observation_space(self, params=None):
        from gymnax.environments import spaces

        return spaces.Box(-jnp.inf, jnp.inf, self.obs_shape, jnp.float32)

    def action_space(self, params=None):
        from gymnax.environments import spaces

        return spaces.Box(-1.0, 1.0, (self.action_spec.size,), jnp.float32)

    def describe(self) -> dict[str, Any]:
        return {"env_id": self.env_id, "library": "brax", "version": version("brax"), "backend": self.backend}


def _reset_where(done: jax.Array, reset: tuple, stepped: tuple) -> tuple:
    """``reset`` where ``done`` (``[N]`` or a scalar), else ``stepped``, leaf by leaf."""
    return jax.tree.map(lambda r, s: jnp.where(done.reshape(done.shape + (1,) * (jnp.ndim(s) - done.ndim)), r, s),
                        reset, stepped)


@dataclass(frozen=True)
class PixelBraxEnv:
    """A Brax env observed through the side view (``env.params.pixels``): observations are
    the last ``frame_stack`` frames, uint8 ``[size, size, 3k]``. The physics is the state
    env's, jitted; the frames are drawn on the host with OpenCV, so this env does not step
    inside ``jit``: curation runs the behaviour policy on ``state_env`` (it sees states) and
    draws each stored step's frame from its ``q`` afterwards."""

    state_env: BraxEnv
    view: Any  # envs.pixels.SideView
    frame_stack: int
    pixels: dict[str, Any]  # the params, for describe()

    @property
    def env_id(self) -> str:
        return self.state_env.env_id

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        size = self.view.params.size
        return (size, size, 3 * self.frame_stack)

    @property
    def action_spec(self) -> ActionSpec:
        return self.state_env.action_spec

    @property
    def max_steps(self) -> int:
        return self.state_env.max_steps

    obs_scale = None
    forward_velocity_index = None  # frames hold no velocity dimension

    @property
    def reward_term(self) -> RewardTermFn | None:
        return self.state_env.reward_term  # a function of the action: the same on frames

    @property
    def termination_fn(self) -> TerminationFn:
        return lambda frames: jnp.zeros(jnp.shape(frames)[:-3], bool)  # pixel envs never terminate

    def reset(self, key):
        raise PowerkitError(
            f"env: {self.env_id} on pixels is drawn on the host and does not step inside jit: it is "
            "evaluated by a host loop (host_reset/host_step); training an agent on real frames (the "
            "online baseline, the real-env learning curve: evaluate.curve_episodes) is not built yet")

    step = batch_step = reset

    # --- host-side stepping: jitted physics, frames drawn with OpenCV between steps --------

    @functools.cached_property
    def _jitted(self):
        env = self.state_env
        return (jax.jit(jax.vmap(env.reset)), jax.jit(env.batch_step),
                jax.jit(lambda state: env.render_state(state)))

    def host_reset(self, keys: jax.Array) -> tuple[np.ndarray, tuple]:
        """``(frames [N, size, size, 3k] uint8, state)`` of ``N`` envs just reset (a reset's
        stack repeats its first frame)."""
        reset, _, render_state = self._jitted
        _, state = reset(keys)
        frame = self.view.render(render_state(state))
        stack = np.concatenate([frame] * self.frame_stack, axis=-1)
        return stack, (state, stack)

    def host_step(self, keys: jax.Array, state: tuple, action: jax.Array):
        """gymnax's six values over ``N`` envs, with the frames drawn on the host; an env
        whose episode ended starts its new stack afresh."""
        _, step, render_state = self._jitted
        physics, stack = state
        _, physics, reward, terminated, truncated, info = step(keys, physics, action)
        frame = self.view.render(render_state(physics))
        done = np.asarray(terminated | truncated)
        moved = np.concatenate([stack[..., 3:], frame], axis=-1)
        fresh = np.concatenate([frame] * self.frame_stack, axis=-1)
        stack = np.where(done[:, None, None, None], fresh, moved)
        return stack, (physics, stack), reward, terminated, truncated, info

    def observation_space(self, params=None):
        from gymnax.environments import spaces

        return spaces.Box(0, 255, self.obs_shape, jnp.uint8)

    def action_space(self, params=None):
        return self.state_env.action_space()

    def describe(self) -> dict[str, Any]:
        return {**self.state_env.describe(), "pixels": self.pixels, "side_view": SIDE_VIEW_VERSION,
                "cv2": version("opencv-python-headless")}


# Brax's locomotion envs observe ``q`` without the root's x (ant: x and y), then ``qd``: the
# root's x velocity ``qd[0]`` is the first dimension after the positions. Tested against the
# physics state on real rollouts (tests/test_brax.py).
_FORWARD_VELOCITY_INDEX = {"hopper": 5, "walker2d": 8, "halfcheetah": 8, "ant": 13}


def make_brax_env(params: BraxEnvParams, registry=None) -> BraxEnv | PixelBraxEnv:
    """Build the Brax env ``params.env_id`` on ``params.backend``; its termination rule comes
    from the ``termination`` component of the same name in ``registry``."""
    from brax import envs

    if params.env_id not in envs._envs:
        raise PowerkitError(f"env.params.env_id: brax {version('brax')} has no environment {params.env_id!r} "
                            f"(available: {', '.join(sorted(envs._envs))})")
    env = envs.get_environment(params.env_id, backend=params.backend)
    # Brax's actuators take actions in [-1, 1]; observations are unbounded.
    action_spec = ActionSpec(discrete=False, size=int(env.action_size), low=(-1.0,) * env.action_size,
                             high=(1.0,) * env.action_size)
    # Brax's own ``observation_size`` runs a reset eagerly, op by op: hundreds of tiny
    # compiles (~15 s on 2 cores); its shape alone needs only a trace.
    obs_shape = tuple(jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs.shape[-1:])
    state_env = BraxEnv(
        env_id=params.env_id, backend=params.backend, env=env, obs_shape=obs_shape, action_spec=action_spec,
        obs_scale=ObsScale((0.0,) * obs_shape[0], (1.0,) * obs_shape[0]), max_steps=params.episode_length,
        termination_fn=termination_for(params.env_id, registry),
        forward_velocity_index=_FORWARD_VELOCITY_INDEX.get(params.env_id),
        reward_term=reward_term_for(params.env_id, registry),
    )
    if params.pixels is None:
        return state_env
    from powerkit.envs.pixels import side_view

    return PixelBraxEnv(state_env, side_view(env.sys, params.pixels, env_id=params.env_id),
                        params.pixels.frame_stack, params.pixels.model_dump(mode="json"))
