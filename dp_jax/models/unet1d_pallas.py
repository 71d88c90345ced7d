"""One denoising step of ConditionalUnet1D at batch 1 in 35 Pallas (Triton) kernels, one per convolution.

Why: at batch 1 the U-Net's step is bound by its kernel count, not by FLOPs or bytes. XLA emits ~131 kernels
per step for the two-view image U-Net (a split-K GEMM, its partial-sum reduction, the GroupNorm statistics and
the normalize + Mish + FiLM fusion for every convolution; benchmarks/NOTES.md), each a few microseconds. Here each
convolution is one kernel whose *prologue* builds its input: every program reads the whole (tiny) pre-norm input
(at most 16 x 4096 values), computes the GroupNorm statistics itself, and applies normalization, Mish, FiLM and the
residual add on the fly before its slice of the matrix product. Each program owns ``TILE_N`` output channels and
a range of whole GroupNorm groups of the input channels (split-K), so the weights (the only large operand) are read
once, spread over ~256 programs, and each program builds only its part of the input.

Every activation is stored as a (P, ROWS, C) array: the P partial sums of the split-K programs (their consumers add
them up while loading), the horizon padded to ROWS rows (rows past the valid length are zero), so every matrix
product has the 16 rows the GPU's tensor cores need. A convolution's taps are applied
after the product: y = sum_j S_j @ (x @ W_j), where S_j is the 0/1 matrix that shifts (and, for the stride-2 and
transposed convolutions, subsamples or spreads) rows, so no shifted copy of the input is ever made.

``denoise`` equals ``ConditionalUnet1D.apply(..., films=...)`` for one sample (tests/test_unet1d_pallas.py runs
both in Pallas' interpreter on the CPU); :func:`dp_jax.policy.DiffusionPolicy.predict_action` uses it on CUDA when
asked to (``fused_denoiser``).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt

from dp_jax.models.unet1d import ConditionalUnet1D

ROWS = 16  # stored rows of every activation (the tensor cores' smallest matrix height)
TILE_N = 16  # output channels per program
MAX_CHUNK = 256  # input channels per loop step, at most (a power of 2); fewer, longer steps: benchmarks/NOTES.md
EPS = 1e-5  # torch.nn.GroupNorm's epsilon, as in ConditionalUnet1D


@dataclasses.dataclass(frozen=True)
class Source:
    """One input of a convolution kernel: a stored (P, ROWS, C) array x of P partial sums (``conv`` outputs), used
    (summed over P) as is (``norm=False``) or as

    h = Mish(GroupNorm(x) * gamma + beta), then h * scale + shift when ``film`` is given (scale and shift are
    ``film[film_offset:][:C]`` and the C values after them: every block's FiLM lives in one array, so that no
    slice of it needs a kernel of its own), then h + r when ``residual`` (r: a stored (P', ROWS, C) array). Several
    sources are concatenated along channels, in order.
    """

    x: jax.Array
    gamma: jax.Array | None = None
    beta: jax.Array | None = None
    film: jax.Array | None = None
    film_offset: int = 0
    residual: jax.Array | None = None

    @property
    def channels(self) -> int:
        return self.x.shape[-1]

    @property
    def norm(self) -> bool:
        return self.gamma is not None

    def arrays(self) -> list[jax.Array]:
        return [a for a in (self.x, self.gamma, self.beta, self.film, self.residual) if a is not None]

    def kinds(self) -> tuple[int, bool, int | None, bool]:
        return (
            self.channels,
            self.norm,
            None if self.film is None else self.film_offset,
            self.residual is not None,
        )


def _mish(x):
    """x * tanh(softplus(x)) = x * n (n + 2) / (n (n + 2) + 2) with n = e^x: one exp and one division."""
    n = jnp.exp(jnp.minimum(x, 20.0))  # above 20, mish(x) == x in float32
    p = n * (n + 2.0)
    return x * p / (p + 2.0)


def _shift_matrix(j: int, t_in: int, t_out: int, stride: int, pad: int, transposed: bool):
    """(ROWS, ROWS) float32 S with S[t, r] = 1 where output row t takes input row r through tap j."""
    t = jax.lax.broadcasted_iota(jnp.int32, (ROWS, ROWS), 0)
    r = jax.lax.broadcasted_iota(jnp.int32, (ROWS, ROWS), 1)
    if transposed:  # stride-1 correlation of the stride-dilated input, padded by `pad` (= k - 1 - padding)
        hit = t + j - pad == stride * r
    else:
        hit = r == t * stride + j - pad
    return jnp.where(hit & (t < t_out) & (r < t_in), 1.0, 0.0).astype(jnp.float32)


def _group_mask(start, chunk: int, group_size: int, n_groups: int):
    """(n_groups, chunk) bool: which group each of the channels start .. start + chunk - 1 belongs to."""
    group = jax.lax.broadcasted_iota(jnp.int32, (n_groups, chunk), 0)
    column = start + jax.lax.broadcasted_iota(jnp.int32, (n_groups, chunk), 1)
    return column // group_size == group


def _load(ref, cols):
    """The sum of a stored activation's partial sums, (P, ROWS, C) -> (ROWS, len(cols)) float32."""
    return sum(ref[p, :, cols].astype(jnp.float32) for p in range(ref.shape[0]))


def _conv_kernel(*refs, kinds, splits, chunk, taps, stride, pad, transposed, t_in, t_out, n_groups, write_input,
                 dtype):  # fmt: skip
    refs = list(refs)
    sources = []
    for channels, norm, film_offset, residual in kinds:
        x = refs.pop(0)
        gamma, beta = (refs.pop(0), refs.pop(0)) if norm else (None, None)
        film_ref = None if film_offset is None else refs.pop(0)
        res = refs.pop(0) if residual else None
        sources.append((channels, x, gamma, beta, film_ref, film_offset, res))
    w_ref, b_ref, y_ref = refs[:3]
    input_ref = refs[3] if write_input else None

    tile, split = pl.program_id(0), pl.program_id(1)
    rows_valid = (jnp.arange(ROWS) < t_in)[:, None]
    precision = jax.lax.Precision.HIGHEST if dtype == jnp.float32 else None
    offset = first_split = 0  # the source's first kernel row and first split
    for (channels, x_ref, gamma_ref, beta_ref, film_ref, film_offset, res_ref), n_splits in zip(sources, splits):
        span = channels // n_splits  # input channels per split of this source (whole GroupNorm groups)

        @pl.when((split >= first_split) & (split < first_split + n_splits))
        def _(channels=channels, x_ref=x_ref, gamma_ref=gamma_ref, beta_ref=beta_ref, film_ref=film_ref,
              film_offset=film_offset, res_ref=res_ref, offset=offset, first_split=first_split, span=span):  # fmt: skip
            start = (split - first_split) * span  # this program's first input channel of the source
            mean = rstd = None
            if gamma_ref is not None:  # statistics of the groups within [start, start + span)
                group_size = channels // n_groups

                def stats_step(i, sums):
                    c = start + i * chunk
                    x = jnp.where(rows_valid, _load(x_ref, pl.ds(c, chunk)), 0.0)
                    hit = _group_mask(c, chunk, group_size, n_groups)  # a chunk may span several groups
                    col_sum, col_sq = jnp.sum(x, axis=0)[None], jnp.sum(x * x, axis=0)[None]
                    return (
                        sums[0] + jnp.sum(jnp.where(hit, col_sum, 0.0), axis=1),
                        sums[1] + jnp.sum(jnp.where(hit, col_sq, 0.0), axis=1),
                    )

                zeros = jnp.zeros((n_groups,), jnp.float32)
                total, total_sq = jax.lax.fori_loop(0, span // chunk, stats_step, (zeros, zeros))
                count = float(t_in * group_size)
                mean = total / count
                rstd = jax.lax.rsqrt(jnp.maximum(total_sq / count - mean * mean, 0.0) + EPS)

            def step(i, partial):
                c = start + i * chunk
                cols = pl.ds(c, chunk)
                x = _load(x_ref, cols)
                if gamma_ref is not None:
                    hit = _group_mask(c, chunk, channels // n_groups, n_groups)
                    m = jnp.sum(jnp.where(hit, mean[:, None], 0.0), axis=0)  # each column's group statistics
                    s = jnp.sum(jnp.where(hit, rstd[:, None], 0.0), axis=0) * gamma_ref[cols].astype(jnp.float32)
                    x = _mish((x - m[None]) * s[None] + beta_ref[cols].astype(jnp.float32)[None])
                    if film_ref is not None:
                        scale = film_ref[pl.ds(film_offset + c, chunk)].astype(jnp.float32)
                        shift = film_ref[pl.ds(film_offset + channels + c, chunk)].astype(jnp.float32)
                        x = x * scale[None] + shift[None]
                    if res_ref is not None:
                        x = x + _load(res_ref, cols)
                x = jnp.where(rows_valid, x, 0.0).astype(dtype)
                if input_ref is not None:

                    @pl.when(tile == 0)
                    def _():
                        input_ref[0, :, pl.ds(offset + c, chunk)] = x.astype(input_ref.dtype)

                w_rows, w_cols = pl.ds(offset + c, chunk), pl.ds(tile * TILE_N, TILE_N)
                return [
                    p + plt.dot(x, w_ref[j, w_rows, w_cols].astype(dtype), precision=precision)
                    for j, p in enumerate(partial)
                ]

            partial = [jnp.zeros((ROWS, TILE_N), jnp.float32) for _ in range(taps)]  # x @ W_j, before the shift
            partial = jax.lax.fori_loop(0, span // chunk, step, partial)
            y = jnp.zeros((ROWS, TILE_N), jnp.float32)
            for j, p in enumerate(partial):
                tap = taps - 1 - j if transposed else j  # the transposed conv correlates with the flipped kernel
                shift = _shift_matrix(tap, t_in, t_out, stride, pad, transposed)
                y = y + plt.dot(shift, p, precision=jax.lax.Precision.HIGHEST)
            bias = b_ref[pl.ds(tile * TILE_N, TILE_N)].astype(jnp.float32)
            y = y + jnp.where(split == 0, bias, 0.0)[None]  # the bias once, in the first partial sum
            y_ref[0] = jnp.where((jnp.arange(ROWS) < t_out)[:, None], y, 0.0).astype(y_ref.dtype)

        offset += channels
        first_split += n_splits


def conv(
    sources: list[Source],
    kernel: jax.Array,
    bias: jax.Array,
    *,
    t_in: int,
    stride: int = 1,
    transposed: bool = False,
    n_groups: int = 8,
    write_input: bool = False,
    dtype=jnp.bfloat16,
    interpret: bool = False,
    max_chunk: int = MAX_CHUNK,
    num_warps: int = 4,
    num_stages: int = 2,
    target_programs: int = 256,
):
    """One convolution (``Conv1d`` with padding k // 2, or ``ConvTranspose1d(k, 2, 1)``) of the concatenated sources.

    kernel: (k, sum of source channels, C_out) with C_out a multiple of TILE_N; bias: (C_out,). t_in: valid rows
    of the input. The input channels are split over programs (split-K, whole GroupNorm groups per split) until
    about ``target_programs`` run, so y comes as partial sums: (P, ROWS, C_out) in ``dtype`` whose sum over P is
    the output (valid rows: t_out); consumers (a Source) add them up as they load. With ``write_input`` also the
    input as built by the prologue, (1, ROWS, sum of channels). max_chunk, num_warps and num_stages tune the loop
    (input channels per step; Triton's warps per program and software-pipelining stages).
    """
    taps, c_in, c_out = kernel.shape
    if sum(s.channels for s in sources) != c_in or c_out % TILE_N:
        raise ValueError(f"kernel {kernel.shape} does not fit sources {[s.channels for s in sources]} / TILE_N")
    if transposed:
        pad, t_out = taps - 2, (t_in - 1) * stride - 2 + taps  # ConvTranspose1d(k, stride, padding=1)
    else:
        pad, t_out = taps // 2, (t_in + 2 * (taps // 2) - taps) // stride + 1
    if max(t_in, t_out) > ROWS:
        raise ValueError(f"sequence length {max(t_in, t_out)} exceeds ROWS={ROWS}")
    chunk = max_chunk
    for s in sources:
        chunk = math.gcd(chunk, s.channels)
    n_tiles = c_out // TILE_N
    wanted = max(1, target_programs // (n_tiles * len(sources)))  # splits per source
    splits = []
    for s in sources:
        n = 1
        while 2 * n <= wanted and (s.channels // (2 * n)) % chunk == 0 and (not s.norm or n_groups % (2 * n) == 0):
            n *= 2
        splits.append(n)
    body = functools.partial(
        _conv_kernel,
        kinds=tuple(s.kinds() for s in sources),
        splits=tuple(splits),
        chunk=chunk,
        taps=taps,
        stride=stride,
        pad=pad,
        transposed=transposed,
        t_in=t_in,
        t_out=t_out,
        n_groups=n_groups,
        write_input=write_input,
        dtype=dtype,
    )
    out_shape = [jax.ShapeDtypeStruct((sum(splits), ROWS, c_out), dtype)]
    out_specs = [pl.BlockSpec((1, ROWS, TILE_N), lambda n, k: (k, 0, n))]
    if write_input:
        out_shape.append(jax.ShapeDtypeStruct((1, ROWS, c_in), dtype))
        out_specs.append(pl.BlockSpec((1, ROWS, c_in), lambda n, k: (0, 0, 0)))
    inputs = [a for s in sources for a in s.arrays()] + [kernel, bias]
    outs = pl.pallas_call(
        body,
        out_shape=out_shape,
        grid=(n_tiles, sum(splits)),
        in_specs=[pl.BlockSpec(a.shape, lambda n, k, nd=a.ndim: (0,) * nd) for a in inputs],
        out_specs=out_specs,
        compiler_params=plt.CompilerParams(num_warps=num_warps, num_stages=num_stages),
        interpret=interpret,
    )(*inputs)
    return (outs[0], t_out, outs[1]) if write_input else (outs[0], t_out)


def prepare(params, action_dim: int):
    """The U-Net's params with the action dim padded to whole tiles: the first block's input rows (of its conv
    and residual conv) and the final conv's output columns. Call it once, outside the sampler loop (XLA does not
    hoist these pads out of the loop by itself)."""
    action_axis = {  # the axis of the action dim, in the parameters that have it
        "['down0_res0']['block0']['Conv1d_0']['kernel']": 1,
        "['down0_res0']['residual_conv']['kernel']": 1,
        "['final_conv']['kernel']": 2,
        "['final_conv']['bias']": 0,
    }

    def pad(path, w):
        axis = action_axis.get(jax.tree_util.keystr(path))
        if axis is None:
            return w
        return jnp.pad(w, [(0, -action_dim % TILE_N if a == axis else 0) for a in range(w.ndim)])

    return jax.tree_util.tree_map_with_path(pad, params)


def pack_films(films: dict[str, jax.Array], down_dims) -> jax.Array:
    """{block name: (..., 2 C)} -> (..., sum of 2 C) in ConditionalUnet1D.residual_blocks order: the one FiLM
    array ``denoise`` reads."""
    return jnp.concatenate([films[name] for name, _ in ConditionalUnet1D(down_dims).residual_blocks()], axis=-1)


def denoise(
    params,
    sample: jax.Array,
    films: jax.Array,
    *,
    down_dims,
    n_groups: int = 8,
    dtype=jnp.bfloat16,
    interpret: bool = False,
    **tuning,
) -> jax.Array:
    """ConditionalUnet1D's forward pass for one sample, from its params and every block's precomputed FiLM.

    params: ``prepare(params["denoiser"], Da)`` of a policy's params (any float dtype: the kernels cast what they
    load); sample: (1, T, Da) with T <= ROWS; films: (1, F), ``pack_films`` of what ``ConditionalUnet1D.films``
    returns. tuning: ``conv``'s max_chunk, num_warps, num_stages, target_programs for every kernel. Returns
    (1, T, Da) in ``dtype``.
    """
    _, horizon, action_dim = sample.shape
    run = functools.partial(conv, n_groups=n_groups, dtype=dtype, interpret=interpret, **tuning)
    film_offsets, offset = {}, 0
    for name, dim in ConditionalUnet1D(down_dims).residual_blocks():
        film_offsets[name], offset = offset, offset + 2 * dim

    def norm_source(x, norm_params, **extra):
        return Source(x, norm_params["scale"], norm_params["bias"], **extra)

    def res_block(name, sources, t):
        """Returns (output as a Source, the block's input as stored by its first kernel or None)."""
        p = params[name]
        c0 = p["block0"]["Conv1d_0"]
        if "residual_conv" in p:
            y0, _ = run(sources, c0["kernel"], c0["bias"], t_in=t)
            residual, _ = run(sources, p["residual_conv"]["kernel"], p["residual_conv"]["bias"], t_in=t)
            block_input = None
        else:
            y0, _, block_input = run(sources, c0["kernel"], c0["bias"], t_in=t, write_input=True)
            residual = block_input
        h = norm_source(y0, p["block0"]["GroupNorm_0"], film=films[0], film_offset=film_offsets[name])
        y1, _ = run([h], p["block1"]["Conv1d_0"]["kernel"], p["block1"]["Conv1d_0"]["bias"], t_in=t)
        return norm_source(y1, p["block1"]["GroupNorm_0"], residual=residual), block_input

    x = jnp.pad(sample.astype(dtype), ((0, 0), (0, ROWS - horizon), (0, -action_dim % TILE_N)))
    sources, t = [Source(x)], horizon
    skips = []
    n_down = len(down_dims) - 1
    for i in range(len(down_dims)):
        out, _ = res_block(f"down{i}_res0", sources, t)
        out, _ = res_block(f"down{i}_res1", [out], t)
        if i < n_down:
            d = params[f"down{i}_downsample"]
            if i == 0:  # the up path never reads the full-resolution skip
                y, t = run([out], d["kernel"], d["bias"], t_in=t, stride=2)
            else:
                y, t, skip = run([out], d["kernel"], d["bias"], t_in=t, stride=2, write_input=True)
                skips.append(skip)
            sources = [Source(y)]
        else:
            sources = [out]
    out, deepest = res_block("mid_res0", sources, t)  # identity residual: its first kernel stores its input
    skips.append(deepest)
    out, _ = res_block("mid_res1", [out], t)
    for i in range(n_down):
        out, _ = res_block(f"up{i}_res0", [out, Source(skips.pop())], t)
        out, _ = res_block(f"up{i}_res1", [out], t)
        u = params[f"up{i}_upsample"]
        y, t = run([out], u["kernel"], u["bias"], t_in=t, stride=2, transposed=True)
        out = Source(y)
    f = params["final_block"]
    y, _ = run([out], f["Conv1d_0"]["kernel"], f["Conv1d_0"]["bias"], t_in=t)
    y, _ = run(
        [norm_source(y, f["GroupNorm_0"])], params["final_conv"]["kernel"], params["final_conv"]["bias"], t_in=t
    )
    return jnp.sum(y, axis=0, dtype=jnp.float32)[None, :horizon, :action_dim].astype(dtype)
