"""The world-model member contract, and an ensemble as members stacked on a leading axis.

A member is one architecture; its functions are pure and run inside ``jit``:

- ``init(key, example) -> params``        one member's params; ``example`` is the training
                                           split as a ``Batch`` of numpy arrays (a member may
                                           fit fixed statistics on it, e.g. normalisers)
- ``apply(params, obs, action) -> (next_obs, reward, extras)``
- ``loss(params, batch) -> (objective, reported)``  on a minibatch: a ``Batch`` of raw rows
                                           gathered by index, or rows of ``encode`` if the
                                           member has it; ``reported`` is the loss in the
                                           units results.json shows
- optional ``encode(params, batch) -> rows``: work done once per split before training
                                           (the MLP: features and normalised targets)
- ``to_json() -> dict`` and ``from_json(d)``: the member's shape, saved beside its weights
- optional, for a member that carries a state between steps (``world_model: conv_latent``;
  attribute ``latent_size > 0``): ``latent_of(params, obs) -> latent`` (the state of a real
  observation) and ``apply_latent(params, latent, obs, action) -> (next_obs, reward,
  next_latent)``. Imagined episodes then step the latent, never re-reading the member's own
  predicted observations (``step_member``); ``apply`` is one step from ``latent_of(obs)``.
  Such a member trains on windows of ``horizon`` chained rows (``windows.py``).

and its attributes ``obs_shape`` and ``action`` (an ``ActionSpec``). An ensemble is M
members' params stacked along a leading axis (``init_ensemble``) and trained vmapped; a
batch of envs in different members steps by gathering each env's member (``predict_gathered``)
unless the member offers the faster ``predict_routed(params, member, obs, action, capacity)``
(the MLP does: ``routing.py``).
"""

from __future__ import annotations

from typing import Any, Protocol

import jax
import jax.numpy as jnp

from powerkit.data.transitions import Batch
from powerkit.envs.spaces import ActionSpec


class WorldModelMember(Protocol):
    obs_shape: tuple[int, ...]
    action: ActionSpec

    def init(self, key: jax.Array, example: Batch) -> Any: ...

    def apply(self, params: Any, obs: jax.Array, action: jax.Array) -> tuple[jax.Array, jax.Array, dict]: ...

    def loss(self, params: Any, batch: Batch) -> tuple[jax.Array, jax.Array]: ...

    def to_json(self) -> dict: ...


def over_frames(member: WorldModelMember) -> bool:
    """Whether ``member`` models frames (``[H, W, C]`` observations), not state vectors."""
    return len(member.obs_shape) == 3


def init_ensemble(member: WorldModelMember, keys: jax.Array, example: Batch) -> Any:
    """One member per key, stacked along a leading axis (member ``i`` depends on ``keys[i]`` only).

    Vmapped over the keys, with ``example`` closed over (so a member may compute fixed
    statistics of it with numpy): one program for all members, as training is. Jitted: run
    eagerly, every initializer of every layer shape is a compile of its own (~1 s each for a
    conv net's truncated normals on 2 cores)."""
    return jax.jit(jax.vmap(lambda key: member.init(key, example)))(keys)


def over_members(member: WorldModelMember, fn):
    """``fn`` over the leading member axis of its arguments: ``vmap``, or the members one
    after another in the same program (unrolled: ``lax.map``'s loop body runs a convolution's
    backward pass ~10x slower on XLA:CPU) where the member asks with ``map_members``. A
    convolution vmapped over its weights becomes a grouped convolution that XLA:CPU runs
    several times slower than the members' own convolutions in turn
    (benchmarks/visual_world_model.py); on a GPU the vmapped program is the fast one."""
    if getattr(member, "map_members", False):
        def in_turn(*args):
            count = jax.tree.leaves(args)[0].shape[0]
            outs = [fn(*jax.tree.map(lambda x: x[i], args)) for i in range(count)]
            return jax.tree.map(lambda *xs: jnp.stack(xs), *outs)
        return in_turn
    return jax.vmap(fn)


def num_members(params: Any) -> int:
    return int(jax.tree.leaves(params)[0].shape[0])


def member_params(params: Any, member: jax.Array) -> Any:
    """Member ``member``'s params out of the stacked ensemble."""
    return jax.tree.map(lambda p: p[member], params)


def predict_member(model: WorldModelMember, params: Any, member: jax.Array, obs, action):
    """``(next_obs, reward)`` from one member."""
    next_obs, reward, _ = model.apply(member_params(params, member), obs, action)
    return next_obs, reward


def predict_gathered(model: WorldModelMember, params: Any, member, obs, action):
    """Every env in its own member (``member [N]``), each gathering its member's params:
    the path any architecture takes."""
    return jax.vmap(predict_member, (None, None, 0, 0, 0))(model, params, member, obs, action)


def has_latent(model: WorldModelMember) -> bool:
    """Whether ``model`` carries a state between steps (``latent_of``/``apply_latent``)."""
    return getattr(model, "latent_size", 0) > 0


def step_member(model: WorldModelMember, params: Any, latent, obs, action):
    """``(next_obs, reward, next_latent)`` of one member (a batch or one env): through its
    latent where it has one, else ``apply`` (``latent`` passed through unchanged)."""
    if has_latent(model):
        return model.apply_latent(params, latent, obs, action)
    next_obs, reward, _ = model.apply(params, obs, action)
    return next_obs, reward, latent


def step_gathered(model: WorldModelMember, params: Any, member, latent, obs, action):
    """``step_member`` for every env in its own member (``member [N]``), gathering weights."""
    def one(m, lat, o, a):
        return step_member(model, member_params(params, m), lat, o, a)

    return jax.vmap(one, (0, None if latent is None else 0, 0, 0))(member, latent, obs, action)


def start_latents(model: WorldModelMember, params: Any, obs: jax.Array, chunk: int = 1024) -> jax.Array | None:
    """``[M, S, D]``: every member's latent of each of ``obs [S, ...]`` (None for a member
    without one), computed once so that an episode's reset is a lookup, not an encoder pass."""
    if not has_latent(model):
        return None
    encode = jax.jit(over_members(model, lambda p, o: model.latent_of(p, jnp.asarray(o, jnp.float32))))
    parts = [encode(params, jnp.broadcast_to(obs[i:i + chunk], (num_members(params), *obs[i:i + chunk].shape)))
             for i in range(0, obs.shape[0], chunk)]
    return jnp.concatenate(parts, axis=1)


def open_loop(model: WorldModelMember, params: Any, start: jax.Array, actions: jax.Array) -> jax.Array:
    """``[M, T, B, *obs]``: each member from the real observations ``start [B, ...]`` on the
    actions ``[T, B, ...]``, feeding back its own predictions (its latent, where it has one)."""
    def one(p):
        latent = model.latent_of(p, start) if has_latent(model) else None

        def step(carry, action):
            obs, lat = carry
            next_obs, _, lat = step_member(model, p, lat, obs, action)
            return (next_obs, lat), next_obs

        return jax.lax.scan(step, (start, latent), actions)[1]

    return over_members(model, one)(params)


def example_batch(obs_shape: tuple[int, ...], action: ActionSpec, n: int = 2, obs_dtype=jnp.float32) -> Batch:
    """A ``Batch`` of zeros with the shapes a member's ``init`` sees, for restoring
    saved params into their structure."""
    import numpy as np

    act = np.zeros(n, np.int32) if action.discrete else np.zeros((n, action.size), np.float32)
    obs = np.zeros((n, *obs_shape), obs_dtype)
    return Batch(obs, act, np.zeros(n, np.float32), obs)
