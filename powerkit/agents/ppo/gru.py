"""The GRU recurrence over time with a hand-written backward pass.

``nn.GRUCell``'s math (r, z, n gates; the candidate's recurrent bias inside ``r * (...)``)
after the input side of every gate has been computed for all steps at once. Autodiff of a
``lax.scan`` accumulates the recurrent weight's gradient inside the backward loop, one
small ``[H, B] x [B, 3H]`` matmul and a ``[H, 3H]`` add per step; on XLA:CPU a step of a
small GRU costs per operation, not per flop, so this backward pass keeps only the
recurrence itself in the loop (elementwise gate derivatives and one ``[B, 3H] x [3H, H]``
matmul) and forms the weight and bias gradients afterwards as one matmul over all steps.
The gradients equal autodiff's (tests/test_ppo_core.py); the loop runs ~1.5-2.5x faster
(docs/performance.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _cell(h, x_t, reset_t, w_hidden, b_hn):
    """One step: the new hidden state and what the backward pass needs."""
    size = h.shape[-1]
    h_prev = jnp.where(reset_t[:, None], jnp.zeros_like(h), h)  # carry reset at episode starts
    h_gates = h_prev @ w_hidden
    r = jax.nn.sigmoid(x_t[:, :size] + h_gates[:, :size])
    z = jax.nn.sigmoid(x_t[:, size:2 * size] + h_gates[:, size:2 * size])
    h_n = h_gates[:, 2 * size:] + b_hn
    n = jnp.tanh(x_t[:, 2 * size:] + r * h_n)
    return (1.0 - z) * n + z * h_prev, (h_prev, r, z, n, h_n)


def gru_scan_reference(x_gates, h0, resets, w_hidden, b_hn):
    """The recurrence as a plain scan, differentiated by autodiff (the backward pass's check)."""

    def step(h, inputs):
        h, _ = _cell(h, *inputs, w_hidden, b_hn)
        return h, h

    return jax.lax.scan(step, h0, (x_gates, resets))


@jax.custom_vjp
def gru_scan(x_gates: jax.Array, h0: jax.Array, resets: jax.Array, w_hidden: jax.Array,
             b_hn: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(h_T, hs)`` of a GRU over ``T`` steps.

    ``x_gates`` ``[T, B, 3H]``: the input side of the r, z, n gates with their input biases;
    ``h0`` ``[B, H]``; ``resets`` ``[T, B]`` bool, the carry is zeroed before a step where set;
    ``w_hidden`` ``[H, 3H]`` the recurrent kernels of r, z, n; ``b_hn`` ``[H]`` the candidate's
    recurrent bias. ``hs`` ``[T, B, H]`` is the hidden state after every step.
    """
    return gru_scan_reference(x_gates, h0, resets, w_hidden, b_hn)


def _gru_scan_fwd(x_gates, h0, resets, w_hidden, b_hn):
    def step(h, inputs):
        h, saved = _cell(h, *inputs, w_hidden, b_hn)
        return h, (h, saved)

    h_last, (hs, saved) = jax.lax.scan(step, h0, (x_gates, resets))
    return (h_last, hs), (saved, resets, w_hidden)


def _gru_scan_bwd(residuals, cotangents):
    (h_prev, r, z, n, h_n), resets, w_hidden = residuals
    d_last, d_hs = cotangents
    w_hidden_t = w_hidden.T

    def step(d_h, inputs):
        d_out, h_prev_t, r_t, z_t, n_t, h_n_t, reset_t = inputs
        d_h = d_h + d_out
        d_n_pre = d_h * (1.0 - z_t) * (1.0 - n_t * n_t)
        d_z_pre = d_h * (h_prev_t - n_t) * z_t * (1.0 - z_t)
        d_r_pre = d_n_pre * h_n_t * r_t * (1.0 - r_t)
        d_h_gates = jnp.concatenate([d_r_pre, d_z_pre, d_n_pre * r_t], axis=-1)
        d_h_prev = d_h * z_t + d_h_gates @ w_hidden_t
        d_h = jnp.where(reset_t[:, None], jnp.zeros_like(d_h_prev), d_h_prev)
        return d_h, (jnp.concatenate([d_r_pre, d_z_pre, d_n_pre], axis=-1), d_h_gates)

    d_h0, (d_x_gates, d_h_gates) = jax.lax.scan(
        step, d_last, (d_hs, h_prev, r, z, n, h_n, resets), reverse=True)
    size = h_prev.shape[-1]
    d_w_hidden = jnp.einsum("tbh,tbg->hg", h_prev, d_h_gates)
    d_b_hn = jnp.sum(d_h_gates[..., 2 * size:], axis=(0, 1))
    return d_x_gates, d_h0, None, d_w_hidden, d_b_hn


gru_scan.defvjp(_gru_scan_fwd, _gru_scan_bwd)
