"""Vision encoder of Diffusion Policy: a ResNet-18 per camera view, plus on-device crops.

Diffusion Policy (Chi et al.) encodes each camera view with its own ResNet-18, trained from scratch, with two
changes to the torchvision network:

* every BatchNorm is a GroupNorm with ``C // 16`` groups (BatchNorm statistics interact badly with the EMA of
  the weights used at inference time);
* the global average pool and fc are replaced by a spatial soft-argmax over 32 learned keypoints followed by a
  linear layer, which keeps *where* things are in the image rather than averaging it away.

All images are NHWC. Padding is written out explicitly to match PyTorch, so feature-map sizes equal
torchvision's for odd sizes such as 84 and 76 (``'SAME'`` would differ from PyTorch's floor arithmetic).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from dp_jax.models.unet1d import NORM_IMPLS, GroupNormAct

Dtype = Any

# torchvision initialises ResNet convs with kaiming_normal_(mode="fan_out", nonlinearity="relu").
_conv_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")

_GROUP_SIZE = 16  # channels per GroupNorm group: 64 channels -> 4 groups, 512 -> 32.

# How a convolution runs: "xla" as flax.linen.Conv (a convolution op: cuDNN on a GPU) or "im2col" (Im2colConv: the
# kernel's shifted views concatenated and one matrix product). The same parameters either way.
CONV_IMPLS = ("xla", "im2col")


def _norm(x: jax.Array, dtype: Dtype, name: str, norm_impl: str, relu: bool) -> jax.Array:
    """The GroupNorm that stands in for a BatchNorm over x's (..., C) channels, then ReLU if ``relu``
    (unet1d.GroupNormAct). norm_impl, its gradient: "flax" (autodiff of flax.linen.GroupNorm) or "dot_sums" (a
    hand-written gradient whose per-channel sums are matrix products); the same parameters either way."""
    groups, activation = x.shape[-1] // _GROUP_SIZE, "relu" if relu else "none"
    return GroupNormAct(groups, 1e-5, activation, dtype, norm_impl, name=name)(x)


class Im2colConv(nn.Module):
    """A square convolution as one matrix product: flax.linen.Conv's computation and parameters ("kernel"
    (k, k, C_in, features) float32, and "bias" (features,) when ``use_bias``), with symmetric ``padding``.

    The k*k shifted, strided views of the padded input are concatenated along channels, (B, H', W', k*k*C_in),
    and multiplied by the kernel reshaped to (k*k*C_in, features). No convolution op is left, only slices, a
    concatenation and a dot, which XLA's GPU command buffers take; a cuDNN convolution splits them, so the
    batch-1 ResNets launch kernel by kernel (benchmarks/NOTES.md, session 40).

    Args:
      x: (B, H, W, C_in).

    Returns:
      (B, H', W', features), H' = (H + 2 * padding - kernel) // stride + 1, likewise W'.
    """

    features: int
    kernel: int
    stride: int = 1
    padding: int = 0
    use_bias: bool = False
    kernel_init: Callable = nn.initializers.lecun_normal()  # flax.linen.Conv's defaults
    bias_init: Callable = nn.initializers.zeros_init()
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k, s, p = self.kernel, self.stride, self.padding
        kernel = self.param("kernel", self.kernel_init, (k, k, x.shape[-1], self.features))
        x = jnp.pad(x.astype(self.dtype), ((0, 0), (p, p), (p, p), (0, 0)))
        out_h, out_w = (x.shape[1] - k) // s + 1, (x.shape[2] - k) // s + 1
        views = [
            x[:, i : i + s * (out_h - 1) + 1 : s, j : j + s * (out_w - 1) + 1 : s, :]
            for i in range(k)
            for j in range(k)
        ]  # (i, j, channel) order, as the kernel's reshape below
        patches = (views[0] if k == 1 else jnp.concatenate(views, axis=-1)).reshape(-1, k * k * x.shape[-1])
        # Kept out of the dot's fusion: XLA's Triton GEMM tiling aborts on these strided slices fused into a dot
        # (a failed check, benchmarks/NOTES.md, session 40); apart, they are one concatenation kernel.
        patches = jax.lax.optimization_barrier(patches)
        y = patches @ kernel.astype(self.dtype).reshape(-1, self.features)
        y = y.reshape(x.shape[0], out_h, out_w, self.features)
        if self.use_bias:
            y = y + self.param("bias", self.bias_init, (self.features,)).astype(self.dtype)
        return y


def _conv(
    features: int, kernel: int, stride: int, padding: int, dtype: Dtype, name: str, impl: str = "xla"
) -> nn.Module:
    """Bias-free square conv with PyTorch-style symmetric padding, run as ``impl`` (CONV_IMPLS)."""
    if impl == "im2col":
        return Im2colConv(features, kernel, stride, padding, kernel_init=_conv_init, dtype=dtype, name=name)
    return nn.Conv(
        features,
        (kernel, kernel),
        strides=(stride, stride),
        padding=((padding, padding), (padding, padding)),
        use_bias=False,
        kernel_init=_conv_init,
        dtype=dtype,
        name=name,
    )


class BasicBlock(nn.Module):
    """ResNet BasicBlock: conv3x3(stride)-norm-relu-conv3x3-norm, plus shortcut, relu after the add.

    The shortcut is a 1x1 conv (stride ``stride``) + norm whenever the block changes the stride or the channel
    count, and the identity otherwise.

    Args:
      x: (B, H, W, C_in).

    Returns:
      (B, H', W', features) with H' = floor((H - 1) / stride) + 1, likewise W'.
    """

    features: int
    stride: int = 1
    dtype: Dtype = jnp.float32
    norm_impl: str = "flax"  # see _norm
    conv_impl: str = "xla"  # see CONV_IMPLS

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        residual = x
        y = _conv(self.features, 3, self.stride, 1, self.dtype, "conv1", self.conv_impl)(x)
        y = _norm(y, self.dtype, "norm1", self.norm_impl, relu=True)
        y = _conv(self.features, 3, 1, 1, self.dtype, "conv2", self.conv_impl)(y)
        y = _norm(y, self.dtype, "norm2", self.norm_impl, relu=False)
        if self.stride != 1 or x.shape[-1] != self.features:
            residual = _conv(self.features, 1, self.stride, 0, self.dtype, "downsample_conv", self.conv_impl)(x)
            residual = _norm(residual, self.dtype, "downsample_norm", self.norm_impl, relu=False)
        return nn.relu(y + residual)


def spatial_soft_argmax(features: jax.Array) -> jax.Array:
    """Expected image coordinates of each channel's softmax over positions (temperature 1).

    Each channel is softmaxed over all H*W positions, and the result is used to average a fixed mesh whose x
    runs over linspace(-1, 1, W) along the width and y over linspace(-1, 1, H) along the height (as in
    robomimic's SpatialSoftmax).

    Args:
      features: (B, H, W, K) keypoint logits.

    Returns:
      (B, K, 2) float32 keypoints, last axis (x, y).
    """
    b, h, w, k = features.shape
    # The softmax and the sums run in float32 even under a bfloat16 compute dtype: the attention is spread
    # over H*W positions and the coordinates are small differences, both of which bfloat16 would blur.
    logits = features.astype(jnp.float32).reshape(b, h * w, k)
    attention = jax.nn.softmax(logits, axis=1)  # (B, H*W, K)
    pos_x, pos_y = jnp.meshgrid(jnp.linspace(-1.0, 1.0, w), jnp.linspace(-1.0, 1.0, h))  # each (H, W)
    mesh = jnp.stack([pos_x.reshape(-1), pos_y.reshape(-1)], axis=-1)  # (H*W, 2)
    return jnp.einsum("bpk,pc->bkc", attention, mesh)


class SpatialSoftmax(nn.Module):
    """1x1 conv to ``num_keypoints`` logit maps, then :func:`spatial_soft_argmax`.

    Args:
      features: (B, H, W, C).

    Returns:
      (B, num_keypoints, 2) float32 keypoints, last axis (x, y) in [-1, 1].
    """

    num_keypoints: int = 32
    dtype: Dtype = jnp.float32
    conv_impl: str = "xla"  # see CONV_IMPLS

    @nn.compact
    def __call__(self, features: jax.Array) -> jax.Array:
        if self.conv_impl == "im2col":
            conv = Im2colConv(self.num_keypoints, 1, use_bias=True, dtype=self.dtype, name="keypoint_conv")
        else:
            conv = nn.Conv(self.num_keypoints, (1, 1), dtype=self.dtype, name="keypoint_conv")
        logits = conv(features)
        return spatial_soft_argmax(logits)


class ResNet18Encoder(nn.Module):
    """ResNet-18 trunk with GroupNorm and a SpatialSoftmax head: one camera view -> one feature vector.

    The feature maps after the stem, the max pool and each of the four stages are sown into the
    ``"intermediates"`` collection (``stem``, ``maxpool``, ``layer1`` .. ``layer4``) for inspection; pass
    ``mutable=["intermediates"]`` to ``apply`` to get them.

    Args:
      images: (B, H, W, 3) float in [-1, 1].

    Returns:
      (B, feature_dim) features in ``dtype``.
    """

    num_keypoints: int = 32
    feature_dim: int = 64
    dtype: Dtype = jnp.float32
    norm_impl: str = "flax"  # GroupNorm's gradient: "flax" or "dot_sums" (see _norm)
    conv_impl: str = "xla"  # how its convolutions run: "xla" or "im2col" (see CONV_IMPLS)

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        if self.norm_impl not in NORM_IMPLS:
            raise ValueError(f"norm impl {self.norm_impl!r}: expected one of {', '.join(NORM_IMPLS)}")
        if self.conv_impl not in CONV_IMPLS:
            raise ValueError(f"conv impl {self.conv_impl!r}: expected one of {', '.join(CONV_IMPLS)}")
        x = images.astype(self.dtype)
        x = _conv(64, 7, 2, 3, self.dtype, "stem_conv", self.conv_impl)(x)
        x = _norm(x, self.dtype, "stem_norm", self.norm_impl, relu=True)
        self.sow("intermediates", "stem", x)
        # flax pads max_pool with -inf, the same as PyTorch's MaxPool2d(3, 2, padding=1).
        x = nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
        self.sow("intermediates", "maxpool", x)
        for stage, (features, stride) in enumerate(((64, 1), (128, 2), (256, 2), (512, 2)), start=1):
            impls = self.norm_impl, self.conv_impl
            x = BasicBlock(features, stride, self.dtype, *impls, name=f"layer{stage}_block1")(x)
            x = BasicBlock(features, 1, self.dtype, *impls, name=f"layer{stage}_block2")(x)
            self.sow("intermediates", f"layer{stage}", x)
        keypoints = SpatialSoftmax(self.num_keypoints, self.dtype, self.conv_impl, name="spatial_softmax")(x)
        flat = keypoints.reshape(keypoints.shape[0], -1)  # (B, 2K), ordered x0, y0, x1, y1, ...
        return nn.Dense(self.feature_dim, dtype=self.dtype, name="out")(flat)


def random_crop(key: jax.Array, images: jax.Array, height: int, width: int) -> jax.Array:
    """Crop each image at its own uniformly random offset (training-time augmentation); jit-able.

    Args:
      key: PRNG key. The same key gives the same crops.
      images: (B, H, W, C) with H >= height and W >= width.
      height, width: static crop size.

    Returns:
      (B, height, width, C); image i is images[i, top_i:top_i + height, left_i:left_i + width] with
      top_i uniform in [0, H - height] and left_i uniform in [0, W - width], independent across i.
    """
    b, h, w, c = images.shape
    if height > h or width > w:
        raise ValueError(f"crop {height}x{width} is larger than the images, {h}x{w}")
    key_top, key_left = jax.random.split(key)
    tops = jax.random.randint(key_top, (b,), 0, h - height + 1)
    lefts = jax.random.randint(key_left, (b,), 0, w - width + 1)

    def crop_one(image: jax.Array, top: jax.Array, left: jax.Array) -> jax.Array:
        return jax.lax.dynamic_slice(image, (top, left, 0), (height, width, c))

    return jax.vmap(crop_one)(images, tops, lefts)


def center_offsets(image_size: tuple[int, int], crop_size: tuple[int, int]) -> tuple[int, int]:
    """(top, left) of a center crop, with torchvision CenterCrop's rounding.

    torchvision computes ``int(round((H - h) / 2.0))``. Python's ``round`` rounds halves to even, so this equals
    ``(H - h) // 2`` when H - h is even (96 -> 84: 6, 84 -> 76: 4) but not always when it is odd: a margin of 1
    gives 0, of 3 gives 2, of 5 gives 2. Matching it keeps evaluation crops pixel-identical to the reference.
    """
    (h, w), (ch, cw) = image_size, crop_size
    return round((h - ch) / 2.0), round((w - cw) / 2.0)


def center_crop(images: jax.Array, height: int, width: int) -> jax.Array:
    """Crop every image at the center (evaluation-time counterpart of :func:`random_crop`); jit-able.

    Args:
      images: (B, H, W, C) with H >= height and W >= width.
      height, width: static crop size.

    Returns:
      (B, height, width, C), offset given by :func:`center_offsets`.
    """
    _, h, w, _ = images.shape
    if height > h or width > w:
        raise ValueError(f"crop {height}x{width} is larger than the images, {h}x{w}")
    top, left = center_offsets((h, w), (height, width))
    return images[:, top : top + height, left : left + width, :]
