"""Tests for dp_jax.models.vision: the ResNet-18 encoder, its SpatialSoftmax head and the image crops."""

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import pusht
from dp_jax.models.unet1d import GroupNormAct, group_norm_act, mish
from dp_jax.models.vision import (
    Im2colConv,
    ResNet18Encoder,
    center_crop,
    center_offsets,
    random_crop,
    spatial_soft_argmax,
)
from dp_jax.policy import DiffusionPolicy

KEY = jax.random.PRNGKey(0)
STAGES = ((64, 1), (128, 2), (256, 2), (512, 2))  # (channels, stride) of torchvision's ResNet-18 stages


def _count(tree) -> int:
    return sum(math.prod(leaf.shape) for leaf in jax.tree.leaves(tree))


def _out_size(size: int, kernel: int, stride: int, padding: int) -> int:
    """PyTorch's Conv2d / MaxPool2d output size."""
    return (size + 2 * padding - kernel) // stride + 1


@pytest.fixture(scope="module")
def model():
    return ResNet18Encoder()


@pytest.fixture(scope="module")
def params(model):
    # The params do not depend on the image size (SpatialSoftmax has no per-position weights), so one
    # initialisation serves both the 84x84 and the 76x76 checks.
    return model.init(jax.random.PRNGKey(0), jnp.zeros((1, 76, 76, 3)))


def test_param_count_matches_resnet18_formula(model):
    def conv(k, c_in, c_out):
        return k * k * c_in * c_out

    def norm(c):  # affine GroupNorm: a scale and a bias per channel, the same as BatchNorm's affine params
        return 2 * c

    trunk = conv(7, 3, 64) + norm(64)
    c_in = 64
    for c, stride in STAGES:
        for block in range(2):
            block_in = c_in if block == 0 else c
            trunk += conv(3, block_in, c) + norm(c) + conv(3, c, c) + norm(c)
            if block == 0 and (stride != 1 or c_in != c):
                trunk += conv(1, c_in, c) + norm(c)
        c_in = c
    head = (512 * 32 + 32) + (64 * 64 + 64)  # 1x1 keypoint conv with bias, then Dense(64 -> 64)
    assert trunk == 11_176_512  # torchvision resnet18 without fc

    shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0), jnp.zeros((1, 84, 84, 3)))
    assert _count(shapes["params"]) == trunk + head == 11_197_088
    assert set(shapes) == {"params"}  # no BatchNorm statistics left anywhere


@pytest.mark.parametrize("size, final", [(84, 3), (76, 3)])
def test_output_and_feature_map_sizes_match_torchvision(model, params, size, final):
    images = jax.random.uniform(jax.random.PRNGKey(1), (2, size, size, 3), minval=-1.0, maxval=1.0)
    out, state = model.apply(params, images, mutable=["intermediates"])
    assert out.shape == (2, 64)
    assert np.all(np.isfinite(out))

    inter = {name: value[0].shape for name, value in state["intermediates"].items()}
    s = _out_size(size, 7, 2, 3)
    assert inter["stem"] == (2, s, s, 64)
    s = _out_size(s, 3, 2, 1)
    assert inter["maxpool"] == (2, s, s, 64)
    for stage, (c, stride) in enumerate(STAGES, start=1):
        s = _out_size(s, 3, stride, 1)
        assert inter[f"layer{stage}"] == (2, s, s, c)
    assert s == final


