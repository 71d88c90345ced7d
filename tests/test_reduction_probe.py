"""unet1d.group_norm_act's GroupNorm + Mish backward (reduction_probe's block_dot_sums case) against autodiff."""

import sys
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import reduction_probe

from dp_jax.models import unet1d


@pytest.mark.parametrize("shape", [(4, 16, 64), (8, 4, 128)])
def test_dot_sums_backward_matches_autodiff(shape):
    norm = nn.GroupNorm(num_groups=8, epsilon=1e-5, dtype=jnp.float32)
    kh, kg, kp = jax.random.split(jax.random.PRNGKey(0), 3)
    h = 3.0 * jax.random.normal(kh, shape) + 1.0
    g = jax.random.normal(kg, shape)
    params = norm.init(kp, h)
    params = jax.tree.map(lambda v: v + 0.3 * jax.random.normal(kp, v.shape), params)  # not the 1 / 0 init
    _, pullback = jax.vjp(lambda p, x: unet1d.mish(norm.apply(p, x)), params, h)
    expected_params, expected_h = pullback(g)
    got_params, got_h = jax.jit(reduction_probe.block_vjp_dot_sums)(h, g, params)
    for key in ("scale", "bias"):
        np.testing.assert_allclose(got_params["params"][key], expected_params["params"][key], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got_h, expected_h, rtol=1e-5, atol=1e-5)
