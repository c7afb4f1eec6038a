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


def example_batch(obs_shape: tuple[int, ...], action: ActionSpec, n: int = 2, obs_dtype=jnp.float32) -> Batch:
    """A ``Batch`` of zeros with the shapes a member's ``init`` sees, for restoring
    saved params into their structure."""
    import numpy as np

    act = np.zeros(n, np.int32) if action.discrete else np.zeros((n, action.size), np.float32)
    obs = np.zeros((n, *obs_shape), obs_dtype)
    return Batch(obs, act, np.zeros(n, np.float32), obs)
