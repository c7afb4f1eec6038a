"""`powerkit.layers.Conv`: flax's Conv (params, values, gradients) with a backward pass that
XLA:CPU keeps on its fast convolution path inside loops."""

import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from powerkit.layers import Conv

CASES = [  # features, kernel, strides, padding, input [H, W, C]
    (16, (8, 8), (4, 4), "VALID", (64, 64, 3)),  # ARLBench's first layer
    (32, (4, 4), (2, 2), "VALID", (15, 15, 16)),
    (32, (3, 3), (2, 2), "SAME", (64, 64, 9)),  # the world model's encoder
    (48, (3, 3), (1, 1), "SAME", (8, 8, 16)),  # the subpixel decoder
    (5, (3, 2), (2, 1), ((1, 2), (0, 1)), (9, 7, 4)),  # uneven kernel, strides and padding
]


@pytest.mark.parametrize("features,kernel,strides,padding,shape", CASES)
def test_conv_is_flax_conv_with_the_same_gradients(features, kernel, strides, padding, shape):
    key = jax.random.PRNGKey(0)
    x = jax.random.normal(key, (2, 3, *shape))  # two leading axes, as the agent's [T, B]
    ours, flax_conv = (cls(features, kernel, strides=strides, padding=padding) for cls in (Conv, nn.Conv))
    params = flax_conv.init(key, x)
    assert jax.tree.map(jnp.shape, ours.init(key, x)) == jax.tree.map(jnp.shape, params)
    np.testing.assert_array_equal(ours.init(key, x)["params"]["kernel"], params["params"]["kernel"])

    def loss(module):
        return lambda p, x: jnp.sum(jnp.sin(module.apply(p, x)))

    np.testing.assert_allclose(ours.apply(params, x), flax_conv.apply(params, x), rtol=1e-6, atol=1e-6)
    ours_grads = jax.grad(loss(ours), argnums=(0, 1))(params, x)
    flax_grads = jax.grad(loss(flax_conv), argnums=(0, 1))(params, x)
    for a, b in zip(jax.tree.leaves(ours_grads), jax.tree.leaves(flax_grads)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the layouts XLA:CPU picks")
def test_gradient_convolutions_inside_a_scan_are_in_the_canonical_layout():
    net = nn.Sequential([Conv(8, (4, 4), strides=(2, 2), padding="VALID"), nn.relu,
                         Conv(8, (3, 3), strides=(1, 1), padding="VALID")])
    x = jnp.ones((4, 16, 16, 3))
    params = net.init(jax.random.PRNGKey(0), x)

    def steps(params):
        def step(p, _):
            g = jax.grad(lambda p: net.apply(p, x).sum())(p)
            return jax.tree.map(lambda a, b: a - 1e-3 * b, p, g), None

        return jax.lax.scan(step, params, None, 3)[0]

    text = jax.jit(steps).lower(params).compile().as_text()
    labels = re.findall(r"dim_labels=([\w>-]+)", text)
    assert len(labels) >= 4  # forward, and both gradients of the second layer
    assert set(labels) == {"b01f_01io->b01f"}, labels