def test_stem_pads_like_pytorch(model, params):
    """Stem conv and max pool pad symmetrically, as PyTorch does.

    For 84x84, 'SAME' padding gives the same feature-map sizes but pads stride-2 layers unevenly ((2, 3) for
    the 7x7 conv, (0, 1) for the pool), so the values are checked against a numpy reference.
    """
    captured = {}

    def record(next_fun, args, kwargs, context):
        out = next_fun(*args, **kwargs)
        if isinstance(context.module, nn.Conv) and context.module.name == "stem_conv":
            captured["conv_in"], captured["conv_out"] = np.asarray(args[0]), np.asarray(out)
        return out

    images = jax.random.uniform(jax.random.PRNGKey(10), (1, 84, 84, 3), minval=-1.0, maxval=1.0)
    with nn.intercept_methods(record):
        _, state = model.apply(params, images, mutable=["intermediates"])

    kernel = np.asarray(params["params"]["stem_conv"]["kernel"])  # (7, 7, 3, 64)
    x = np.pad(captured["conv_in"], ((0, 0), (3, 3), (3, 3), (0, 0)))
    n = _out_size(84, 7, 2, 3)
    want = sum(x[:, i : i + 2 * n : 2, j : j + 2 * n : 2, :] @ kernel[i, j] for i in range(7) for j in range(7))
    np.testing.assert_allclose(captured["conv_out"], want, atol=1e-4)

    stem = np.asarray(state["intermediates"]["stem"][0])
    x = np.pad(stem, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-np.inf)
    n = _out_size(stem.shape[1], 3, 2, 1)
    want = np.max([x[:, i : i + 2 * n : 2, j : j + 2 * n : 2, :] for i in range(3) for j in range(3)], axis=0)
    np.testing.assert_array_equal(state["intermediates"]["maxpool"][0], want)


def _numpy_spatial_soft_argmax(features: np.ndarray) -> np.ndarray:
    """Loop-based reference: per image and keypoint, softmax over positions, then expected (x, y)."""
    b, h, w, k = features.shape
    xs, ys = np.linspace(-1, 1, w), np.linspace(-1, 1, h)
    out = np.zeros((b, k, 2))
    for i in range(b):
        for j in range(k):
            logits = features[i, :, :, j].astype(np.float64)
            p = np.exp(logits - logits.max())
            p /= p.sum()
            out[i, j] = [(p * xs[None, :]).sum(), (p * ys[:, None]).sum()]
    return out


def test_spatial_soft_argmax_matches_numpy():
    # Non-square map, so swapping x and y or H and W would show.
    features = 3.0 * jax.random.normal(jax.random.PRNGKey(2), (3, 5, 7, 4))
    got = spatial_soft_argmax(features)
    assert got.shape == (3, 4, 2)
    np.testing.assert_allclose(got, _numpy_spatial_soft_argmax(np.asarray(features)), atol=1e-5)


