"""benchmarks/count_limits.py: the weight-stream floor of batch-1 inference against independent byte counts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import count_limits
from dp_jax.models.unet1d import ConditionalUnet1D, int8_conv_kernels


def test_weight_bytes_of_a_hand_made_tree():
    tree = {"conv": {"kernel": jnp.zeros((5, 4, 3)), "bias": jnp.zeros(3)}, "dense": {"kernel": jnp.zeros((4, 6))}}
    assert count_limits.denoiser_weight_bytes(tree, 2) == 2 * (60 + 3 + 24)
    assert count_limits.denoiser_weight_bytes(tree, 4) == 4 * (60 + 3 + 24)
    # int8: the (k, C_in, C_out) kernel at 1 byte and a float32 scale per output channel; the 2-D kernel stays wide
    assert count_limits.denoiser_weight_bytes(tree, 2, int8_kernels=True) == 60 + 4 * 3 + 2 * (3 + 24)
    assert count_limits.weight_stream_floor_ms(3_000_000_000, 16) == pytest.approx(16.0)  # 48 GB at 3 TB/s


def test_int8_bytes_equal_what_int8_conv_kernels_stores():
    model = ConditionalUnet1D(down_dims=(16, 32), kernel_size=5, n_groups=8, diffusion_step_embed_dim=16)
    params = model.init(jax.random.PRNGKey(0), jnp.zeros((1, 8, 2)), jnp.zeros((1,)), jnp.zeros((1, 7)))["params"]
    stored = int8_conv_kernels(params)
    leaves = jax.tree.leaves(stored)
    assert any(x.dtype == jnp.int8 for x in leaves)
    # int8 kernels and their float32 scales as stored; every other weight at bf16's 2 bytes
    paths = jax.tree_util.tree_flatten_with_path(stored)[0]
    expected = sum(
        x.nbytes if (x.dtype == jnp.int8 or p[-1].key == "kernel_scale") else 2 * x.size for p, x in paths
    )
    assert count_limits.denoiser_weight_bytes(params, 2, int8_kernels=True) == expected
    shapes = jax.eval_shape(lambda: params)  # abstract arrays count the same
    assert count_limits.denoiser_weight_bytes(shapes, 2, int8_kernels=True) == expected
    assert count_limits.denoiser_weight_bytes(params, 2) == 2 * sum(np.size(x) for x in jax.tree.leaves(params))
