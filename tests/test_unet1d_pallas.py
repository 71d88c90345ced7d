"""The batch-1 Pallas U-Net (dp_jax.models.unet1d_pallas) against the Flax module, in Pallas' CPU interpreter."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dp_jax.models import unet1d_pallas
from dp_jax.models.unet1d import ConditionalUnet1D, ConvTranspose1d


def test_pallas_denoise_equals_flax_unet(horizon=16):
    """Every kernel kind: plain, stride-2 and transposed convs; GroupNorm + Mish (+ FiLM, + residual) prologues;
    concatenated skips; the action dim padded to a tile. float32, so any indexing slip shows far above 1e-4."""
    dims = (32, 64, 128)
    net = ConditionalUnet1D(down_dims=dims, n_groups=4, diffusion_step_embed_dim=16)
    k = jax.random.split(jax.random.PRNGKey(0), 3)
    x = jax.random.normal(k[0], (1, horizon, 10))
    cond = jax.random.normal(k[1], (1, 20))
    params = jax.jit(net.init)(k[2], x, jnp.zeros((1,)), cond)["params"]
    rng = np.random.default_rng(3)  # non-zero biases and GroupNorm affines, unlike the init
    params = jax.tree.map(lambda p: p + 0.2 * rng.standard_normal(p.shape, np.float32), params)
    films = jax.jit(net.films)(params, jnp.array([7]), cond)
    want = jax.jit(lambda p, x, f: net.apply({"params": p}, x, None, None, films=f))(params, x, films)
    denoise = functools.partial(
        unet1d_pallas.denoise, down_dims=dims, n_groups=4, dtype=jnp.float32, interpret=True
    )  # jitted: the interpreter then compiles once (7 s) instead of kernel by kernel (17 s)
    got = jax.jit(denoise)(unet1d_pallas.prepare(params, 10), x, unet1d_pallas.pack_films(films, dims))
    assert got.shape == (1, horizon, 10)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-4 * float(jnp.abs(want).max()))


def test_conv_kernel_transposed_and_its_input_copy():
    """A transposed conv doubles 5 valid rows to 10 and leaves the padding rows zero, split over the input's 4
    GroupNorm groups (each program computes its group's statistics alone); write_input returns the prologue's
    input (here Mish(GroupNorm(x)) + the sum of r's two partial sums) exactly as the kernels multiplied it."""
    k = jax.random.split(jax.random.PRNGKey(1), 6)
    c, c_out = 32, 16
    x = jnp.zeros((1, unet1d_pallas.ROWS, c)).at[0, :5].set(jax.random.normal(k[0], (5, c)))
    r = jnp.zeros((2, unet1d_pallas.ROWS, c)).at[:, :5].set(jax.random.normal(k[1], (2, 5, c)))  # 2 partial sums
    gamma, beta = jax.random.normal(k[2], (c,)), jax.random.normal(k[3], (c,))
    w, b = 0.1 * jax.random.normal(k[4], (4, c, c_out)), jax.random.normal(k[5], (c_out,))
    source = unet1d_pallas.Source(x, gamma, beta, residual=r)
    y, t_out, built = unet1d_pallas.conv(
        [source], w, b, t_in=5, stride=2, transposed=True, n_groups=4, write_input=True, dtype=jnp.float32,
        interpret=True, max_chunk=8, target_programs=8,
    )  # fmt: skip
    groups = x[0, :5].reshape(5, 4, c // 4)
    mean, var = groups.mean(axis=(0, 2), keepdims=True), groups.var(axis=(0, 2), keepdims=True)
    h = ((groups - mean) / jnp.sqrt(var + 1e-5)).reshape(5, c) * gamma + beta
    h = h * jnp.tanh(jax.nn.softplus(h)) + r[0, :5] + r[1, :5]
    np.testing.assert_allclose(np.asarray(built[0, :5]), np.asarray(h), atol=1e-5)
    assert not np.asarray(built[0, 5:]).any()
    want = ConvTranspose1d(c_out).apply({"params": {"kernel": w, "bias": b}}, h[None])[0]
    assert t_out == 10 and y.shape[0] == 4  # one tile of 16 channels x 4 splits (a GroupNorm group each)
    y = y.sum(axis=0)  # the partial sums of the split-K programs
    np.testing.assert_allclose(np.asarray(y[:10]), np.asarray(want), atol=1e-4)
    assert not np.asarray(y[10:]).any()