def test_spatial_soft_argmax_peak_returns_its_coordinates():
    h, w = 5, 7
    peaks = [(0, 0), (4, 6), (1, 5), (3, 2)]  # (row, col) per keypoint
    features = np.zeros((1, h, w, len(peaks)), np.float32)
    for k, (r, c) in enumerate(peaks):
        features[0, r, c, k] = 100.0  # softmax of this map is one-hot to float32 precision
    got = np.asarray(spatial_soft_argmax(jnp.asarray(features)))[0]
    want = [(np.linspace(-1, 1, w)[c], np.linspace(-1, 1, h)[r]) for r, c in peaks]
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_group_norms_use_channels_over_16_groups(model, params):
    calls = []

    def record(next_fun, args, kwargs, context):
        out = next_fun(*args, **kwargs)
        if isinstance(context.module, GroupNormAct):
            m = context.module
            calls.append((m.num_groups, m.epsilon, m.activation, out))
        return out

    images = jax.random.uniform(jax.random.PRNGKey(3), (2, 84, 84, 3), minval=-1.0, maxval=1.0)
    with nn.intercept_methods(record):
        model.apply(params, images)

    assert len(calls) == 1 + 2 * 8 + 3  # stem, two per block, three downsample shortcuts
    assert {out.shape[-1] for *_, out in calls} == {64, 128, 256, 512}
    assert [a for _, _, a, _ in calls].count("relu") == 1 + 8  # the stem's and each block's first
    for groups, eps, activation, out in calls:
        c = out.shape[-1]
        assert groups == c // 16 and eps == 1e-5
        if activation == "relu":
            continue
        # At init (scale 1, bias 0) every run of 16 channels is normalised on its own; with larger groups a
        # 16-channel slice would not have zero mean and unit variance.
        grouped = np.asarray(out).reshape(out.shape[0], -1, c // 16, 16)
        np.testing.assert_allclose(grouped.mean(axis=(1, 3)), 0.0, atol=1e-4)
        np.testing.assert_allclose(grouped.var(axis=(1, 3)), 1.0, atol=1e-2)


@pytest.mark.parametrize("activation", ["relu", "none"])
def test_group_norm_act_gradient_is_autodiffs_of_flax_group_norm_on_images(activation):
    """group_norm_act's hand-written gradient on (B, H, W, C) against autodiff of nn.GroupNorm then the activation,
    with the scale and bias off their init."""
    x = 2.0 * jax.random.normal(jax.random.PRNGKey(0), (3, 5, 7, 32)) + 0.5
    g = jax.random.normal(jax.random.PRNGKey(1), x.shape)
    norm = nn.GroupNorm(num_groups=2, epsilon=1e-5)
    params = jax.tree.map(lambda v: v + 0.3 * jax.random.normal(jax.random.PRNGKey(2), v.shape), norm.init(KEY, x))
    act = {"relu": nn.relu, "none": lambda v: v}[activation]
    want, pullback = jax.vjp(lambda p, h: act(norm.apply(p, h)), params, x)
    scale, bias = params["params"]["scale"], params["params"]["bias"]
    got, ours = jax.vjp(lambda s, b, h: group_norm_act(h, s, b, 2, 1e-5, activation), scale, bias, x)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    (want_p, want_x), (got_s, got_b, got_x) = pullback(g), ours(g)
    np.testing.assert_allclose(got_s, want_p["params"]["scale"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(got_b, want_p["params"]["bias"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(got_x, want_x, rtol=1e-4, atol=1e-5)
    if activation == "relu":
        assert 0.2 < float(jnp.mean(got == 0)) < 0.8  # the mask matters


@pytest.mark.parametrize("shape, activation", [((3, 5, 7, 32), "relu"), ((4, 16, 32), "mish")])
def test_group_norm_act_inference_forward_and_autodiff_gradient_are_flax_group_norms(shape, activation):
    """Undifferentiated, group_norm_act takes both sums of its statistics as one stacked reduction; its output
    equals nn.GroupNorm's (then the activation) to float32 rounding. With gradient="flax" its value and
    gradient under differentiation are autodiff's of nn.GroupNorm, bit for bit."""
    x = 2.0 * jax.random.normal(jax.random.PRNGKey(0), shape) + 0.5
    g = jax.random.normal(jax.random.PRNGKey(1), x.shape)
    norm = nn.GroupNorm(num_groups=2, epsilon=1e-5)
    params = jax.tree.map(lambda v: v + 0.3 * jax.random.normal(jax.random.PRNGKey(2), v.shape), norm.init(KEY, x))
    act = {"relu": nn.relu, "mish": mish}[activation]
    want, pullback = jax.vjp(lambda p, h: act(norm.apply(p, h)), params, x)
    scale, bias = params["params"]["scale"], params["params"]["bias"]
    for gradient in ("flax", "dot_sums"):
        inference = jax.jit(group_norm_act, static_argnums=(3, 4, 5, 6))(
            x, scale, bias, 2, 1e-5, activation, gradient
        )
        np.testing.assert_allclose(inference, want, rtol=1e-5, atol=1e-5)
    got, ours = jax.vjp(lambda s, b, h: group_norm_act(h, s, b, 2, 1e-5, activation, "flax"), scale, bias, x)
    (want_p, want_x), (got_s, got_b, got_x) = pullback(g), ours(g)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(got_s, want_p["params"]["scale"])
    np.testing.assert_array_equal(got_b, want_p["params"]["bias"])
    np.testing.assert_array_equal(got_x, want_x)
    with pytest.raises(ValueError, match="gradient 'bogus'"):
        GroupNormAct(2, gradient="bogus").init(KEY, x)


def test_encoder_norm_impls_share_parameters_and_gradients():
    """ResNet18Encoder(norm_impl="dot_sums") on flax's parameters: the same features and parameter gradients
    (GroupNorms off their 1 / 0 init), and an unknown impl refused by name."""
    images = jax.random.uniform(jax.random.PRNGKey(3), (2, 32, 32, 3), minval=-1, maxval=1)
    params = ResNet18Encoder().init(KEY, images)
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(4), len(leaves))
    params = jax.tree.unflatten(tree, [v + 0.2 * jax.random.normal(k, v.shape) if v.ndim == 1 else v
                                       for v, k in zip(leaves, keys)])  # fmt: skip

    def value_and_grad(model):
        return jax.jit(jax.value_and_grad(lambda p: jnp.sum(jnp.sin(model.apply(p, images)))))(params)

    ours, reference = value_and_grad(ResNet18Encoder(norm_impl="dot_sums")), value_and_grad(ResNet18Encoder())
    assert jax.tree.structure(ours) == jax.tree.structure(reference)
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(reference), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3, atol=1e-4 * np.abs(b).max())
    with pytest.raises(ValueError, match="norm impl 'batch'"):
        ResNet18Encoder(norm_impl="batch").init(KEY, images)
    config = pusht.get_config("smoke")
    config.policy.encoder_norm_impl = "batch"
    with pytest.raises(
        ValueError, match="config.policy.encoder_norm_impl='batch': expected one of flax, dot_sums"
    ):
        DiffusionPolicy.from_config(config, {}, 2)


@pytest.mark.parametrize(
    "kernel, stride, padding, use_bias, size",
    [(7, 2, 3, False, 84), (3, 1, 1, False, 11), (3, 2, 1, False, 11), (1, 2, 0, False, 11), (1, 1, 0, True, 6)],
)
def test_im2col_conv_is_flax_conv_on_the_same_parameters(kernel, stride, padding, use_bias, size):
    """Im2colConv against flax.linen.Conv with PyTorch-style padding: the same parameter tree and init, the same
    outputs, and the same gradients for the input and the parameters (float32, odd sizes and stride 2 too)."""
    x = jax.random.normal(jax.random.PRNGKey(5), (2, size, size, 5))
    pads = ((padding, padding), (padding, padding))
    reference = nn.Conv(4, (kernel, kernel), (stride, stride), pads, use_bias=use_bias)
    ours = Im2colConv(4, kernel, stride, padding, use_bias)
    params, theirs = reference.init(KEY, x), ours.init(KEY, x)
    assert jax.tree.structure(theirs) == jax.tree.structure(params)
    for a, b in zip(jax.tree.leaves(theirs), jax.tree.leaves(params), strict=True):
        np.testing.assert_array_equal(a, b)
    if use_bias:
        params = {"params": {**params["params"], "bias": jnp.arange(4.0)}}
    want, got = reference.apply(params, x), ours.apply(params, x)
    side = _out_size(size, kernel, stride, padding)
    assert got.shape == want.shape == (2, side, side, 4)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    grad = lambda m: jax.grad(lambda p, x: jnp.sum(jnp.sin(m.apply(p, x))), argnums=(0, 1))(params, x)
    for a, b in zip(jax.tree.leaves(grad(ours)), jax.tree.leaves(grad(reference)), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * np.abs(b).max())


def test_encoder_conv_impls_share_parameters_and_features():
    """ResNet18Encoder(conv_impl="im2col"): flax's parameters from the same key, the same features on them, and
    an unknown impl refused by name (the module's and the config's)."""
    images = jax.random.uniform(jax.random.PRNGKey(6), (2, 84, 84, 3), minval=-1, maxval=1)
    params = ResNet18Encoder().init(KEY, images)
    theirs = ResNet18Encoder(conv_impl="im2col").init(KEY, images)
    assert jax.tree.structure(theirs) == jax.tree.structure(params)
    for a, b in zip(jax.tree.leaves(theirs), jax.tree.leaves(params), strict=True):
        np.testing.assert_array_equal(a, b)
    want = ResNet18Encoder().apply(params, images)
    np.testing.assert_allclose(ResNet18Encoder(conv_impl="im2col").apply(params, images), want, atol=1e-5)
    with pytest.raises(ValueError, match="conv impl 'fft'"):
        ResNet18Encoder(conv_impl="fft").init(KEY, images)
    config = pusht.get_config("smoke")
    config.policy.encoder_conv_impl = "fft"
    with pytest.raises(ValueError, match="config.policy.encoder_conv_impl='fft': expected one of xla, im2col"):
        DiffusionPolicy.from_config(config, {}, 2)


def test_bfloat16_compute_keeps_float32_params():
    model = ResNet18Encoder(dtype=jnp.bfloat16)
    images = jnp.zeros((2, 84, 84, 3))
    shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0), images)
    assert {leaf.dtype for leaf in jax.tree.leaves(shapes)} == {jnp.dtype(jnp.float32)}
    out = jax.eval_shape(model.apply, shapes, images)
    assert out.shape == (2, 64) and out.dtype == jnp.bfloat16


def _find_offset(image: np.ndarray, crop: np.ndarray) -> list[tuple[int, int]]:
    h, w = crop.shape[:2]
    return [
        (t, l)
        for t in range(image.shape[0] - h + 1)
        for l in range(image.shape[1] - w + 1)
        if np.array_equal(image[t : t + h, l : l + w], crop)
    ]


_jit_random_crop = jax.jit(random_crop, static_argnums=(2, 3))


def test_random_crop_slices_its_own_image_at_independent_offsets():
    images = np.asarray(jax.random.normal(jax.random.PRNGKey(4), (16, 12, 13, 3)))
    crops = np.asarray(_jit_random_crop(jax.random.PRNGKey(5), jnp.asarray(images), 8, 9))
    assert crops.shape == (16, 8, 9, 3)
    offsets = []
    for image, crop in zip(images, crops):
        found = _find_offset(image, crop)  # searches only valid offsets of this very image
        assert len(found) == 1
        offsets.append(found[0])
    # 25 possible offsets, 16 draws: all alike or few distinct would mean one offset for the whole batch.
    assert len(set(offsets)) >= 6
    assert len({t for t, _ in offsets}) > 1 and len({l for _, l in offsets}) > 1


def test_random_crop_is_deterministic_per_key():
    images = jax.random.normal(jax.random.PRNGKey(6), (16, 12, 12, 3))
    a = _jit_random_crop(jax.random.PRNGKey(7), images, 8, 8)
    b = _jit_random_crop(jax.random.PRNGKey(7), images, 8, 8)
    c = _jit_random_crop(jax.random.PRNGKey(8), images, 8, 8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_random_crop_reaches_every_offset():
    # Pixels encode their own (row, col), so a crop's top-left pixel is its offset.
    h, w, ch, cw = 9, 10, 6, 6
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    image = np.stack([rows, cols], axis=-1).astype(np.float32)
    images = jnp.asarray(np.broadcast_to(image, (512, h, w, 2)))
    crops = np.asarray(_jit_random_crop(jax.random.PRNGKey(9), images, ch, cw))
    seen = {(int(t), int(l)) for t, l in crops[:, 0, 0]}
    # Both ends included: an off-by-one in the offset range would miss the last row or column.
    assert seen == {(t, l) for t in range(h - ch + 1) for l in range(w - cw + 1)}


@pytest.mark.parametrize(
    "image_size, crop_size, offsets",
    [
        ((96, 96), (84, 84), (6, 6)),  # Push-T
        ((84, 84), (76, 76), (4, 4)),  # robomimic
        # Odd margins, where Python's round-half-to-even matters: round(1.5) = 2 and round(3.5) = 4 differ from
        # floor; round(0.5) = 0 and round(2.5) = 2 differ from rounding halves up.
        ((7, 8), (4, 7), (2, 0)),  # margins 3, 1
        ((9, 10), (4, 3), (2, 4)),  # margins 5, 7
    ],
)
def test_center_crop_offsets_follow_torchvision(image_size, crop_size, offsets):
    assert center_offsets(image_size, crop_size) == offsets
    h, w = image_size
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    images = jnp.asarray(np.stack([rows, cols], axis=-1)[None].repeat(2, axis=0), jnp.float32)
    crops = jax.jit(center_crop, static_argnums=(1, 2))(images, *crop_size)
    t, l = offsets
    np.testing.assert_array_equal(crops, images[:, t : t + crop_size[0], l : l + crop_size[1]])
