r"""The batch-1 denoising step of the ConditionalUnet1D as hand-written CUDA kernels, one launch per convolution
(`unet_kernels.cu`), for robot hosts with an NVIDIA GPU and CuPy (the ``cuda-kernels`` extra; `dp_jax.runtime`
uses it for artifacts exported with ``--unet_kernels``).

Why: at batch 1 a denoising step is bound by its kernel count and by how fast its skinny products stream the
weights (benchmarks/NOTES.md: ~110-130 XLA kernels a step, weights at ~55% of the card's bandwidth). Here each of
the 35 convolutions of the two-view image U-Net is one launch that builds its own input while its first weight
tiles are in flight: GroupNorm statistics of the groups it reads, normalization, Mish, FiLM and the residual add,
all from the float32 sums that earlier launches left behind. Its blocks split the input channels (split-K) and add
their partial products into the output with atomics, so no launch waits on a separate reduction. Measured on an
H200 (benchmarks/NOTES.md, session 35): correct to 2.5-4.8e-3 per launch, and a step that ties XLA's (0.372
against 0.373 ms with 4 tile buffers and PDL); the 2048-channel convolutions streamed at only ~2 TB/s. With the
weights stored tile by tile (`pack_tiles`, session 37) they stream at 2.15 TB/s and the step is 0.365 against XLA's
0.371 ms, where XLA's own GEMM streams the same weights at 3.6 TB/s. Session 42 (H100): with the fragments loaded
through ldmatrix and the prologue's reads batched, 0.369 against XLA's 0.396 ms a step (int8: 0.395 against
0.423). Timed without each part (``CudaStep(skip=...)``), the weights stream at 3.1-3.8 TB/s. The prologue and the
int8 widening do not hide behind that stream (benchmarks/NOTES.md, session 42). Session 43: int8 weights stored
biased and widened in registers from `pack_fragments`' layout onto an f16 input slice, every tap's operands loaded
first: the int8 step takes 0.268 ms with PDL on an H100 against XLA's 0.380 (0.258 against 0.336 on an H200), 4e-4
from the plan, and the runtime's exported call on this backend beats the XLA one in the same process (6.21 against
7.30 ms on an H100, 5.56 against 6.51 on an H200). Session 44: ``CudaStep(merge_residuals=True)``, the default
since session 46, computes each residual block's 1x1 residual convolution in the launch of the block's first
convolution (30 launches a step for 35 convolutions): 0.260 against 0.269 ms a step with PDL on an H100.

`unet_plan` lists the launches for a U-Net config (the same lazy-input bookkeeping the kernels follow), and
`run_plan` executes that list with NumPy in float64: tests check it against the Flax module, and the kernels
against it (on the CPU through tests/cuda_emulation; on the GPU, benchmarks/unet_cuda.py). Parameters are the
denoiser's nested dict ({"down0_res0": {"block0": {"Conv1d_0": {"kernel": (k, C_in, C_out), "bias"}}}, ...}).
This module imports no Flax; CuPy only when a `CudaStep` is built.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

ROWS = 16  # rows of every stored activation: the horizon, padded (rows at or past a layer's length stay zero)


@dataclasses.dataclass(frozen=True)
class Source:
    """One part of a launch's input: ``channels`` columns of a stored (ROWS, channels) float32 buffer, used as
    h = buffer, then (``norm``) Mish(GroupNorm(h) * scale + bias) with the GroupNorm at param path ``norm``, then
    (``film``) h * s + b with the FiLM of residual block ``film``, then (``add``) h + another stored buffer."""

    buffer: str
    channels: int
    norm: str | None = None
    film: str | None = None
    add: str | None = None


@dataclasses.dataclass(frozen=True)
class Launch:
    """One convolution: input = the sources side by side (channels), output sums (bias included) into ``out``.

    Tap j of the kernel (k, C_in, C_out) multiplies input row in_stride * m + offsets[j] into accumulator row m of
    phase phases[j]; phase p's row m is output row out_stride * m + p. A stride-s convolution with padding p has
    offsets j - p, one phase; a transposed one (k = 2 s here) has s phases (``taps``). ``save`` names a buffer
    that receives the built input, for a later residual or skip connection.
    """

    param: str
    sources: tuple[Source, ...]
    out: str
    c_out: int
    t_in: int
    t_out: int
    offsets: tuple[int, ...]
    phases: tuple[int, ...]
    in_stride: int = 1
    out_stride: int = 1
    save: str | None = None

    @property
    def c_in(self) -> int:
        return sum(s.channels for s in self.sources)


def taps(kernel_size: int, stride: int, padding: int, transposed: bool) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(offsets, phases) of a convolution's taps (see Launch). Transposed, PyTorch's rule: input i reaches output
    o = i * stride - padding + j, so output o = stride * m + r takes tap j = (r + padding) mod stride + stride * q
    from input m + (r + padding - j) / stride."""
    if not transposed:
        return tuple(j - padding for j in range(kernel_size)), (0,) * kernel_size
    phases = tuple((j - padding) % stride for j in range(kernel_size))
    return tuple((r + padding - j) // stride for j, r in enumerate(phases)), phases


def unet_plan(down_dims, action_dim: int, horizon: int = ROWS, kernel_size: int = 5) -> list[Launch]:
    """The launches of one ConditionalUnet1D denoising step (its __call__, FiLMs given), in order."""
    launches: list[Launch] = []

    def conv(param, sources, c_out, t, k=kernel_size, save=None):
        offsets, phases = taps(k, 1, k // 2, False)
        launches.append(Launch(param, tuple(sources), f"{param}/out", c_out, t, t, offsets, phases, save=save))
        return Source(f"{param}/out", c_out)

    def res_block(name, sources, channels, t):
        plain = len(sources) == 1 and sources[0] == Source(sources[0].buffer, sources[0].channels)
        x_in = sources[0].buffer if plain else f"{name}/in"  # the block's input, stored where a residual needs it
        h = conv(f"{name}/block0/Conv1d_0", sources, channels, t, save=None if plain else x_in)
        h = conv(f"{name}/block1/Conv1d_0", [Source(h.buffer, channels, f"{name}/block0/GroupNorm_0", name)],
                 channels, t)  # fmt: skip
        c_in = sum(s.channels for s in sources)
        residual = (
            conv(f"{name}/residual_conv", [Source(x_in, c_in)], channels, t, k=1).buffer
            if c_in != channels
            else x_in
        )
        return Source(h.buffer, channels, f"{name}/block1/GroupNorm_0", add=residual), x_in

    x, t, skips = Source("sample", action_dim), horizon, []
    n_down = len(down_dims) - 1
    for i, dim in enumerate(down_dims):
        x, _ = res_block(f"down{i}_res0", [x], dim, t)
        x, _ = res_block(f"down{i}_res1", [x], dim, t)
        if i < n_down:
            skip = f"down{i}_skip"
            offsets, phases = taps(3, 2, 1, False)
            param = f"down{i}_downsample"
            launches.append(Launch(param, (x,), f"{param}/out", dim, t, t // 2, offsets, phases, 2, 1, skip))
            skips.append(Source(skip, dim))
            x, t = Source(f"{param}/out", dim), t // 2
    x, mid_in = res_block("mid_res0", [x], down_dims[-1], t)
    skips.append(Source(mid_in, down_dims[-1]))  # the deepest level's output, stored as mid_res0's input
    x, _ = res_block("mid_res1", [x], down_dims[-1], t)
    for i, dim in enumerate(reversed(down_dims[:-1])):
        x, _ = res_block(f"up{i}_res0", [x, skips.pop()], dim, t)
        x, _ = res_block(f"up{i}_res1", [x], dim, t)
        offsets, phases = taps(4, 2, 1, True)
        param = f"up{i}_upsample"
        launches.append(Launch(param, (x,), f"{param}/out", dim, t, 2 * t, offsets, phases, 1, 2))
        x, t = Source(f"{param}/out", dim), 2 * t
    h = conv("final_block/Conv1d_0", [x], down_dims[0], t)
    conv("final_conv", [Source(h.buffer, down_dims[0], "final_block/GroupNorm_0")], action_dim, t, k=1)
    return launches


def mish(x: np.ndarray) -> np.ndarray:
    """unet1d.mish's formula in NumPy, so that the reference keeps float64 (unet1d.mish computes in float32)."""
    n = np.exp(np.minimum(x, 20.0))
    p = n * (n + 2.0)
    return x * p / (p + 2.0)


def lookup(params: dict, path: str) -> dict:
    """params["a"]["b"] for path "a/b"."""
    for key in path.split("/"):
        params = params[key]
    return params


def build_input(launch: Launch, buffers: dict, params: dict, films: dict, n_groups: int = 8) -> np.ndarray:
    """The launch's input, (ROWS, C_in) float64, rows at or past t_in zero."""
    parts = []
    for s in launch.sources:
        h = buffers[s.buffer][: launch.t_in, : s.channels].astype(np.float64)
        if s.norm:
            g = h.reshape(launch.t_in, n_groups, -1)
            mean = g.mean(axis=(0, 2), keepdims=True)
            var = np.maximum((g * g).mean(axis=(0, 2), keepdims=True) - mean**2, 0.0)
            norm = lookup(params, s.norm)
            h = ((g - mean) / np.sqrt(var + 1e-5)).reshape(h.shape) * norm["scale"] + norm["bias"]
            h = mish(h)
        if s.film:
            film = films[s.film]
            h = h * film[: s.channels] + film[s.channels :]
        if s.add:
            h = h + buffers[s.add][: launch.t_in, : s.channels]
        parts.append(h)
    x = np.zeros((ROWS, launch.c_in))
    x[: launch.t_in] = np.concatenate(parts, axis=-1)
    return x


def apply_launch(launch: Launch, x: np.ndarray, kernel: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """Output sums (ROWS, C_out) of the launch on input x (ROWS, C_in), by its taps (see Launch)."""
    y = np.zeros((ROWS, launch.c_out))
    rows = np.arange(ROWS)
    for j, (offset, phase) in enumerate(zip(launch.offsets, launch.phases)):
        src = launch.in_stride * rows + offset
        out = launch.out_stride * rows + phase
        ok = (src >= 0) & (src < launch.t_in) & (out < launch.t_out)
        y[out[ok]] += x[src[ok]] @ kernel[j]
    y[: launch.t_out] += bias
    return y


def run_plan(plan: list[Launch], params: dict, films: dict, sample: np.ndarray) -> dict:
    """Every buffer after running the plan in float64 on (T, Da) ``sample``: {name: (ROWS, C)}; the step's
    output is ``buffers["final_conv/out"][:T]``. films: {block: (2 C,)} as ConditionalUnet1D.films gives them."""
    buffers = {"sample": np.zeros((ROWS, sample.shape[1]))}
    buffers["sample"][: sample.shape[0]] = sample
    for launch in plan:
        x = build_input(launch, buffers, params, films)
        if launch.save:
            buffers[launch.save] = x
        p = lookup(params, launch.param)
        buffers[launch.out] = apply_launch(launch, x, np.asarray(p["kernel"], np.float64), np.asarray(p["bias"]))
    return buffers


# ---------------------------------------------------------------------------------------------------------------
# The GPU side (CuPy): the kernels of unet_kernels.cu driven by a plan.

# The kernels' layout, prepended to unet_kernels.cu as #defines (cuda_defines). PADR: shared rows before input row 0
# (the most negative tap offset, -2 at k = 5); AROWS: shared input rows, PADR + in_stride * 15 + the largest offset
# + 1 <= 2 + 30 + 1 + 1; STAGES: the default number of weight-tile buffers per block (STAGES - 1 in flight); MAXK:
# taps at most; MIN_BLOCKS: the default 8-warp blocks an SM that the kernels' registers must allow; SRC_LEN:
# description entries per source (x, gamma, beta, film, add, channels).
PADR, AROWS, STAGES, MAXK, MIN_BLOCKS = 2, 34, 3, 5, 2
DESC_LEN, SRC_LEN = 48, 6
FIELDS = [
    "W",
    "BIAS",
    "OUT",
    "SAVE",
    "NSRC",
    "CIN",
    "CIN_PAD",
    "COUT",
    "K",
    "TIN",
    "TOUT",
    "IN_STRIDE",
    "OUT_STRIDE",
    "KSLICE",
    "NGROUPS",
    "OFFSETS",
]
D = {name: 2 * SRC_LEN + i for i, name in enumerate(FIELDS)}  # the D_* indices of unet_kernels.cu
D["PHASES"], D["NPHASES"], D["SCALE"] = D["OFFSETS"] + MAXK, D["OFFSETS"] + 2 * MAXK, D["OFFSETS"] + 2 * MAXK + 1
# A second convolution of the same input in the same launch (residual_groups): its column tiles start at NX0.
D.update({name: D["SCALE"] + 1 + i for i, name in enumerate(["NX0", "W2", "BIAS2", "SCALE2", "OUT2", "COUT2"])})
assert max(D.values()) < DESC_LEN


def cuda_defines(stages: int = STAGES, skip: int = 0, min_blocks: int = MIN_BLOCKS) -> str:
    """The #defines unet_kernels.cu expects: the layout constants above (``stages`` weight-tile buffers,
    ``min_blocks`` 8-warp blocks an SM the registers must allow), the description row's indices, and ``skip``
    (profiling only: parts of each launch left out, see SKIP there)."""
    constants = {"PADR": PADR, "AROWS": AROWS, "STAGES": stages, "MAXK": MAXK, "SRC_LEN": SRC_LEN, "SKIP": skip,
                 "MIN_BLOCKS": min_blocks}  # fmt: skip
    constants.update({f"D_{name}": index for name, index in D.items()})
    return "".join(f"#define {name} {value}\n" for name, value in constants.items())


def cuda_include_dirs() -> list[str]:
    """Folders that hold CUDA's crt/mma.h (NVRTC needs it for the tensor-core API), where this machine has one."""
    import glob

    roots = ["/usr/local/cuda/include", "/usr/local/cuda/targets/x86_64-linux/include", *sorted(glob.glob(
        f"{sys.prefix}/lib/python3*/site-packages/nvidia/*/include"))]  # fmt: skip
    return [r for r in roots if Path(r, "crt", "mma.h").exists()]


def round_up(n: int, m: int) -> int:
    return -(-n // m) * m


WARPS = (1, 8)  # warps a block: each warp computes 16 output channels (the kernels unet_kernels.cu defines)


def warps_for(c_out: int, max_warps: int = 8) -> int:
    """Warps a block for a launch of c_out output channels: max_warps (1 or 8) from 128 channels up, else 1."""
    if max_warps not in WARPS:
        raise ValueError(f"max_warps={max_warps}: expected one of {WARPS}")
    return max_warps if c_out >= 128 else 1


def k_slice_for(launch: Launch, target_blocks: int, max_warps: int = 8) -> int:
    """Input channels per block: the multiple of 16 dividing every source's channels (the padded C_in for one
    source) whose grid comes nearest target_blocks, at most 512 (shared memory)."""
    widths = [round_up(s.channels, 16) for s in launch.sources]
    n_tiles = round_up(launch.c_out, 16) // (16 * warps_for(launch.c_out, max_warps))
    options = [k for k in range(16, 513, 16) if all(w % k == 0 for w in widths)]
    return min(options, key=lambda k: abs(np.log(n_tiles * sum(widths) / k / target_blocks)))


def residual_groups(plan: list[Launch]) -> list[tuple[int, ...]]:
    """The plan's launches grouped as CudaStep(merge_residuals=True) runs them: each residual block's 1x1
    residual convolution joins its block's first convolution, whose input it reads (the built input is the block's
    x_in), so one launch computes both; every other launch alone. Plan indices, in launch order."""
    first = {}  # block name -> (index of its first convolution, the buffer its input is stored in)
    for i, launch in enumerate(plan):
        if launch.param.endswith("/block0/Conv1d_0"):
            plain = len(launch.sources) == 1 and launch.sources[0] == Source(launch.sources[0].buffer, launch.c_in)
            first[launch.param.rsplit("/", 2)[0]] = i, launch.sources[0].buffer if plain else launch.save
    joined = {}  # first convolution's index -> its residual convolution's
    for i, launch in enumerate(plan):
        block = launch.param.removesuffix("/residual_conv")
        if block != launch.param and block in first:
            j, x_in = first[block]
            if launch.sources == (Source(x_in, launch.c_in),) and plan[j].c_out == launch.c_out:
                joined[j] = i
    return [(i, joined[i]) if i in joined else (i,) for i in range(len(plan)) if i not in joined.values()]


def pack_tiles(kernel: np.ndarray, n_tile: int) -> np.ndarray:
    """(k, C_in, C_out) -> (C_out / n_tile, C_in / 16, k, 16, n_tile), C_in a multiple of 16 and C_out of n_tile:
    each block's weight tile for one chunk of 16 input channels (all k taps) contiguous, and the chunks of a column
    tile one after another, so a block's weights are one contiguous range of memory."""
    k, c_in, c_out = kernel.shape
    tiles = kernel.reshape(k, c_in // 16, 16, c_out // n_tile, n_tile)
    return np.ascontiguousarray(tiles.transpose(3, 1, 0, 2, 4))


def pack_fragments(kernel: np.ndarray, n_tile: int) -> np.ndarray:
    """int8 (k, C_in, C_out) -> (C_out / n_tile, C_in / 16, k, n_tile / 16, 32, 8): pack_tiles' tiles with each
    warp's 16 x 16 block of a tap stored as what its 32 lanes multiply, 8 bytes a lane: the B fragments of PTX's
    mma.m16n8k16 for the block's two 8-column halves (input channels 2 (lane % 4) + 0, 1, 8, 9 of the chunk,
    output channel lane / 4 of the half)."""
    k, c_in, c_out = kernel.shape
    lanes = np.arange(32)
    rows = (2 * (lanes % 4)[:, None] + np.array([0, 1, 8, 9]))[:, None, :]  # (32, 1, 4)
    cols = ((lanes // 4)[:, None] + 8 * np.arange(2))[:, :, None]  # (32, 2, 1)
    tiles = kernel.reshape(k, c_in // 16, 16, c_out // n_tile, n_tile // 16, 16).transpose(3, 1, 0, 4, 2, 5)
    return np.ascontiguousarray(tiles[..., rows, cols].reshape(*tiles.shape[:4], 32, 8))


def smem_bytes(nw: int, k_slice: int, int8: bool, stages: int = STAGES) -> int:
    """Dynamic shared memory of a launch (bytes): the input slice and its four per-channel parameters, then bf16
    weight stages (row pitch as unet_kernels.cu's BLD), or room for the partial sums and int8 stages."""
    prologue = 2 * AROWS * (k_slice + 16) + 16 * k_slice
    if int8:
        return prologue + 2048 * nw + stages * MAXK * 16 * 16 * nw
    return prologue + stages * 2 * MAXK * 16 * (16 * nw + 8)


class CudaStep:
    """The plan's launches on the GPU: weights (bf16 bits, or int8 with the scale per output channel that
    ``int8_conv_kernels`` stores as kernel_scale), biases, GroupNorm and FiLM parameters as CuPy arrays, every
    activation buffer in one float32 arena that ``run`` zeroes before its launches.

    films: {block: (S, 2 C)}, the FiLMs of S denoising steps (one description table per step), held in one
    (S, F) float32 buffer ``film_arena`` whose columns follow ``film_names`` (refill it to run other FiLMs).
    ddim: None, or (S, 5) float32 coefficients (see ``ddim_coefficients``): then each step ends with the DDIM
    update of the sample buffer by the step's output, so S steps in a row are a whole DDIM sampler.
    stages: weight-tile buffers per block (stages - 1 tiles in flight while one is multiplied).
    max_warps: warps a block (8: 128 output channels a block; 1: 16, so 8x the blocks for the same split of the
    input channels), for launches of 128 output channels or more (``warps_for``).
    min_blocks: 8-warp blocks an SM that the kernels' registers must allow (unet_kernels.cu's MIN_BLOCKS).
    cu_path: another version of unet_kernels.cu to build (benchmarks' A/B timings in one process), or None.
    skip: profiling only (wrong outputs): the SKIP bits of unet_kernels.cu, parts of every launch left out.
    merge_residuals: each residual 1x1 convolution computed by its block's first launch (residual_groups), so a
    step of the two-view U-Net has 30 convolution launches instead of 35 (default; on an H100 the int8 step took
    0.260 ms against 0.269 with PDL, 0.331 against 0.344 without; benchmarks/NOTES.md, session 46).
    ``groups`` lists each launch's plan indices; ``grids`` each launch's (kind, grid, shared bytes, k_slice, weight
    bytes).
    """

    def __init__(
        self,
        plan: list[Launch],
        params: dict,
        films: dict,
        sample: np.ndarray,
        target_blocks: int,
        ddim: np.ndarray | None = None,
        stages: int = STAGES,
        max_warps: int = 8,
        min_blocks: int = MIN_BLOCKS,
        skip: int = 0,
        cu_path: str | None = None,
        merge_residuals: bool = True,
    ):
        import cupy as cp
        import ml_dtypes

        self.cp, self.plan = cp, plan
        kernels_cu = Path(cu_path or Path(__file__).parent / "unet_kernels.cu")
        source = cuda_defines(stages, skip, min_blocks) + kernels_cu.read_text()
        options = ("-std=c++17", *(f"-I{d}" for d in cuda_include_dirs()))
        self.kernels = {
            (nw, q): cp.RawKernel(source, f"conv_w{nw}{'_int8' if q else ''}", options=options)
            for nw in WARPS
            for q in (False, True)
        }
        self.zero = cp.RawKernel(source, "zero_arena", options=options)
        self.ddim_kernel = cp.RawKernel(source, "ddim_update", options=options)
        sizes = {}
        for launch in plan:
            sizes[launch.out] = launch.c_out
            if launch.save:
                sizes[launch.save] = launch.c_in
        offsets = np.cumsum([0] + [ROWS * c for c in sizes.values()])
        self.arena = cp.zeros(int(offsets[-1]), cp.float32)
        self.buffers = {
            n: self.arena[o : o + ROWS * c].reshape(ROWS, c) for (n, c), o in zip(sizes.items(), offsets)
        }
        f32 = lambda a: cp.asarray(np.asarray(a, np.float32))
        self.film_names = list(films)
        widths = [np.shape(films[n])[-1] for n in self.film_names]
        n_steps, n_films = len(films[self.film_names[0]]), sum(widths)
        # What a sampler's call refills, in one buffer (one copy): every step's FiLMs, then the sample
        self.inputs = cp.zeros(n_steps * n_films + ROWS * sample.shape[1], cp.float32)
        self.film_arena = self.inputs[: n_steps * n_films].reshape(n_steps, n_films)
        self.buffers["sample"] = self.inputs[n_steps * n_films :].reshape(ROWS, sample.shape[1])
        self.buffers["sample"][: sample.shape[0]] = cp.asarray(sample, cp.float32)
        self.film_columns = dict(zip(self.film_names, np.cumsum([0, *widths[:-1]]).tolist()))
        for name, width in zip(self.film_names, widths):
            column = self.film_columns[name]
            self.film_arena[:, column : column + width] = cp.asarray(films[name], cp.float32)
        self.ddim = None if ddim is None else f32(ddim)
        self.weights, launch_grids, self.norms = [], [], {}  # per plan launch: (kernel, bias, scale); its grid
        for launch in plan:
            p = lookup(params, launch.param)
            kernel = np.asarray(p["kernel"])
            int8 = kernel.dtype == np.int8
            k, c_in, c_out = kernel.shape
            nw = warps_for(c_out, max_warps)
            padded = np.zeros(
                (k, round_up(c_in, 16), round_up(c_out, 16 * nw)), kernel.dtype if int8 else np.float32
            )
            padded[:, :c_in, :c_out] = kernel
            if int8:  # stored biased, q + 128 (the kernel's widen_biased)
                tiles = pack_fragments(padded, 16 * nw).view(np.uint8) ^ np.uint8(0x80)
            else:
                tiles = pack_tiles(padded.astype(ml_dtypes.bfloat16).view(np.uint16), 16 * nw)
            self.weights.append((cp.asarray(tiles), f32(p["bias"]), f32(p["kernel_scale"]) if int8 else None))
            k_slice = k_slice_for(launch, target_blocks, max_warps)
            grid = (padded.shape[2] // (16 * nw), padded.shape[1] // k_slice)
            launch_grids.append(
                ((nw, int8), grid, smem_bytes(nw, k_slice, int8, stages), k_slice, kernel.size * tiles.itemsize)
            )
            for src in launch.sources:
                if src.norm:
                    norm = lookup(params, src.norm)
                    self.norms[src.norm] = (f32(norm["scale"]), f32(norm["bias"]))
        groups = residual_groups(plan) if merge_residuals else [(i,) for i in range(len(plan))]
        self.groups = []
        for group in groups:  # a residual convolution joins only a launch of its own kernel (warps, format)
            if all(launch_grids[r][0] == launch_grids[group[0]][0] for r in group[1:]):
                self.groups.append(group)
            else:
                self.groups += [(r,) for r in group]
        self.grids = []
        for group in self.groups:
            kind, (gx, gy), smem, k_slice, nbytes = launch_grids[group[0]]
            gx += sum(launch_grids[r][1][0] for r in group[1:])  # the second convolution's column tiles
            self.grids.append((kind, (gx, gy), smem, k_slice, nbytes + sum(launch_grids[r][4] for r in group[1:])))
        steps = range(len(self.film_arena))
        self.desc = cp.asarray(np.stack([self._descriptions(step) for step in steps]))  # (S, launches, DESC_LEN)
        for kern in self.kernels.values():
            kern.max_dynamic_shared_size_bytes = max(s for _, _, s, _, _ in self.grids)

    def _descriptions(self, step: int) -> np.ndarray:
        """(launches, DESC_LEN) int64: the description rows of denoising step ``step`` (its row of FiLMs)."""
        ptr = lambda a: 0 if a is None else a.data.ptr
        rows = []
        for group, (_, _, _, k_slice, _) in zip(self.groups, self.grids):
            launch, (w, bias, scale) = self.plan[group[0]], self.weights[group[0]]
            nx0, chunks, k = w.shape[:3]  # pack_tiles and pack_fragments: (C_out / N_t, C_in / 16, k, ...)
            d = np.zeros(DESC_LEN, np.int64)
            for i, s in enumerate(launch.sources):
                gamma, beta = self.norms[s.norm] if s.norm else (None, None)
                film = self.film_arena[step, self.film_columns[s.film] :] if s.film else None
                add = self.buffers[s.add] if s.add else None
                d[i * SRC_LEN : i * SRC_LEN + 5] = [
                    ptr(a) for a in (self.buffers[s.buffer], gamma, beta, film, add)
                ]
                d[i * SRC_LEN + 5] = s.channels
            d[D["W"]], d[D["BIAS"]], d[D["OUT"]] = ptr(w), ptr(bias), ptr(self.buffers[launch.out])
            d[D["SCALE"]] = ptr(scale)
            d[D["SAVE"]] = ptr(self.buffers[launch.save]) if launch.save else 0
            d[D["NSRC"]], d[D["CIN"]], d[D["CIN_PAD"]], d[D["COUT"]] = (
                len(launch.sources), launch.c_in, 16 * chunks, launch.c_out)  # fmt: skip
            d[D["K"]], d[D["TIN"]], d[D["TOUT"]] = k, launch.t_in, launch.t_out
            d[D["IN_STRIDE"]], d[D["OUT_STRIDE"]], d[D["KSLICE"]], d[D["NGROUPS"]] = (
                launch.in_stride, launch.out_stride, k_slice, 8)  # fmt: skip
            d[D["OFFSETS"] : D["OFFSETS"] + k] = launch.offsets
            d[D["PHASES"] : D["PHASES"] + k] = launch.phases
            d[D["NPHASES"]] = max(launch.phases) + 1
            d[D["NX0"]] = nx0
            for r in group[1:]:  # the residual convolution (at most one), from column tile nx0 on
                (w2, bias2, scale2), second = self.weights[r], self.plan[r]
                d[D["W2"]], d[D["BIAS2"]], d[D["SCALE2"]] = ptr(w2), ptr(bias2), ptr(scale2)
                d[D["OUT2"]], d[D["COUT2"]] = ptr(self.buffers[second.out]), second.c_out
            rows.append(d)
        return np.stack(rows)

    def launches(self, step: int = 0) -> list[tuple]:
        """Denoising step ``step``'s launches in order, each (kernel, grid, block, shared bytes, args): the arena
        zeroed, every convolution, then (with ddim) the DDIM update."""
        launches = [(self.zero, (264,), (256,), 0, (self.arena, np.int64(self.arena.size // 4)))]
        launches += [(self.kernels[kind], grid, (32 * kind[0],), smem, (self.desc[step, i],))
                     for i, (kind, grid, smem, _, _) in enumerate(self.grids)]  # fmt: skip
        if self.ddim is not None:
            sample = self.buffers["sample"]
            args = (self.buffers[self.plan[-1].out], sample, self.ddim[step], np.int64(sample.size))
            launches.append((self.ddim_kernel, (1,), (256,), 0, args))
        return launches

    def run(self, events=None, pdl: bool = False, step: int = 0):
        """Denoising step ``step``'s launches on the current stream. events: a list that receives an event after
        each launch but the first. pdl: launch with programmatic stream serialization (each launch starts
        copying its weights while the previous one finishes; cuda.bindings' cuLaunchKernelEx)."""
        cp = self.cp
        for n, launch in enumerate(self.launches(step)):
            submit(launch, pdl)
            if events is not None and n > 0:
                events.append(cp.cuda.Event())
                events[-1].record()


def submit(launch: tuple, pdl: bool = False) -> None:
    """One of CudaStep.launches' entries on the current stream (pdl: with programmatic stream serialization)."""
    import cupy as cp

    kernel, grid, block, smem, args = launch
    if pdl:
        launch_pdl(kernel, grid, block, smem, [a.data.ptr if isinstance(a, cp.ndarray) else int(a) for a in args])
    else:
        kernel(grid, block, args, shared_mem=smem)


def launch_pdl(kernel, grid, block, smem: int, args: list[int]) -> None:
    """kernel (a CuPy RawKernel) on the current stream with programmatic stream serialization; args: its
    parameters as 64-bit integers (pointers, or the arena's length)."""
    import ctypes

    import cupy as cp
    from cuda.bindings import driver

    config = driver.CUlaunchConfig()
    config.gridDimX, config.gridDimY, config.gridDimZ = (*grid, 1, 1)[:3]
    config.blockDimX, config.blockDimY, config.blockDimZ = block[0], 1, 1
    config.sharedMemBytes = smem
    config.hStream = driver.CUstream(cp.cuda.get_current_stream().ptr)
    attr = driver.CUlaunchAttribute()
    attr.id = driver.CUlaunchAttributeID.CU_LAUNCH_ATTRIBUTE_PROGRAMMATIC_STREAM_SERIALIZATION
    attr.value.programmaticStreamSerializationAllowed = 1
    config.attrs, config.numAttrs = [attr], 1
    types = tuple(ctypes.c_void_p if i == 0 else ctypes.c_longlong for i in range(len(args)))
    (err,) = driver.cuLaunchKernelEx(config, driver.CUfunction(kernel.kernel.ptr), (tuple(args), types), 0)
    if err != driver.CUresult.CUDA_SUCCESS:
        raise RuntimeError(f"cuLaunchKernelEx: {err}")


def ddim_coefficients(alphas_cumprod: np.ndarray, num_inference_steps: int, clip_sample: bool) -> np.ndarray:
    """(N, 5) float32: for each DDIM step in sampling order (diffusion.inference_timesteps), the ddim_update
    kernel's (1 / sqrt(abar_t), sqrt(1 - abar_t), sqrt(abar_prev), sqrt(1 - abar_prev), clip); abar_prev = 1
    after the last step, as diffusion.ddim_step has it."""
    from dp_jax.diffusion import inference_timesteps

    k = len(alphas_cumprod)
    t = inference_timesteps(k, num_inference_steps)
    prev = t - k // num_inference_steps
    abar = np.asarray(alphas_cumprod, np.float64)[t]
    abar_prev = np.where(prev >= 0, np.asarray(alphas_cumprod, np.float64)[np.maximum(prev, 0)], 1.0)
    clip = np.full(len(t), float(clip_sample))
    return np.stack(
        [1 / np.sqrt(abar), np.sqrt(1 - abar), np.sqrt(abar_prev), np.sqrt(1 - abar_prev), clip], axis=1
    ).astype(np.float32)


class CudaSampler:
    """A whole DDIM sampler on the kernels: S denoising steps, each followed by its DDIM update, captured once as
    one CUDA graph on a stream of its own. Call it with a sampler's inputs to get x_0.

    plan: unet_plan's launches; params: the denoiser's nested parameters (bf16-able float kernels, or int8 with
    kernel_scale); film_widths: {block: 2 C} in the column order of the films given to __call__; ddim: (S, 5)
    ddim_coefficients; sample_shape: (Tp, Da); target_blocks: grid size to aim each launch at (k_slice_for);
    pdl: programmatic dependent launches between the graph's kernels (on an H200 they took back ~45 of the ~55
    us a step that dependent launches cost; benchmarks/NOTES.md, session 35); merge_residuals: as CudaStep's.
    """

    def __init__(self, plan, params, film_widths: dict, ddim: np.ndarray, sample_shape, target_blocks: int = 264,
                 pdl: bool = True, merge_residuals: bool = True):  # fmt: skip
        import cupy as cp

        self.cp = cp
        films = {name: np.zeros((len(ddim), width), np.float32) for name, width in film_widths.items()}
        self.step = CudaStep(plan, params, films, np.zeros(sample_shape, np.float32), target_blocks, ddim=ddim,
                             merge_residuals=merge_residuals)  # fmt: skip
        self.stream = cp.cuda.Stream(non_blocking=True)
        with self.stream:
            self.stream.begin_capture()
            for i in range(len(ddim)):
                self.step.run(pdl=pdl, step=i)
            self.graph = self.stream.end_capture()

    def __call__(self, inputs) -> np.ndarray:
        """inputs: (S * F + Tp * Da,) float32, every step's FiLMs (S, F; blocks side by side in film_widths' order)
        then x_T (Tp, Da), as `dp_jax.runtime`'s prelude returns them (one array: one DLPack import and one copy a
        call). A NumPy array or a device array that CuPy takes through DLPack (a JAX array on this GPU, computed or
        not: CuPy hands DLPack its stream, and the copy waits there for JAX's computation, the host does not).
        Returns x_0, (Tp, Da) float32 on the host."""
        cp, step = self.cp, self.step
        with self.stream:
            step.inputs[...] = cp.asarray(inputs) if isinstance(inputs, np.ndarray) else cp.from_dlpack(inputs)
            self.graph.launch(self.stream)
            x0 = cp.asnumpy(step.buffers["sample"], stream=self.stream)
            self.stream.synchronize()
        return x0
