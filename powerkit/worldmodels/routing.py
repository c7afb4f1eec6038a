"""Stepping many envs that sit in different members: route data to weights.

Gathering each env's member weights turns a step into N matrix-vector products over
copied weights. Instead the observations move: envs are grouped by member into a
``[M, C, ...]`` buffer (position = rank among the envs of the same member), all members
run as one batched matmul per layer, and results are scattered back — the pattern of
mixture-of-experts layers. Three exact paths, chosen per step inside ``jit``:

- every env in one member (the single-model baseline): that member's weights on all rows;
- at most ``c`` envs in any member, for the smallest ``c`` of a short ladder of
  capacities from ``ceil(N/M)`` (a balanced, e.g. stratified, assignment: no padding) up
  to ``C``, sized so that i.i.d. uniform assignment overflows on < 0.1% of steps: grouped
  with capacity ``c``;
- more: the gather path.

Grouping pads to ``M * c`` rows, so i.i.d. assignment costs ``M*c/N`` times the rows of a
single member — larger batches of envs amortise it.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from powerkit.worldmodels.member import member_params
from powerkit.worldmodels.mlp import MLPMember, MLPParams, apply_grouped, apply_layers, decode, features

OVERFLOW_PROBABILITY = 1e-3


def group_capacity(num_envs: int, num_members: int, overflow_probability: float = OVERFLOW_PROBABILITY) -> int:
    """Smallest C with P(some member gets > C of N uniformly assigned envs) below the target."""
    if num_members == 1:
        return num_envs
    p = 1.0 / num_members
    tail = 1.0  # P(X > c) for X ~ Binomial(N, 1/M)
    for c in range(num_envs + 1):
        tail -= math.comb(num_envs, c) * p**c * (1 - p) ** (num_envs - c)
        if num_members * max(tail, 0.0) < overflow_probability:
            return max(c, math.ceil(num_envs / num_members))
    return num_envs


def capacity_ladder(num_envs: int, num_members: int, capacity: int) -> list[int]:
    """Capacities tried smallest first: balanced, then 1.25x, 1.5x, 2x of it, then ``capacity``."""
    balanced = math.ceil(num_envs / num_members)
    steps = {min(capacity, math.ceil(balanced * f)) for f in (1.0, 1.25, 1.5, 2.0)} | {capacity}
    return sorted(c for c in steps if c >= balanced)


def predict_routed(spec: MLPMember, params: MLPParams, member, obs, action, capacity: int):
    """Next observations and rewards of ``N`` envs in members ``member [N]`` (exact).

    ``params`` is the stacked ensemble; its normalisers are the same in every member (fitted
    on one split), so member 0's serve all rows."""
    num_members = params.layers[0]["w"].shape[0]
    inputs, targets = member_params((params.inputs, params.targets), 0)
    x = features(spec, inputs, obs, action)  # [N, in]
    one_hot = jax.nn.one_hot(member, num_members, dtype=jnp.int32)  # [N, M]
    counts = one_hot.sum(0)
    pos = (jnp.cumsum(one_hot, 0) - 1)[jnp.arange(member.shape[0]), member]  # rank within member

    def single():
        layers = jax.tree.map(lambda p: p[member[0]], params.layers)
        return apply_layers(spec, layers, x)

    def grouped_with(c):
        def run():
            buf = jnp.zeros((num_members, c, x.shape[-1]), x.dtype).at[member, pos].set(x)
            return apply_grouped(spec, params.layers, buf)[member, pos]

        return run

    ladder = capacity_ladder(member.shape[0], num_members, capacity)

    def gathered():
        return jax.vmap(lambda m, xi: apply_layers(spec, member_params(params.layers, m), xi))(member, x)

    most = counts.max()
    conditions = [most == member.shape[0], *(most <= c for c in ladder)]
    branch = jnp.select(conditions, list(range(len(conditions))), len(conditions))
    out = jax.lax.switch(branch, [single, *(grouped_with(c) for c in ladder), gathered])
    return decode(spec, targets, obs, out)


def route_members(model, params, member, obs, action, capacity: int, latent=None):
    """``predict_routed`` for any member whose ``apply`` takes a batch: the envs grouped by
    member into ``[M, c, ...]`` buffers and each member applied to its own group
    (``over_members``: vmapped, or in turn on a CPU for convolutions), through the same
    three exact paths and capacity ladder. What a conv member needs: gathering each env's
    weights (``predict_gathered``) is a convolution vmapped over weights per env.

    With ``latent`` (``[N, D]``: a member that carries a state, ``member.step_member``) the
    latents are routed with the observations and ``(next_obs, reward, next_latent)`` come back."""
    from powerkit.worldmodels.member import num_members, over_members, step_gathered, step_member

    m_count, n = num_members(params), member.shape[0]
    one_hot = jax.nn.one_hot(member, m_count, dtype=jnp.int32)
    counts = one_hot.sum(0)
    pos = (jnp.cumsum(one_hot, 0) - 1)[jnp.arange(n), member]
    inputs = (obs, action) if latent is None else (obs, action, latent)

    def apply_batch(p, o, a, *state):
        next_obs, reward, next_latent = step_member(model, p, state[0] if state else None, o, a)
        return (next_obs, reward) if latent is None else (next_obs, reward, next_latent)

    def single():
        return apply_batch(member_params(params, member[0]), *inputs)

    def grouped_with(c):
        def run():
            bufs = [jnp.zeros((m_count, c, *x.shape[1:]), x.dtype).at[member, pos].set(x) for x in inputs]
            out = over_members(model, apply_batch)(params, *bufs)
            return jax.tree.map(lambda x: x[member, pos], out)

        return run

    def gathered():
        next_obs, reward, next_latent = step_gathered(model, params, member, latent, obs, action)
        return (next_obs, reward) if latent is None else (next_obs, reward, next_latent)

    ladder = capacity_ladder(n, m_count, capacity)
    most = counts.max()
    conditions = [most == n, *(most <= c for c in ladder)]
    branch = jnp.select(conditions, list(range(len(conditions))), len(conditions))
    return jax.lax.switch(branch, [single, *(grouped_with(c) for c in ladder), gathered])
