"""benchmarks/count_limits.py: inference floors (weight bytes, a sampler call's FLOPs) against independent counts."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import count_limits
from configs import pusht
from dp_jax import normalizer
from dp_jax.models.unet1d import ConditionalUnet1D, int8_conv_kernels
from dp_jax.policy import DiffusionPolicy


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


def test_sampler_call_flops_count_every_denoising_step():
    config = pusht.get_config("smoke")
    stats = {k: normalizer.fit_limits(np.array([[0.0] * d, [1.0] * d])) for k, d in (("obs", 20), ("action", 2))}
    policy = DiffusionPolicy.from_config(config, stats, 2)
    obs = {"obs": jax.ShapeDtypeStruct((3, config.n_obs_steps, 20), jnp.float32)}
    params = jax.eval_shape(policy.init, jax.random.PRNGKey(0), obs)

    def direct(steps, unroll):
        call = functools.partial(policy.predict_action, sampler="ddim", num_inference_steps=steps, unroll=unroll)
        return jax.jit(call).lower(params, obs, jax.random.PRNGKey(0)).cost_analysis()["flops"]

    assert count_limits.sampler_call_flops(policy, params, obs, "ddim", 5) == pytest.approx(direct(5, 5), rel=1e-6)
    assert direct(5, 1) < 0.5 * direct(5, 5)  # a loop's body counted once: what the function works around
    assert count_limits.sampler_call_floor_ms(7.9e14, 1, 1) == pytest.approx(1000.0)  # 1 s of bf16 matrix work
    assert count_limits.sampler_call_floor_ms(1.0, 3_000_000_000, 2) == pytest.approx(2.0)  # the weight stream
