"""Time-series diffusion transformer denoiser (minGPT-style, Diffusion Policy).

Action tokens are decoded by a stack of pre-LN transformer decoder layers that
cross-attend to a "memory" of condition tokens: one sinusoidal token for the
diffusion step followed by one token per observation step. Layers mirror
``torch.nn.TransformerDecoderLayer(norm_first=True, activation='gelu',
dropout=p_drop_attn)``.

Parameters are always float32; ``dtype`` only sets the compute dtype.
"""

import functools
from functools import partial
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from dp_jax.models.unet1d import NORM_IMPLS, channel_sums_as_gemms, mish, sinusoidal_embedding

Dtype = Any

# minGPT init: every Linear/embedding weight ~ N(0, 0.02), biases zero.
_normal_init = nn.initializers.normal(stddev=0.02)


def _dense(features: int, dtype: Dtype, name: str | None = None) -> nn.Dense:
    return nn.Dense(features, dtype=dtype, kernel_init=_normal_init, bias_init=nn.initializers.zeros, name=name)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def layer_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, eps: float = 1e-5) -> jax.Array:
    """LayerNorm over the last axis of x (..., E) with scale and bias (E,): statistics in float32, output in x's
    dtype. Its gradient is written by hand so that the scale and bias gradients, sums over every token, are
    matrix products with a matrix of ones rather than XLA column reductions (which take time in proportion to
    the rows: benchmarks/NOTES.md, sessions 33 and 35; inside the training scan XLA fused them with the dropout
    masks into 230 us kernels)."""
    xhat, _ = _token_stats(x, eps)
    return (xhat * scale + bias).astype(x.dtype)


def _token_stats(x: jax.Array, eps: float) -> tuple[jax.Array, jax.Array]:
    """(x normalized over its last axis, float32; 1 / std, float32 (..., 1))."""
    x32 = x.astype(jnp.float32)
    mean = x32.mean(-1, keepdims=True)
    rstd = jax.lax.rsqrt(jnp.square(x32 - mean).mean(-1, keepdims=True) + eps)
    return (x32 - mean) * rstd, rstd


def _layer_norm_fwd(x, scale, bias, eps):
    return layer_norm(x, scale, bias, eps), (x, scale, bias)


def _layer_norm_bwd(eps, residuals, g):
    x, scale, bias = residuals
    xhat, rstd = _token_stats(x, eps)
    dbias, dscale = channel_sums_as_gemms(g, g * xhat.astype(g.dtype))
    dxhat = g.astype(jnp.float32) * scale
    dx = rstd * (dxhat - dxhat.mean(-1, keepdims=True) - xhat * (dxhat * xhat).mean(-1, keepdims=True))
    return dx.astype(x.dtype), dscale.astype(scale.dtype), dbias.astype(bias.dtype)


layer_norm.defvjp(_layer_norm_fwd, _layer_norm_bwd)


class LayerNormDotSums(nn.Module):
    """``layer_norm`` with flax.linen.LayerNorm's parameters (scale ones, bias zeros, float32), so a checkpoint
    loads into either implementation. (..., E) -> (..., E) in ``dtype``."""

    epsilon: float = 1e-5
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        scale = self.param("scale", nn.initializers.ones, (x.shape[-1],), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (x.shape[-1],), jnp.float32)
        return layer_norm(x, scale, bias, self.epsilon).astype(self.dtype)


def _layer_norm(dtype: Dtype, name: str | None = None, norm_impl: str = "flax") -> nn.Module:
    """LayerNorm, epsilon as torch.nn.LayerNorm's (Flax's default is 1e-6). norm_impl: "flax" (nn.LayerNorm,
    autodiff's gradient) or "dot_sums" (LayerNormDotSums)."""
    if norm_impl not in NORM_IMPLS:
        raise ValueError(f"norm impl {norm_impl!r}: expected one of {', '.join(NORM_IMPLS)}")
    if norm_impl == "dot_sums":
        return LayerNormDotSums(1e-5, dtype, name=name)
    return nn.LayerNorm(epsilon=1e-5, dtype=dtype, name=name)


