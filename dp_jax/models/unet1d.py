"""Conditional 1-D temporal U-Net denoiser (the CNN backbone of Diffusion Policy).

Layout is channels-last throughout: sequences are (B, T, C), where PyTorch's
reference uses (B, C, T). Convolutions pad explicitly with ``k // 2`` zeros on
both sides so output lengths and values match ``torch.nn.Conv1d(padding=k//2)``
(Flax's ``'SAME'`` pads asymmetrically for strided convs and would not).

Parameters are always float32 (Flax's default ``param_dtype``); ``dtype`` only
sets the compute dtype, so the same checkpoint can be run in bfloat16. An exported
policy may hold int8 convolution kernels instead, each with a float32 scale per
output channel beside it (``kernel_scale``); the convolution then multiplies its
output by that scale.
"""

import functools
from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any

# torch.nn.Conv1d / nn.Linear / nn.ConvTranspose1d draw weights from
# kaiming_uniform(a=sqrt(5)) = U(+-1/sqrt(fan_in)), i.e. variance 1/(3 fan_in).
# Matching it keeps the reference's training dynamics. Biases start at zero.
torch_kernel_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def sinusoidal_embedding(t: jax.Array, dim: int) -> jax.Array:
    """Transformer-style sinusoidal embedding of diffusion timesteps.

    Args:
      t: (B,) integer or float timesteps.
      dim: embedding size (even).
    Returns:
      (B, dim) float32 array, ``concat(sin(t * f), cos(t * f))`` with
      ``f_i = exp(-i * log(10000) / (dim/2 - 1))``.
    """
    half = dim // 2
    freqs = jnp.exp(jnp.arange(half, dtype=jnp.float32) * -(jnp.log(10000.0) / (half - 1)))
    args = jnp.asarray(t, jnp.float32)[:, None] * freqs[None, :]
    return jnp.concatenate([jnp.sin(args), jnp.cos(args)], axis=-1)


@jax.custom_jvp
def mish(x: jax.Array) -> jax.Array:
    """Mish, x * tanh(softplus(x)), elementwise, in x's dtype (computed in float32), with one exp per element.

    tanh(log(1 + e)) = n / (n + 2) with e = exp(x), n = e (e + 2); e is taken at min(x, 20), where n / (n + 2)
    is already 1 in float32, so e**2 cannot overflow. jax.nn.mish needs exp, log1p and tanh, and autodiff of it
    adds a sigmoid; here the derivative is t + x * 4 e (e + 1) / (n + 2)**2 (t = n / (n + 2)), from the same e.
    """
    return mish_and_derivative(x)[0]


