"""Layers whose gradients stay fast inside loops on XLA:CPU.

Inside a ``while`` loop (``lax.scan``, ``fori_loop``: PPO's epochs and minibatches, a jitted
training epoch) XLA:CPU leaves the convolutions of a convolution's backward pass in the
layouts autodiff gave them (e.g. ``f01b_i01o->01bf`` for the kernel's gradient) and runs them
on its generic emitter instead of Eigen's: the conv agent's gradient ran ~9x slower in PPO's
minibatch scan than as a program of its own (jax-ml/jax#12868; benchmarks/conv_in_loops.py).
``conv2d`` computes the same gradients as convolutions already in the canonical ``NHWC``/``HWIO`` layout, the
transposes that put them there fenced by ``optimization_barrier`` so that XLA cannot fold
them back into the convolution. Forward pass and values: the same ``lax`` convolution.
On other backends ``Conv`` differentiates the plain convolution.
"""

from __future__ import annotations

import functools
from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

_DIMS = ("NHWC", "HWIO", "NHWC")

Padding = tuple[tuple[int, int], tuple[int, int]]


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def conv2d(x: jax.Array, kernel: jax.Array, strides: tuple[int, int], padding: Padding) -> jax.Array:
    """``x [N, H, W, Ci]`` correlated with ``kernel [kh, kw, Ci, Co]`` (``lax``'s
    convolution), with explicit ``padding ((lo, hi), (lo, hi))``."""
    return _plain_conv2d(x, kernel, strides, padding)


def _conv2d_fwd(x, kernel, strides, padding):
    return conv2d(x, kernel, strides, padding), (x, kernel)


def _conv2d_bwd(strides, padding, residuals, dy):
    x, kernel = residuals
    kh, kw = kernel.shape[:2]
    # Kernel gradient: the input's channels as the batch, the batch as the features, the
    # output's gradient (dilated by the strides) as the kernel.
    d_kernel = lax.conv_general_dilated(
        lax.optimization_barrier(jnp.transpose(x, (3, 1, 2, 0))),  # [Ci, H, W, N]
        lax.optimization_barrier(jnp.transpose(dy, (1, 2, 0, 3))),  # [h, w, N, Co]
        (1, 1), padding, rhs_dilation=strides, dimension_numbers=_DIMS)  # [Ci, >=kh, >=kw, Co]
    d_kernel = jnp.transpose(d_kernel[:, :kh, :kw], (1, 2, 0, 3))
    # Input gradient: the dilated output gradient against the flipped kernel, its in and out
    # channels swapped; the padding undoes the forward pass's and covers the rows no window
    # reached.
    pads = []
    for axis, (k, s, (lo, hi)) in enumerate(zip((kh, kw), strides, padding)):
        size, out = x.shape[1 + axis], dy.shape[1 + axis]
        unseen = size + lo + hi - ((out - 1) * s + k)
        pads.append((k - 1 - lo, k - 1 - hi + unseen))
    flipped = lax.optimization_barrier(jnp.transpose(kernel[::-1, ::-1], (0, 1, 3, 2)))
    d_x = lax.conv_general_dilated(dy, flipped, (1, 1), pads, lhs_dilation=strides, dimension_numbers=_DIMS)
    return d_x, d_kernel


conv2d.defvjp(_conv2d_fwd, _conv2d_bwd)


def _plain_conv2d(x, kernel, strides, padding):
    return lax.conv_general_dilated(x, kernel, strides, padding, dimension_numbers=_DIMS)


class Conv(nn.Module):
    """``flax.linen.Conv`` for 2-D ``NHWC`` inputs (its parameter names, shapes and default
    initialisers, so saved params load either way), differentiated by ``conv2d``."""

    features: int
    kernel_size: Sequence[int]
    strides: Sequence[int] = (1, 1)
    padding: str | Sequence[tuple[int, int]] = "SAME"
    kernel_init: Callable = nn.initializers.lecun_normal()
    bias_init: Callable = nn.initializers.zeros_init()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kh, kw = self.kernel_size
        kernel = self.param("kernel", self.kernel_init, (kh, kw, x.shape[-1], self.features))
        bias = self.param("bias", self.bias_init, (self.features,))
        strides = tuple(self.strides)
        padding = self.padding
        if isinstance(padding, str):
            padding = lax.padtype_to_pads(x.shape[-3:-1], (kh, kw), strides, padding)
        padding = tuple(map(tuple, padding))
        lead = x.shape[:-3]
        # Off a CPU the compiler picks the gradient's layouts itself (cuDNN): the fenced
        # transposes would only add copies there.
        conv = conv2d if jax.default_backend() == "cpu" else _plain_conv2d
        y = conv(x.reshape(-1, *x.shape[-3:]), kernel, strides, padding)
        return (y + bias).reshape(*lead, *y.shape[1:])
