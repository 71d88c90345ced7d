"""dp_jax.unet_kernels' launch plan: executed with NumPy it is the Flax U-Net's denoising step."""

import itertools
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import unet_cuda

from dp_jax import unet_kernels
from dp_jax.models.unet1d import ConditionalUnet1D, int8_conv_kernels


@pytest.mark.parametrize("down_dims", [(16, 32, 64), (32, 64)])
def test_plan_executed_with_numpy_is_the_unet_step(down_dims):
    net = ConditionalUnet1D(down_dims, 5, 8, 32)
    sample = jax.random.normal(jax.random.PRNGKey(1), (1, 16, 3))
    cond = jax.random.normal(jax.random.PRNGKey(2), (1, 7))
    params = net.init(jax.random.PRNGKey(0), sample, jnp.zeros((1,), jnp.int32), cond)["params"]
    leaves, tree = jax.tree.flatten(params)  # every parameter off its init, GroupNorm's 1 / 0 included
    keys = jax.random.split(jax.random.PRNGKey(3), len(leaves))
    params = jax.tree.unflatten(tree, [v + 0.2 * jax.random.normal(k, v.shape) for v, k in zip(leaves, keys)])
    films = net.films(params, jnp.array([7]), cond)
    expected = np.asarray(net.apply({"params": params}, sample, None, None, films=films))[0]

    plan = unet_kernels.unet_plan(down_dims, 3)
    assert len(plan) == 12 * len(down_dims) - 1  # 5 or 6 convolutions a level and mid, 2 at the head
    buffers = unet_kernels.run_plan(
        plan,
        jax.tree.map(np.asarray, params),
        {k: np.asarray(v[0]) for k, v in films.items()},
        np.asarray(sample[0]),
    )
    got = buffers["final_conv/out"][:16]
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4 * np.abs(expected).max())


def test_transposed_taps_follow_pytorchs_rule():
    """ConvTranspose1d(k=4, s=2, p=1): out[2m] = x[m] W1 + x[m-1] W3, out[2m+1] = x[m+1] W0 + x[m] W2."""
    offsets, phases = unet_kernels.taps(4, 2, 1, transposed=True)
    assert offsets == (1, 0, 0, -1) and phases == (1, 0, 1, 0)
    assert unet_kernels.taps(5, 1, 2, transposed=False) == ((-2, -1, 0, 1, 2), (0,) * 5)


def test_k_slices_divide_every_source():
    plan = unet_kernels.unet_plan((512, 1024, 2048), 10)
    for launch in plan:
        for target in (132, 528):
            k = unet_kernels.k_slice_for(launch, target)
            assert k % 16 == 0 and k <= 512
            assert all(unet_kernels.round_up(s.channels, 16) % k == 0 for s in launch.sources)


def test_residual_groups_join_each_residual_conv_to_its_blocks_first_conv():
    """The two-view U-Net's 5 residual 1x1 convolutions (the blocks whose channels change) each join the launch of
    their block's first convolution, which builds the same input: 35 convolutions in 30 launches, in plan order."""
    plan = unet_kernels.unet_plan((512, 1024, 2048), 10)
    groups = unet_kernels.residual_groups(plan)
    assert len(plan) == 35 and len(groups) == 30
    pairs = [tuple(plan[i].param for i in g) for g in groups if len(g) == 2]
    blocks = ["down0_res0", "down1_res0", "down2_res0", "up0_res0", "up1_res0"]
    assert pairs == [(f"{b}/block0/Conv1d_0", f"{b}/residual_conv") for b in blocks]
    assert [g[0] for g in groups] == sorted(g[0] for g in groups)
    assert sorted(i for g in groups for i in g) == list(range(35))


