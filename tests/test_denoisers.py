"""Tests for the U-Net and transformer denoisers.

Parameter counts are checked against independent per-layer sums of the
PyTorch reference layer shapes; conv layers against direct numpy
implementations of torch.nn.Conv1d / ConvTranspose1d semantics.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from configs import pusht
from dp_jax.models.transformer import TransformerDenoiser, weight_decay_mask
from dp_jax.models.unet1d import (
    CONV_IMPLS,
    ConditionalUnet1D,
    Conv1d,
    ConvTranspose1d,
    correlate1d,
    mish,
    sinusoidal_embedding,
)
from dp_jax.policy import DiffusionPolicy

# The CPU test box compiles RBG keys much faster than threefry; model init is
# jitted for the same reason (one compile instead of one per parameter shape).
KEY = jax.random.key(0, impl="rbg")
RNG = np.random.default_rng(0)


def init(model, *args):
    return jax.jit(model.init)(KEY, *args)


def n_params(tree) -> int:
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree))


# ---------------------------------------------------------------- PyTorch layer sizes
def conv(c_in, c_out, k):
    return k * c_in * c_out + c_out


def linear(n_in, n_out):
    return n_in * n_out + n_out


def group_norm(c):
    return 2 * c


def conv_block(c_in, c_out, k):
    return conv(c_in, c_out, k) + group_norm(c_out)


def res_block(c_in, c_out, cond_dim, k):
    residual = conv(c_in, c_out, 1) if c_in != c_out else 0
    return conv_block(c_in, c_out, k) + linear(cond_dim, 2 * c_out) + conv_block(c_out, c_out, k) + residual


def reference_unet_params(input_dim, global_cond_dim, down_dims, k, dsed):
    """Sum of the reference ConditionalUnet1D module sizes (cond_predict_scale=True)."""
    cond_dim = dsed + global_cond_dim
    total = linear(dsed, 4 * dsed) + linear(4 * dsed, dsed)
    in_out = list(zip([input_dim, *down_dims[:-1]], down_dims))
    for i, (d_in, d_out) in enumerate(in_out):
        total += res_block(d_in, d_out, cond_dim, k) + res_block(d_out, d_out, cond_dim, k)
        if i < len(in_out) - 1:
            total += conv(d_out, d_out, 3)  # Downsample1d
    total += 2 * res_block(down_dims[-1], down_dims[-1], cond_dim, k)
    for d_in, d_out in reversed(in_out[1:]):
        total += res_block(2 * d_out, d_in, cond_dim, k) + res_block(d_in, d_in, cond_dim, k)
        total += conv(d_in, d_in, 4)  # Upsample1d = ConvTranspose1d(d, d, 4, 2, 1)
    total += conv_block(down_dims[0], down_dims[0], k) + conv(down_dims[0], input_dim, 1)
    return total


def reference_transformer_params(input_dim, cond_dim, horizon, n_obs_steps, n_layer, n_emb):
    """Sum of the reference TransformerForDiffusion module sizes (MLP cond encoder)."""
    e = n_emb
    mha = 3 * e * e + 3 * e + linear(e, e)  # in_proj + out_proj
    layer = 2 * mha + linear(e, 4 * e) + linear(4 * e, e) + 3 * 2 * e
    return (
        linear(input_dim, e)
        + horizon * e  # pos_emb
        + linear(cond_dim, e)
        + (1 + n_obs_steps) * e  # cond_pos_emb
        + linear(e, 4 * e)
        + linear(4 * e, e)
        + n_layer * layer
        + 2 * e  # ln_f
        + linear(e, input_dim)
    )


# ---------------------------------------------------------------- U-Net
@pytest.mark.parametrize(
    "global_cond_dim, down_dims, dsed, millions",
    [
        (40, (256, 512, 1024), 256, 65.8),  # Push-T lowdim
        (132, (512, 1024, 2048), 128, 251.5),  # large config
    ],
)
def test_unet_param_count_matches_reference(global_cond_dim, down_dims, dsed, millions):
    model = ConditionalUnet1D(down_dims=down_dims, kernel_size=5, n_groups=8, diffusion_step_embed_dim=dsed)
    shapes = jax.eval_shape(
        model.init, KEY, jnp.zeros((1, 16, 2)), jnp.zeros((1,)), jnp.zeros((1, global_cond_dim))
    )
    count = n_params(shapes)
    print(f"ConditionalUnet1D{down_dims} dsed={dsed}: {count} params")
    assert count == reference_unet_params(2, global_cond_dim, down_dims, 5, dsed)
    assert round(count / 1e6, 1) == millions


@pytest.fixture(scope="module")
def small_unet():
    model = ConditionalUnet1D(down_dims=(16, 32, 64), kernel_size=5, n_groups=8, diffusion_step_embed_dim=32)
    sample = RNG.normal(size=(2, 8, 3)).astype(np.float32)
    cond = RNG.normal(size=(2, 7)).astype(np.float32)
    params = init(model, sample, jnp.array([0, 5]), cond)
    return model, params, sample, cond, jax.jit(model.apply)


def test_unet_output_shape(small_unet):
    _, params, sample, cond, apply = small_unet
    out = apply(params, sample, jnp.array([3, 90]), cond)
    assert out.shape == sample.shape
    assert out.dtype == jnp.float32
    assert np.all(np.isfinite(out))


def test_unet_rejects_bad_horizon(small_unet):
    model, params, _, cond, _ = small_unet
    with pytest.raises(ValueError, match="divisible by 2\\*\\*2=4"):
        model.apply(params, jnp.zeros((2, 10, 3)), jnp.array([0, 1]), cond)


def test_unet_conditioning_changes_output(small_unet):
    _, params, sample, cond, apply = small_unet
    t = jnp.array([3, 3])
    base = apply(params, sample, t, cond)
    assert not np.allclose(base, apply(params, sample, t, cond + 1.0), atol=1e-4)
    assert not np.allclose(base, apply(params, sample, t + 40, cond), atol=1e-4)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_unet_precomputed_films_give_the_same_output(small_unet, dtype):
    model, params, sample, cond, _ = small_unet
    model = model.clone(dtype=dtype)
    t = jnp.array([3, 90])
    films = model.films(params["params"], t, cond)
    assert sorted(films) == sorted(name for name, _ in model.residual_blocks())
    assert {name: f.shape for name, f in films.items()} == {n: (2, 2 * c) for n, c in model.residual_blocks()}
    direct = model.apply(params, sample, t, cond)
    # With films the step and the condition are not read at all.
    hoisted = model.apply(params, sample, jnp.zeros_like(t), jnp.zeros_like(cond), films=films)
    np.testing.assert_array_equal(np.asarray(hoisted, np.float32), np.asarray(direct, np.float32))


def test_unet_conv_impls_compute_the_same(small_unet):
    """shift_add moves each convolution's shifts from the GEMM's input to its output: the same network and
    parameters, the same outputs up to float32 rounding; an unknown impl is refused by name."""
    model, params, sample, cond, apply = small_unet
    t = jnp.array([3, 90])
    shifted = jax.jit(model.clone(conv_impl="shift_add").apply)(params, sample, t, cond)
    np.testing.assert_allclose(
        np.asarray(shifted), np.asarray(apply(params, sample, t, cond)), rtol=1e-5, atol=1e-5
    )
    with pytest.raises(ValueError, match="conv impl 'fft'"):
        model.clone(conv_impl="fft").apply(params, sample, t, cond)


def test_unet_norm_impls_compute_the_same_output_and_gradients(small_unet):
    """dot_sums' hand-written GroupNorm + Mish gradient is autodiff's of flax's GroupNorm and mish, on the same
    parameters (GroupNorm's off its 1 / 0 init), up to float32 rounding; an unknown impl is refused by name."""
    model, params, sample, cond, _ = small_unet
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(4), len(leaves))
    params = jax.tree.unflatten(tree, [v + 0.3 * jax.random.normal(k, v.shape) for v, k in zip(leaves, keys)])
    t = jnp.array([3, 90])

    def value_and_grad(m):
        def loss(p, x):
            return jnp.sum(jnp.sin(m.apply(p, x, t, cond)))

        return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(params, sample)

    ours = value_and_grad(model.clone(norm_impl="dot_sums"))
    reference = value_and_grad(model)
    assert jax.tree.structure(ours) == jax.tree.structure(reference)
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(reference), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5 * np.abs(b).max())
    norm_grads = ours[1][0]["params"]["down1_res0"]["block0"]["GroupNorm_0"]
    assert np.abs(np.asarray(norm_grads["scale"])).min() > 0  # every channel's sum is there

    config = pusht.get_config("smoke")
    config.policy.unet.norm_impl = "batch"
    with pytest.raises(ValueError, match="config.policy.unet.norm_impl='batch': expected one of flax, dot_sums"):
        DiffusionPolicy.from_config(config, {}, 2)