class MultiHeadAttention(nn.Module):
    """``torch.nn.MultiheadAttention`` equivalent: q/k/v/out projections with bias.

    Parameters: 3 (E*E + E) for q, k, v plus E*E + E for the output projection.
    Dropout is applied to the attention probabilities (per element, not
    broadcast over the batch, as in PyTorch).
    """

    n_head: int
    dropout_rate: float = 0.0
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, context: jax.Array, mask: jax.Array | None, train: bool) -> jax.Array:
        """
        Args:
          x: (B, Tq, E) queries.
          context: (B, Tk, E) keys/values.
          mask: (Tq, Tk) bool, True where attending is allowed; None = no mask.
          train: enables attention dropout (needs the 'dropout' RNG).
        Returns:
          (B, Tq, E).
        """
        embed = x.shape[-1]
        if embed % self.n_head:
            raise ValueError(f"n_emb={embed} must be divisible by n_head={self.n_head}")
        heads = lambda y: y.reshape(*y.shape[:-1], self.n_head, embed // self.n_head)  # (B, T, H, E/H)
        q = heads(_dense(embed, self.dtype, "query")(x))
        k = heads(_dense(embed, self.dtype, "key")(context))
        v = heads(_dense(embed, self.dtype, "value")(context))
        use_dropout = train and self.dropout_rate > 0.0
        out = nn.dot_product_attention(
            q,
            k,
            v,
            mask=None if mask is None else mask[None, None],
            dropout_rng=self.make_rng("dropout") if use_dropout else None,
            dropout_rate=self.dropout_rate,
            broadcast_dropout=False,
            deterministic=not use_dropout,
            dtype=self.dtype,
        )
        return _dense(embed, self.dtype, "out")(out.reshape(*out.shape[:-2], embed))


class DecoderLayer(nn.Module):
    """Pre-LN decoder layer: causal self-attn, cross-attn to memory, GELU FFN.

    x: (B, T, E), memory: (B, S, E) -> (B, T, E). Dropout (rate p_drop_attn)
    sits on attention probabilities, on each residual branch output, and after
    the FFN activation, matching torch's TransformerDecoderLayer.
    """

    n_head: int
    p_drop_attn: float = 0.3
    dtype: Dtype = jnp.float32
    norm_impl: str = "flax"  # see _layer_norm

    @nn.compact
    def __call__(
        self,
        x: jax.Array,
        memory: jax.Array,
        tgt_mask: jax.Array | None,
        memory_mask: jax.Array | None,
        train: bool,
    ) -> jax.Array:
        embed = x.shape[-1]
        drop = lambda y: nn.Dropout(self.p_drop_attn)(y, deterministic=not train)
        attn = partial(MultiHeadAttention, self.n_head, self.p_drop_attn, self.dtype)

        h = _layer_norm(self.dtype, "norm1", self.norm_impl)(x)
        x = x + drop(attn(name="self_attn")(h, h, tgt_mask, train))
        h = _layer_norm(self.dtype, "norm2", self.norm_impl)(x)
        x = x + drop(attn(name="cross_attn")(h, memory, memory_mask, train))
        h = _layer_norm(self.dtype, "norm3", self.norm_impl)(x)
        # torch's activation='gelu' is the exact (erf) GELU.
        h = drop(jax.nn.gelu(_dense(4 * embed, self.dtype, "linear1")(h), approximate=False))
        return x + drop(_dense(embed, self.dtype, "linear2")(h))


class TransformerDenoiser(nn.Module):
    """Diffusion-step- and observation-conditioned transformer denoiser.

    With ``causal_attn``, action token t attends action tokens <= t and
    condition token s iff t >= s - 1 (token 0 is the diffusion step, token
    s >= 1 is observation step s - 1), so output t only sees observations <= t.
    """

    horizon: int
    n_obs_steps: int
    n_layer: int = 8
    n_head: int = 4
    n_emb: int = 256
    p_drop_emb: float = 0.0
    p_drop_attn: float = 0.3
    causal_attn: bool = True
    dtype: Dtype = jnp.float32
    norm_impl: str = "flax"  # LayerNorm's gradient, see _layer_norm

    @nn.compact
    def __call__(self, sample: jax.Array, timestep: jax.Array, cond: jax.Array, train: bool = False) -> jax.Array:
        """
        Args:
          sample: (B, horizon, Da) noisy actions.
          timestep: (B,) or scalar diffusion step (int or float).
          cond: (B, n_obs_steps, Dc) per-step observation features.
          train: enables dropout (needs the 'dropout' RNG).
        Returns:
          (B, horizon, Da), in ``dtype``.
        """
        batch, horizon, action_dim = sample.shape
        if horizon != self.horizon or cond.shape[1] != self.n_obs_steps:
            raise ValueError(
                f"expected sample T={self.horizon} and cond To={self.n_obs_steps}, "
                f"got {horizon} and {cond.shape[1]}"
            )
        n_cond = 1 + self.n_obs_steps
        drop_emb = lambda y: nn.Dropout(self.p_drop_emb)(y, deterministic=not train)

        # Memory: [step token, obs tokens] + position -> per-token MLP.
        timestep = jnp.broadcast_to(jnp.asarray(timestep), (batch,))
        step_token = sinusoidal_embedding(timestep, self.n_emb)[:, None, :].astype(self.dtype)
        obs_tokens = _dense(self.n_emb, self.dtype, "cond_obs_emb")(cond)
        cond_pos = self.param("cond_pos_emb", _normal_init, (1, n_cond, self.n_emb))
        memory = drop_emb(jnp.concatenate([step_token, obs_tokens], axis=1) + cond_pos.astype(self.dtype))
        memory = mish(_dense(4 * self.n_emb, self.dtype, "encoder_in")(memory))
        memory = _dense(self.n_emb, self.dtype, "encoder_out")(memory)  # (B, 1 + To, E)

        # Action tokens.
        pos = self.param("pos_emb", _normal_init, (1, horizon, self.n_emb))
        x = drop_emb(_dense(self.n_emb, self.dtype, "input_emb")(sample) + pos.astype(self.dtype))

        tgt_mask = memory_mask = None
        if self.causal_attn:
            t = jnp.arange(horizon)[:, None]
            tgt_mask = t >= jnp.arange(horizon)[None, :]  # (T, T)
            memory_mask = t >= jnp.arange(n_cond)[None, :] - 1  # (T, 1 + To)

        for i in range(self.n_layer):
            x = DecoderLayer(self.n_head, self.p_drop_attn, self.dtype, self.norm_impl, name=f"layer{i}")(
                x, memory, tgt_mask, memory_mask, train
            )
        x = _layer_norm(self.dtype, "ln_f", self.norm_impl)(x)
        return _dense(action_dim, self.dtype, "head")(x)


def weight_decay_mask(params) -> Any:
    """True for leaves that get weight decay, for ``optax.adamw(mask=...)``.

    As in the reference optimizer groups: decay every Dense kernel (including
    the attention q/k/v/out projections); no decay on biases, LayerNorm
    scale/bias or the position embeddings.
    """
    return jax.tree_util.tree_map_with_path(lambda path, _: getattr(path[-1], "key", None) == "kernel", params)