def test_packed_tiles_put_each_blocks_chunk_in_one_contiguous_range():
    """Element (j, c, n) of a (k, C_in, C_out) kernel lands at flat index
    ((n // N_t * C_in / 16 + c // 16) * k + j) * 16 * N_t + (c % 16) * N_t + n % N_t, as unet_kernels.cu reads it."""
    k, c_in, c_out, n_tile = 3, 48, 64, 32
    kernel = np.arange(k * c_in * c_out).reshape(k, c_in, c_out)
    flat = unet_kernels.pack_tiles(kernel, n_tile).ravel()
    j, c, n = np.meshgrid(np.arange(k), np.arange(c_in), np.arange(c_out), indexing="ij")
    index = ((n // n_tile * (c_in // 16) + c // 16) * k + j) * 16 * n_tile + (c % 16) * n_tile + n % n_tile
    np.testing.assert_array_equal(flat[index], kernel)


def test_packed_fragments_give_each_lane_its_mma_b_fragments():
    """Byte 4 h + e of lane l's 8 in warp w's block of tap j, chunk c, column tile T is kernel element (j,
    16 c + 2 (l % 4) + (0, 1, 8, 9)[e], T N_t + 16 w + 8 h + l // 4): PTX's mma.m16n8k16 B layout (b0, b1 at
    k = 2 (l % 4) + 0, 1; b2, b3 eight rows down; column l // 4), for both 8-column halves h."""
    k, c_in, c_out, n_tile = 3, 32, 64, 32
    kernel = np.random.default_rng(0).integers(-127, 128, (k, c_in, c_out)).astype(np.int8)
    packed = unet_kernels.pack_fragments(kernel, n_tile)
    assert packed.shape == (c_out // n_tile, c_in // 16, k, n_tile // 16, 32, 8)
    for t, c, j, w, lane, byte in itertools.product(*map(range, packed.shape)):
        h, e = divmod(byte, 4)
        row = 16 * c + 2 * (lane % 4) + (0, 1, 8, 9)[e]
        assert packed[t, c, j, w, lane, byte] == kernel[j, row, t * n_tile + 16 * w + 8 * h + lane // 4]


def test_dequantized_int8_kernels_are_within_half_a_scale():
    params = {"a": {"kernel": jax.random.normal(jax.random.PRNGKey(0), (5, 8, 4)), "bias": jnp.ones(4)}}
    quantized = int8_conv_kernels(params)
    back = unet_cuda.dequantized(quantized)
    assert set(back["a"]) == {"kernel", "bias"}  # the scale folded into the kernel
    error = np.abs(np.asarray(back["a"]["kernel"]) - np.asarray(params["a"]["kernel"]))
    scale = np.asarray(quantized["a"]["kernel_scale"])
    assert np.all(error <= scale / 2 + 1e-7) and error.max() > scale.min() / 10  # rounded, not exact
    np.testing.assert_array_equal(back["a"]["bias"], params["a"]["bias"])


def test_cuda_defines_cover_every_layout_name_the_kernels_use():
    import re

    source = (Path(unet_kernels.__file__).parent / "unet_kernels.cu").read_text()
    used = set(re.findall(r"\b(D_[A-Z_]+|PADR|AROWS|STAGES|MAXK|SRC_LEN)\b", source))
    defined = set(re.findall(r"#define (\w+) ", unet_kernels.cuda_defines()))
    assert used and used <= defined


@pytest.mark.parametrize("clip", [True, False])
def test_ddim_coefficients_give_diffusions_ddim_steps(clip):
    """The ddim_update kernel's formula with these coefficients, in NumPy, is diffusion.ddim_step at every step."""
    from dp_jax import diffusion

    schedule = diffusion.make_schedule("squaredcos_cap_v2", 100)
    coef = unet_kernels.ddim_coefficients(np.asarray(schedule.alphas_cumprod), 16, clip)
    timesteps = diffusion.inference_timesteps(100, 16)
    rng = np.random.default_rng(0)
    for row, t in zip(coef, timesteps):
        x, eps = rng.normal(size=(2, 1, 16, 10)).astype(np.float32) * 1.5
        x0 = (x - row[1] * eps) * row[0]
        x0 = np.clip(x0, -1, 1) if row[4] else x0
        expected = diffusion.ddim_step(schedule, eps, t, t - 100 // 16, x, clip_sample=clip)
        np.testing.assert_allclose(row[2] * x0 + row[3] * eps, expected, rtol=1e-5, atol=1e-5)
    assert coef[-1, 2] == 1.0 and coef[-1, 3] == 0.0  # the last step lands on abar = 1