def test_unet_bf16_compute_keeps_f32_params():
    model = ConditionalUnet1D(down_dims=(16, 32), kernel_size=3, diffusion_step_embed_dim=16, dtype=jnp.bfloat16)
    args = jnp.ones((1, 4, 2)), jnp.ones((1,)), jnp.ones((1, 3))
    params = jax.eval_shape(model.init, KEY, *args)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(params))
    assert jax.eval_shape(model.apply, params, *args).dtype == jnp.bfloat16


def numpy_conv1d(x, w, b, stride):
    """torch.nn.Conv1d with padding=k//2 on (B, T, C) input; w is (k, C_in, C_out)."""
    k = w.shape[0]
    xp = np.pad(x, ((0, 0), (k // 2, k // 2), (0, 0)))
    t_out = (xp.shape[1] - k) // stride + 1
    return np.stack([np.einsum("bjc,jco->bo", xp[:, t * stride : t * stride + k], w) for t in range(t_out)], 1) + b


@pytest.mark.parametrize("conv_impl", CONV_IMPLS)
@pytest.mark.parametrize("kernel_size, stride, length", [(5, 1, 7), (3, 2, 8), (3, 2, 7), (1, 1, 4)])
def test_conv1d_matches_torch_padding(kernel_size, stride, length, conv_impl):
    # (3, 2, 8) also distinguishes this from Flax 'SAME', which would pad (0, 1).
    x = RNG.normal(size=(2, length, 3)).astype(np.float32)
    layer = Conv1d(4, kernel_size, stride=stride, conv_impl=conv_impl)
    params = layer.init(KEY, x)
    p = params["params"]
    bias = RNG.normal(size=4).astype(np.float32)  # init bias is zero; make it matter
    params = {"params": {"kernel": p["kernel"], "bias": bias}}
    out = np.asarray(layer.apply(params, x))
    expected = numpy_conv1d(x, np.asarray(p["kernel"]), bias, stride)
    assert out.shape == expected.shape == (2, (length + 2 * (kernel_size // 2) - kernel_size) // stride + 1, 4)
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-5)


def numpy_conv_transpose1d(x, w, b, stride, padding):
    """torch.nn.ConvTranspose1d by definition: y[i*s - p + j] += x[i] @ w[j]."""
    batch, length, _ = x.shape
    k, _, c_out = w.shape
    t_out = (length - 1) * stride - 2 * padding + k
    y = np.zeros((batch, t_out, c_out)) + b
    for i in range(length):
        for j in range(k):
            o = i * stride - padding + j
            if 0 <= o < t_out:
                y[:, o] += x[:, i] @ w[j]
    return y


@pytest.mark.parametrize("impl", CONV_IMPLS)
@pytest.mark.parametrize("k, stride", [(5, 1), (3, 2), (4, 2)])
def test_correlate1d_flip_is_the_kernel_reversed_in_time(impl, k, stride):
    rng = np.random.default_rng(7)
    x = rng.normal(size=(2, 9, 3)).astype(np.float32)
    w = rng.normal(size=(k, 3, 4)).astype(np.float32)
    out = np.asarray(correlate1d(x, w, stride, impl, pad=k // 2, flip=True))
    np.testing.assert_allclose(out, numpy_conv1d(x, w[::-1], 0.0, stride), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("conv_impl", CONV_IMPLS)
@pytest.mark.parametrize("k, stride, padding", [(4, 2, 1), (3, 3, 0), (5, 2, 2)])  # (4, 2, 1): the U-Net's
def test_conv_transpose1d_matches_torch(conv_impl, k, stride, padding):
    x = RNG.normal(size=(2, 5, 3)).astype(np.float32)
    layer = ConvTranspose1d(4, kernel_size=k, stride=stride, padding=padding, conv_impl=conv_impl)
    params = layer.init(KEY, x)
    kernel = params["params"]["kernel"]
    assert kernel.shape == (k, 3, 4) and n_params(params) == conv(3, 4, k)
    bias = RNG.normal(size=4).astype(np.float32)
    out = np.asarray(layer.apply({"params": {"kernel": kernel, "bias": bias}}, x))
    assert out.shape == (2, 4 * stride - 2 * padding + k, 4)  # (T - 1) * s - 2p + k; 2T for the U-Net's
    np.testing.assert_allclose(
        out, numpy_conv_transpose1d(x, np.asarray(kernel), bias, stride, padding), rtol=1e-5, atol=1e-5
    )


def test_sinusoidal_embedding_matches_numpy():
    t = np.array([0.0, 1.0, 37.0, 99.5])
    dim = 16
    half = dim // 2
    freqs = np.exp(np.arange(half) * -(np.log(10000.0) / (half - 1)))
    expected = np.concatenate([np.sin(t[:, None] * freqs), np.cos(t[:, None] * freqs)], axis=-1)
    np.testing.assert_allclose(sinusoidal_embedding(jnp.asarray(t), dim), expected, rtol=1e-5, atol=1e-5)
    # Integer timesteps give the same result.
    np.testing.assert_allclose(sinusoidal_embedding(jnp.array([0, 1, 37]), dim), expected[:3], atol=1e-5)


def test_mish_matches_its_definition_and_derivative():
    x = np.concatenate([np.linspace(-30.0, 30.0, 6001), [-100.0, -88.0, 19.99, 20.0, 20.01, 88.0, 1e4]])
    softplus = np.logaddexp(x, 0.0)
    expected = x * np.tanh(softplus)
    sig = 1.0 / (1.0 + np.exp(-x))  # d softplus / dx
    expected_grad = np.tanh(softplus) + x * sig * (1.0 - np.tanh(softplus) ** 2)
    x32 = jnp.asarray(x, jnp.float32)
    np.testing.assert_allclose(mish(x32), expected, rtol=4e-6, atol=1e-30)
    grad = jax.vmap(jax.grad(mish))(x32)
    np.testing.assert_allclose(grad, expected_grad, rtol=1e-5, atol=1e-7)
    assert np.all(np.isfinite(grad))
    # bf16 in, bf16 out, rounded from the float32 value.
    xb = x32.astype(jnp.bfloat16)
    yb = mish(xb)
    assert yb.dtype == jnp.bfloat16
    np.testing.assert_array_equal(yb, mish(xb.astype(jnp.float32)).astype(jnp.bfloat16))


def test_unet_with_jax_mish_gives_the_same_output_and_gradients(small_unet, monkeypatch):
    """unet1d.mish in place of jax.nn.mish leaves the network the same function up to float32 rounding."""
    from dp_jax.models import unet1d

    model, params, sample, cond, _ = small_unet
    t = jnp.array([3, 90])

    def loss(p):
        return jnp.sum(model.apply(p, sample, t, cond) ** 2)

    ours = jax.jit(jax.value_and_grad(loss))(params)
    monkeypatch.setattr(unet1d, "mish", jax.nn.mish)
    reference = jax.jit(jax.value_and_grad(loss))(params)
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(reference), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=1e-5)


# ---------------------------------------------------------------- Transformer
def test_transformer_param_count_pusht_lowdim():
    model = TransformerDenoiser(horizon=10, n_obs_steps=2)
    shapes = jax.eval_shape(model.init, KEY, jnp.zeros((1, 10, 2)), jnp.zeros((1,)), jnp.zeros((1, 2, 20)))
    count = n_params(shapes)
    print(f"TransformerDenoiser (Push-T lowdim): {count} params")
    assert count == reference_transformer_params(2, 20, 10, 2, n_layer=8, n_emb=256)
    assert round(count / 1e6) == 9


T, TO, DA, DC = 6, 3, 3, 4


@functools.cache
def small_transformer(causal_attn=True):
    """(model, params, sample, cond, jitted apply); causal_attn only changes masks, so params are shared."""
    model = TransformerDenoiser(horizon=T, n_obs_steps=TO, n_layer=2, n_head=2, n_emb=16, causal_attn=causal_attn)
    if not causal_attn:
        return (model, *small_transformer(True)[1:4], jax.jit(model.apply, static_argnames="train"))
    rng = np.random.default_rng(0)  # its own: the same data whichever tests ran before in this process
    sample = rng.normal(size=(1, T, DA)).astype(np.float32)
    cond = rng.normal(size=(1, TO, DC)).astype(np.float32)
    params = init(model, sample, jnp.array([4]), cond)
    return model, params, sample, cond, jax.jit(model.apply, static_argnames="train")


def dependence(model, params, sample, cond, apply):
    """|d out[t] / d sample[t']| as (T, T) and |d out[t] / d cond[j]| as (T, To)."""
    t = jnp.array([4])
    js, jc = jax.jacrev(lambda s, c: apply(params, s, t, c), argnums=(0, 1))(sample, cond)
    js, jc = js[0, :, :, 0], jc[0, :, :, 0]  # (T, Da, T, Da), (T, Da, To, Dc)
    return np.abs(js).max(axis=(1, 3)), np.abs(jc).max(axis=(1, 3))


def test_transformer_output_shape_and_length_check():
    model, params, sample, cond, apply = small_transformer()
    assert apply(params, sample, jnp.array([4]), cond).shape == (1, T, DA)
    with pytest.raises(ValueError):
        model.apply(params, sample[:, :-1], jnp.array([4]), cond)


def test_transformer_is_causal():
    ds, dc = dependence(*small_transformer(causal_attn=True))
    later = np.triu(np.ones((T, T), bool), k=1)  # t' > t
    assert np.all(ds[later] == 0.0)
    assert np.all(ds[~later] > 0.0)
    # Observation j is condition token j + 1; output t may see it iff t >= j.
    unseen = np.arange(T)[:, None] < np.arange(TO)[None, :]
    assert unseen.any()
    assert np.all(dc[unseen] == 0.0)
    # Small but nonzero: at N(0, 0.02) init the obs path is a product of tiny weights.
    assert np.all(dc[~unseen] > 0.0)


def test_transformer_non_causal_sees_everything():
    # Guards the causality test: without masks the same probes are nonzero.
    ds, dc = dependence(*small_transformer(causal_attn=False))
    assert np.all(ds > 0.0) and np.all(dc > 0.0)


def test_transformer_dropout_only_in_train():
    _, params, sample, cond, apply = small_transformer()
    t = jnp.array([4])
    eval_out = apply(params, sample, t, cond)
    np.testing.assert_array_equal(eval_out, apply(params, sample, t, cond, train=False))
    a = apply(params, sample, t, cond, train=True, rngs={"dropout": jax.random.key(1, impl="rbg")})
    b = apply(params, sample, t, cond, train=True, rngs={"dropout": jax.random.key(2, impl="rbg")})
    assert not np.allclose(a, b) and not np.allclose(a, eval_out)


def test_transformer_init_statistics():
    params = small_transformer()[1]["params"]
    kernel = np.asarray(params["layer0"]["linear1"]["kernel"])  # 1024 draws
    assert abs(kernel.std() - 0.02) < 2e-3
    pos = np.concatenate([np.ravel(params["pos_emb"]), np.ravel(params["cond_pos_emb"])])  # 160 draws
    assert abs(pos.std() - 0.02) < 4e-3
    assert np.all(np.asarray(params["layer0"]["linear1"]["bias"]) == 0)
    assert np.all(np.asarray(params["ln_f"]["scale"]) == 1)


def test_weight_decay_mask():
    params = small_transformer()[1]["params"]
    mask = weight_decay_mask(params)
    assert jax.tree.structure(mask) == jax.tree.structure(params)
    flat = {jax.tree_util.keystr(p): m for p, m in jax.tree_util.tree_leaves_with_path(mask)}
    for path, decayed in flat.items():
        assert decayed == path.endswith("['kernel']"), path
    assert not flat["['pos_emb']"] and not flat["['cond_pos_emb']"]
    e = 16
    decayed_size = n_params([x for x, m in zip(jax.tree.leaves(params), jax.tree.leaves(mask)) if m])
    # input_emb, cond_obs_emb, encoder MLP, per layer 8 attention + 2 FFN matrices, head.
    assert decayed_size == DA * e + DC * e + 8 * e * e + 2 * (8 * e * e + 8 * e * e) + e * DA

    # With zero gradients adamw only decays: masked-out leaves must stay put.
    opt = optax.adamw(1.0, weight_decay=0.1, mask=weight_decay_mask)
    step = jax.jit(
        lambda p: optax.apply_updates(p, opt.update(jax.tree.map(jnp.zeros_like, p), opt.init(p), p)[0])
    )
    new = step(params)
    np.testing.assert_allclose(new["pos_emb"], params["pos_emb"])
    np.testing.assert_allclose(new["ln_f"]["scale"], params["ln_f"]["scale"])
    np.testing.assert_allclose(new["head"]["kernel"], 0.9 * params["head"]["kernel"], rtol=1e-6)


def test_transformer_norm_impls_compute_the_same_output_and_gradients():
    """dot_sums' hand-written LayerNorm gradient is autodiff's of flax's LayerNorm, dropout on, on the same
    parameters (LayerNorm's off its 1 / 0 init), up to float32 rounding."""
    model, params, sample, cond, _ = small_transformer()
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(5), len(leaves))
    params = jax.tree.unflatten(tree, [v + 0.3 * jax.random.normal(k, v.shape) for v, k in zip(leaves, keys)])
    t, rngs = jnp.array([4]), {"dropout": jax.random.key(3, impl="rbg")}

    def value_and_grad(m):
        def loss(p, x):
            return jnp.sum(jnp.sin(3 * m.apply(p, x, t, cond, train=True, rngs=rngs)))

        return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(params, sample)

    ours = value_and_grad(model.clone(norm_impl="dot_sums"))
    reference = value_and_grad(model)
    assert jax.tree.structure(ours) == jax.tree.structure(reference)
    scale = max(np.abs(np.asarray(b)).max() for b in jax.tree.leaves(reference))  # some are ~0: the key biases
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(reference), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5 * scale)
    assert np.abs(np.asarray(ours[1][0]["params"]["ln_f"]["scale"])).min() > 1e-3 * scale
    with pytest.raises(ValueError, match="norm impl 'rms'"):
        model.clone(norm_impl="rms").apply(params, sample, t, cond)