def mish_and_derivative(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(mish(x), d mish / dx), both in x's dtype."""
    x32 = x.astype(jnp.float32)
    e = jnp.exp(jnp.minimum(x32, 20.0))
    n = e * (e + 2.0)
    r = 1.0 / (n + 2.0)
    t = n * r
    return (x32 * t).astype(x.dtype), (t + x32 * (4.0 * e * (e + 1.0)) * (r * r)).astype(x.dtype)


@mish.defjvp
def _mish_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    y, dy_dx = mish_and_derivative(x)
    return y, dy_dx * dx


def _scale_and_bias(module: nn.Module, y: jax.Array, bias: jax.Array) -> jax.Array:
    """y (B, T, C_out) times the float32 scale stored beside an int8 kernel (``int8_conv_kernels``), if any, plus
    bias."""
    if module.has_variable("params", "kernel_scale"):
        y = y * module.get_variable("params", "kernel_scale").astype(y.dtype)
    return y + bias


def int8_conv_kernels(denoiser_params: dict) -> dict:
    """The U-Net params with every (k, C_in, C_out) convolution kernel as int8 and its scale beside it.

    Symmetric, per output channel: scale = max |w| over (k, C_in) / 127 (float32, shape (C_out,)), kernel =
    round(w / scale) in [-127, 127], stored under 'kernel_scale' next to 'kernel'; so |kernel * scale - w| <=
    scale / 2. `Conv1d` and `ConvTranspose1d` multiply their output by the scale. Returns a new tree.
    """
    out = {}
    for name, value in denoiser_params.items():
        if isinstance(value, dict):
            out[name] = int8_conv_kernels(value)
        elif name == "kernel" and value.ndim == 3:
            w = jnp.asarray(value, jnp.float32)
            scale = jnp.maximum(jnp.max(jnp.abs(w), axis=(0, 1)), jnp.finfo(jnp.float32).tiny) / 127
            out["kernel"] = jnp.clip(jnp.round(w / scale), -127, 127).astype(jnp.int8)
            out["kernel_scale"] = scale
        else:
            out[name] = value
    return out


CONV_IMPLS = ("im2col", "shift_add")


def tap_products(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """x (B, T, C_in) times each tap of kernel (k, C_in, C_out) -> (k, B, T, C_out), as one GEMM batched over the
    taps, which reads the kernel in its stored layout (a (C_in, k*C_out) matrix would be a transposed copy)."""
    k = kernel.shape[0]
    return jnp.einsum("kbtc,kco->kbto", jnp.broadcast_to(x, (k, *x.shape)), kernel)


def correlate1d(
    x: jax.Array, kernel: jax.Array, stride: int = 1, impl: str = "im2col", pad: int = 0, flip: bool = False
) -> jax.Array:
    """1-D cross-correlation of x zero-padded by ``pad`` on both ends of T, as one matrix product.

    x: (B, T, C_in), kernel: (k, C_in, C_out) -> (B, (T + 2*pad - k) // stride + 1, C_out);
    y[t] = sum_j xp[t*s + j] @ w[j] with xp the padded x. One GEMM instead of a convolution call: on short sequences
    (T <= 16 here) XLA's convolution path is much slower (3.9x on a 2-core CPU for the smoke U-Net step; see
    benchmarks/NOTES.md). impl "im2col": the k shifted views of xp side by side (B, T', k*C_in) times the stacked
    kernel; "shift_add": x times each tap (`tap_products`), then each tap's output padded, shifted by j and summed.
    The same sums in another order: "shift_add" moves the padding and shifting from the GEMM's input (a kernel of
    their own on a GPU) to its output, where XLA fuses them into one elementwise pass.
    flip: correlate with the kernel flipped in time (w[k-1-j] in place of w[j]) by pairing tap j with the view
    shifted by k-1-j, so no flipped copy of the kernel is made (inside a sampler loop it would be made at every
    step: benchmarks/NOTES.md, session 37).
    """
    if impl not in CONV_IMPLS:
        raise ValueError(f"conv impl {impl!r}: expected one of {', '.join(CONV_IMPLS)}")
    k, c_out = kernel.shape[0], kernel.shape[-1]
    t_out = (x.shape[1] + 2 * pad - k) // stride + 1
    span = stride * (t_out - 1) + 1  # padded positions from the first to the last one a tap reads
    edges = ((0, 0), (pad, pad), (0, 0))
    shifts = range(k - 1, -1, -1) if flip else range(k)  # the view that tap j multiplies
    if impl == "im2col" or k == 1:
        xp = jnp.pad(x, edges)
        cols = jnp.concatenate([xp[:, o : o + span : stride] for o in shifts], axis=-1)
        return cols @ kernel.reshape(-1, c_out)
    taps = tap_products(x, kernel)
    return sum(jnp.pad(taps[j], edges)[:, o : o + span : stride] for j, o in enumerate(shifts))


class Conv1d(nn.Module):
    """``torch.nn.Conv1d(C_in, features, k, stride, padding=k//2)``, channels-last.

    (B, T, C_in) -> (B, floor((T + 2*(k//2) - k) / stride) + 1, features). Kernel (k, C_in, features), bias
    (features,): PyTorch's parameter count.
    """

    features: int
    kernel_size: int
    stride: int = 1
    dtype: Dtype = jnp.float32
    conv_impl: str = "im2col"  # see correlate1d

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", torch_kernel_init, (self.kernel_size, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
        y = correlate1d(x, kernel, self.stride, self.conv_impl, pad=self.kernel_size // 2)
        return _scale_and_bias(self, y, bias)


class ConvTranspose1d(nn.Module):
    """``torch.nn.ConvTranspose1d(C_in, features, k, stride, padding)``, channels-last.

    (B, T, C_in) -> (B, (T - 1) * stride - 2 * padding + k, features); with the
    U-Net's k=4, s=2, p=1 this is exactly 2T. Kernel (k, C_in, features) plus
    bias (features,): the same parameter count as PyTorch.

    PyTorch semantics: y[o] += x[i] @ w[j] for every o = i*stride - padding + j.
    That equals a stride-1 correlation of the stride-dilated input, padded by
    k-1-padding on each side, with the kernel flipped in time.
    """

    features: int
    kernel_size: int = 4
    stride: int = 2
    padding: int = 1
    dtype: Dtype = jnp.float32
    conv_impl: str = "im2col"  # "shift_add": each tap's output placed at its positions (correlate1d's taps)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        # PyTorch stores this weight as (C_in, C_out, k) and takes fan_in from
        # dim 1, i.e. C_out * k; in_axis=-1 reproduces that on our layout.
        init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform", in_axis=-1, out_axis=-2)
        kernel = self.param("kernel", init, (self.kernel_size, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
        if self.conv_impl == "shift_add":  # tap j of input i lands on position i*stride + j, then trim padding
            k = self.kernel_size
            taps, zero = tap_products(x, kernel), jnp.zeros((), x.dtype)
            full = sum(
                jax.lax.pad(taps[j], zero, ((0, 0, 0), (j, k - 1 - j, self.stride - 1), (0, 0, 0)))
                for j in range(k)
            )  # (B, (T - 1) * stride + k, features)
            return _scale_and_bias(self, full[:, self.padding : full.shape[1] - self.padding], bias)
        # The input dilated by stride and padded by k-1-padding in one lax.pad (XLA fuses it into im2col's
        # concatenation), then correlated with the kernel flipped in time, without a flipped copy.
        edge = self.kernel_size - 1 - self.padding
        dilated = jax.lax.pad(x, jnp.zeros((), x.dtype), ((0, 0, 0), (edge, edge, self.stride - 1), (0, 0, 0)))
        return _scale_and_bias(self, correlate1d(dilated, kernel, impl=self.conv_impl, flip=True), bias)


NORM_IMPLS = ("flax", "dot_sums")


NORM_ACTIVATIONS = ("mish", "relu", "none")


def _activate(y: jax.Array, activation: str) -> jax.Array:
    return {"mish": mish, "relu": jax.nn.relu, "none": lambda v: v}[activation](y)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5, 6))
def group_norm_act(
    x: jax.Array,
    scale: jax.Array,
    bias: jax.Array,
    groups: int,
    eps: float,
    activation: str,
    gradient: str = "dot_sums",
) -> jax.Array:
    """activation(GroupNorm(groups)(x) * scale + bias) for x (B, ..., C), scale and bias (C,); activation "mish",
    "relu" or "none". Statistics over all but the batch axis within each group of C / groups channels, in float32;
    output in x's dtype.

    Undifferentiated (inference, an exported policy), both sums of the statistics are one reduction of the stacked
    (x, x^2): on (B, H, W, C) images XLA otherwise finishes each sum in a kernel of its own (30 kernels fewer in a
    two-view policy call; benchmarks/NOTES.md, session 38). Differentiated, it runs as training was timed, with
    ``gradient`` (one of NORM_IMPLS): "flax" is flax.linen.GroupNorm then the activation, under autodiff;
    "dot_sums" has a gradient written by hand so that the two per-channel sums over the rows (the scale and bias
    gradients) are matrix products with a matrix of ones, not XLA's column reductions, which take time in
    proportion to the rows
    (benchmarks/NOTES.md, sessions 33, 35 and 36: the U-Net block's backward 60 -> 24 us at 256 x 16 x 256 on an
    H200, the Push-T keypoint training step 1.29x). The stacked sums would cost training kernels (the keypoint step
    23 with dot_sums, session 37; the image step 17 with autodiff, session 38), hence the inference forward."""
    return _normalize_act(x, scale, bias, groups, eps, activation, stacked=True)


def _normalize_act(x, scale, bias, groups: int, eps: float, activation: str, stacked: bool = False) -> jax.Array:
    xhat, _ = _group_stats(x, groups, eps, stacked)
    return _activate((xhat * scale + bias).astype(x.dtype), activation)


def _group_stats(x: jax.Array, groups: int, eps: float, stacked: bool = False) -> tuple[jax.Array, jax.Array]:
    """(x normalized per (example, group), float32 of x's shape; 1 / std, (B, 1, groups, 1)).

    One pass, as flax.linen.GroupNorm's default: the variance is E[x^2] - E[x]^2 (clipped at 0), so both sums read
    x side by side and XLA makes them one reduction kernel. The two-pass E[(x - E[x])^2] costs a second kernel per
    norm, ~370 launches in a batch-1 DDIM-16 call of the two-view U-Net (benchmarks/NOTES.md, session 37).
    stacked: both sums as one reduction of the stacked (x, x^2) (see group_norm_act)."""
    b, c = x.shape[0], x.shape[-1]
    xg = x.astype(jnp.float32).reshape(b, -1, groups, c // groups)
    if stacked:
        mean, mean_sq = jnp.stack([xg, jnp.square(xg)]).mean((2, 4), keepdims=True)
    else:
        mean, mean_sq = xg.mean((1, 3), keepdims=True), jnp.square(xg).mean((1, 3), keepdims=True)
    rstd = jax.lax.rsqrt(jnp.maximum(mean_sq - jnp.square(mean), 0.0) + eps)
    return ((xg - mean) * rstd).reshape(x.shape), rstd


def channel_sums_as_gemms(*arrays: jax.Array) -> list[jax.Array]:
    """Each (..., C) array summed over all but its last axis, (C,) float32, as a matrix product with rows of ones
    (the norms' scale and bias gradients; XLA's column reductions take time in proportion to the rows). The ones
    are up to 16 rows, each built at run time from a column of the first array: against a constant or a single row
    XLA turns the product back into a reduction (seen in the HLO). Row 0 of each product is the sum."""
    first = arrays[0].reshape(-1, arrays[0].shape[-1])
    ones = (first[:, :16] * 0 + 1).T
    return [jnp.dot(ones, a.reshape(first.shape), preferred_element_type=jnp.float32)[0] for a in arrays]


def _group_norm_act_fwd(x, scale, bias, groups, eps, activation, gradient):
    if gradient == "flax":  # autodiff's residuals travel inside its vjp function

        def flax_norm_act(x, scale, bias):
            norm = nn.GroupNorm(num_groups=groups, epsilon=eps, dtype=x.dtype, parent=None)
            return _activate(norm.apply({"params": {"scale": scale, "bias": bias}}, x), activation)

        return jax.vjp(flax_norm_act, x, scale, bias)
    return _normalize_act(x, scale, bias, groups, eps, activation), (x, scale, bias)


def _group_norm_act_bwd(groups, eps, activation, gradient, residuals, g):
    if gradient == "flax":
        return residuals(g)
    x, scale, bias = residuals
    b, c = x.shape[0], x.shape[-1]
    xhat, rstd = _group_stats(x, groups, eps)
    y = (xhat * scale + bias).astype(x.dtype)
    if activation == "mish":
        dy = (g * mish_and_derivative(y)[1]).astype(x.dtype)
    elif activation == "relu":
        dy = jnp.where(y > 0, g, 0).astype(x.dtype)
    else:
        dy = g.astype(x.dtype)
    dbias, dscale = channel_sums_as_gemms(dy, dy * xhat.astype(x.dtype))
    dxhat = (dy.astype(jnp.float32) * scale).reshape(b, -1, groups, c // groups)
    xg = xhat.reshape(dxhat.shape)
    dx = rstd * (dxhat - dxhat.mean((1, 3), keepdims=True) - xg * (dxhat * xg).mean((1, 3), keepdims=True))
    return dx.reshape(x.shape).astype(x.dtype), dscale.astype(scale.dtype), dbias.astype(bias.dtype)


group_norm_act.defvjp(_group_norm_act_fwd, _group_norm_act_bwd)


class GroupNormAct(nn.Module):
    """activation(GroupNorm(x)) by ``group_norm_act``, with flax.linen.GroupNorm's parameters (scale ones, bias
    zeros, float32), so a checkpoint loads with either gradient. (B, ..., C) -> (B, ..., C) in ``dtype``."""

    num_groups: int = 8
    epsilon: float = 1e-5
    activation: str = "mish"
    dtype: Dtype = jnp.float32
    gradient: str = "dot_sums"  # one of NORM_IMPLS, see group_norm_act

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if self.activation not in NORM_ACTIVATIONS:
            raise ValueError(f"activation {self.activation!r}: expected one of {', '.join(NORM_ACTIVATIONS)}")
        if self.gradient not in NORM_IMPLS:
            raise ValueError(f"gradient {self.gradient!r}: expected one of {', '.join(NORM_IMPLS)}")
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        x = x.astype(self.dtype)
        return group_norm_act(x, scale, bias, self.num_groups, self.epsilon, self.activation, self.gradient)


class Conv1dBlock(nn.Module):
    """Conv1d(k, padding k//2) -> GroupNorm(n_groups) -> Mish. (B, T, C_in) -> (B, T, features).

    norm_impl (GroupNormAct's gradient): "flax" (autodiff of flax.linen.GroupNorm, then mish) or "dot_sums" (a
    hand-written gradient whose per-channel sums are matrix products); the same parameters either way."""

    features: int
    kernel_size: int
    n_groups: int = 8
    dtype: Dtype = jnp.float32
    conv_impl: str = "im2col"
    norm_impl: str = "flax"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = Conv1d(self.features, self.kernel_size, dtype=self.dtype, conv_impl=self.conv_impl)(x)
        # epsilon matches torch.nn.GroupNorm (Flax's default is 1e-6).
        return GroupNormAct(self.n_groups, 1e-5, "mish", self.dtype, self.norm_impl, name="GroupNorm_0")(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two Conv1dBlocks with FiLM conditioning in between, plus a residual path.

    x: (B, T, C_in), cond: (B, D_cond) -> (B, T, features).
    FiLM: Mish(cond) -> Dense(2 * features) -> (scale, bias); h = scale * h + bias,
    broadcast over time. The residual is a 1x1 conv when C_in != features.
    """

    features: int
    kernel_size: int = 3
    n_groups: int = 8
    dtype: Dtype = jnp.float32
    conv_impl: str = "im2col"
    norm_impl: str = "flax"  # see Conv1dBlock

    @nn.compact
    def __call__(self, x: jax.Array, cond: jax.Array | None, film: jax.Array | None = None) -> jax.Array:
        """film: (B, 2 * features) precomputed ``cond_encoder(mish(cond))`` (then cond is not read), or None."""
        conv_block = functools.partial(
            Conv1dBlock, self.features, self.kernel_size, self.n_groups, self.dtype, self.conv_impl, self.norm_impl
        )
        h = conv_block(name="block0")(x)
        if film is None:
            film = nn.Dense(
                2 * self.features, dtype=self.dtype, kernel_init=torch_kernel_init, name="cond_encoder"
            )(mish(cond))
        scale, bias = jnp.split(film[:, None, :], 2, axis=-1)
        h = scale * h + bias
        h = conv_block(name="block1")(h)
        if x.shape[-1] != self.features:
            x = Conv1d(self.features, 1, dtype=self.dtype, name="residual_conv")(x)
        return h + x


class ConditionalUnet1D(nn.Module):
    """FiLM-conditioned 1-D U-Net over the action horizon.

    Down level i (channels down_dims[i]): two residual blocks, then a stride-2
    conv (not at the deepest level). Mid: two residual blocks. Up levels, from
    deep to shallow, for channels down_dims[-2], ..., down_dims[0]: concat the
    skip, two residual blocks, ConvTranspose1d(4, 2, 1) doubling the length.
    Head: Conv1dBlock -> 1x1 conv to the action dim.

    As in the reference, every down level pushes a skip, but only the deepest
    len(down_dims) - 1 are consumed: the up path concatenates at resolutions
    T/4 and T/2 (for 3 levels) and upsamples *after* each up level, so the
    full-resolution skip goes unused and all up levels upsample.
    """

    down_dims: Sequence[int] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 256
    dtype: Dtype = jnp.float32
    conv_impl: str = "im2col"  # how the k-tap convolutions become GEMMs, see correlate1d
    norm_impl: str = "flax"  # GroupNorm + Mish and its gradient, see Conv1dBlock

    def residual_blocks(self) -> list[tuple[str, int]]:
        """(name, channels) of every residual block, in call order."""
        dims = tuple(self.down_dims)
        blocks = [(f"down{i}_res{j}", d) for i, d in enumerate(dims) for j in (0, 1)]
        blocks += [("mid_res0", dims[-1]), ("mid_res1", dims[-1])]
        return blocks + [(f"up{i}_res{j}", d) for i, d in enumerate(reversed(dims[:-1])) for j in (0, 1)]

    def films(self, params, timestep: jax.Array, global_cond: jax.Array) -> dict[str, jax.Array]:
        """Every residual block's FiLM from this module's params, for a ``films=`` call.

        The part of the network that depends only on the diffusion step and the observation, so a sampler can
        compute it for all of its steps in one batched pass before the loop instead of running these 15 small
        matrix products (5% of the two-view image U-Net's weights) once per step. timestep: (B,) or scalar;
        global_cond: (B, C).
        Returns {block name: (B, 2 * channels)} in ``dtype``, equal to what ``__call__`` computes.
        """
        x = self._film_input(params, timestep, global_cond)
        return {
            name: self._dense(2 * dim, params[name]["cond_encoder"], x) for name, dim in self.residual_blocks()
        }

    def concatenated_films(self, params, kernel: jax.Array, bias: jax.Array, timestep, global_cond) -> jax.Array:
        """films' blocks side by side, (B, F), from their cond_encoder kernels and biases concatenated beforehand
        in the order wanted (kernel (dsed + C, F), bias (F,)): one matrix product, the same numbers. params: this
        module's (its step MLP is read)."""
        x = self._film_input(params, timestep, global_cond)
        return self._dense(kernel.shape[-1], {"kernel": kernel, "bias": bias}, x)

    def _dense(self, features: int, layer_params, x: jax.Array) -> jax.Array:
        """A Dense layer of this module's dtype applied with the given params (parent=None: free-standing)."""
        return nn.Dense(features, dtype=self.dtype, parent=None).apply({"params": layer_params}, x)

    def _film_input(self, params, timestep, global_cond: jax.Array) -> jax.Array:
        """mish(concat(step MLP(sinusoidal(t)), global_cond)): (B, dsed + C), what every cond_encoder reads."""
        timestep = jnp.broadcast_to(jnp.asarray(timestep), global_cond.shape[:1])
        return mish(self._condition(lambda f, name, x: self._dense(f, params[name], x), timestep, global_cond))

    def _condition(self, dense, timestep: jax.Array, global_cond: jax.Array) -> jax.Array:
        """concat(step MLP(sinusoidal(t)), global_cond): (B, dsed + C). dense(features, name, x) applies the named
        Dense layer (as a submodule in ``__call__``, from given params in ``films``)."""
        dsed = self.diffusion_step_embed_dim
        step = sinusoidal_embedding(timestep, dsed).astype(self.dtype)
        step = dense(4 * dsed, "step_dense0", step)
        step = dense(dsed, "step_dense1", mish(step))
        return jnp.concatenate([step, global_cond.astype(self.dtype)], axis=-1)

    @nn.compact
    def __call__(
        self,
        sample: jax.Array,
        timestep: jax.Array,
        global_cond: jax.Array,
        films: dict[str, jax.Array] | None = None,
    ) -> jax.Array:
        """
        Args:
          sample: (B, T, Da) noisy actions; T divisible by 2**(len(down_dims)-1).
          timestep: (B,) or scalar diffusion step (int or float).
          global_cond: (B, C) observation features.
          films: None, or ``films(params, timestep, global_cond)`` computed beforehand; then timestep and
            global_cond are not read.
        Returns:
          (B, T, Da) prediction (noise or sample), in ``dtype``.
        """
        batch, horizon, action_dim = sample.shape
        n_down = len(self.down_dims) - 1
        if horizon % (2**n_down):
            raise ValueError(
                f"horizon T={horizon} must be divisible by 2**{n_down}={2**n_down} "
                f"for down_dims={tuple(self.down_dims)}"
            )

        cond = None
        if films is None:
            timestep = jnp.broadcast_to(jnp.asarray(timestep), (batch,))

            def dense(features, name, x):  # the named Dense layer, a submodule of this one
                return nn.Dense(features, dtype=self.dtype, kernel_init=torch_kernel_init, name=name)(x)

            cond = self._condition(dense, timestep, global_cond)
            films = {}

        def res_block(features, name):
            block = ConditionalResidualBlock1D(
                features, self.kernel_size, self.n_groups, self.dtype, self.conv_impl, self.norm_impl, name=name
            )
            return lambda x: block(x, cond, films.get(name))

        x = sample.astype(self.dtype)
        skips = []
        for i, dim in enumerate(self.down_dims):
            x = res_block(dim, f"down{i}_res0")(x)
            x = res_block(dim, f"down{i}_res1")(x)
            skips.append(x)
            if i < n_down:
                x = Conv1d(dim, 3, 2, self.dtype, self.conv_impl, name=f"down{i}_downsample")(x)

        x = res_block(self.down_dims[-1], "mid_res0")(x)
        x = res_block(self.down_dims[-1], "mid_res1")(x)

        for i, dim in enumerate(reversed(self.down_dims[:-1])):
            x = jnp.concatenate([x, skips.pop()], axis=-1)
            x = res_block(dim, f"up{i}_res0")(x)
            x = res_block(dim, f"up{i}_res1")(x)
            x = ConvTranspose1d(dim, 4, 2, 1, self.dtype, self.conv_impl, name=f"up{i}_upsample")(x)

        x = Conv1dBlock(
            self.down_dims[0], self.kernel_size, self.n_groups, self.dtype, self.conv_impl, self.norm_impl,
            name="final_block",
        )(x)  # fmt: skip
        return Conv1d(action_dim, 1, dtype=self.dtype, name="final_conv")(x)
