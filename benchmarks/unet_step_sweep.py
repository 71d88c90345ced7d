r"""The two-view U-Net's batch-1 denoising step: XLA against the Triton kernels of dp_jax.models.unet1d_pallas,
over a grid of kernel settings, on one GPU.

  python benchmarks/unet_step_sweep.py [--chunks=128,256] [--warps=4,8] [--stages=3] [--programs=128,512] \
      [--calls=50] [--out=sweep.json] [--commit=SHA]

Each row times one jitted call of 16 denoising steps in a ``lax.scan`` (as the exported sampler runs them, without
the DDIM arithmetic) with random weights in bf16 and every block's FiLM precomputed, and reports ms per step
(median over --calls calls). The first rows check numerics on this GPU: the Triton U-Net against the Flax module
in float32 and in bfloat16 (largest difference over the output's largest magnitude, one step).
"""

from __future__ import annotations

import functools
import itertools
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import jax.numpy as jnp
import numpy as np
from absl import flags

from configs import square
from dp_jax import cli, train
from dp_jax.models import unet1d_pallas
from dp_jax.models.unet1d import ConditionalUnet1D

_CHUNKS = flags.DEFINE_list("chunks", ["128", "256"], "max_chunk values (input channels per loop step).")
_WARPS = flags.DEFINE_list("warps", ["4", "8"], "Triton warps per program.")
_STAGES = flags.DEFINE_list("stages", ["3"], "Triton software-pipelining stages.")
_PROGRAMS = flags.DEFINE_list(
    "programs", ["128", "512"], "target_programs values (split-K until about this many)."
)
_CALLS = flags.DEFINE_integer("calls", 50, "Timed calls per row (after 3 warm-up calls).")
_OUT = flags.DEFINE_string("out", None, "JSON output path (rewritten after every row).")
_COMMIT = flags.DEFINE_string("commit", "unknown", "Git commit of the code that ran.")
_INTERPRET = flags.DEFINE_bool(
    "interpret", False, "Pallas' interpreter (runs on a CPU; its timings mean nothing)."
)

STEPS = 16
ACTION_DIM = 10
COND_DIM = 2 * (2 * 64 + 9)  # To=2 steps of two views' SpatialSoftmax features and 9 low-dim values


def setup(dtype):
    """(net, params, packed films (16, 1, F), films dict, sample (1, 16, 10)) with random weights."""
    u = square.get_config("image").policy.unet
    net = ConditionalUnet1D(tuple(u.down_dims), u.kernel_size, u.n_groups, u.diffusion_step_embed_dim, dtype)
    x = jax.random.normal(jax.random.PRNGKey(1), (1, 16, ACTION_DIM))
    cond = jax.random.normal(jax.random.PRNGKey(2), (1, COND_DIM))
    params = jax.jit(net.init)(jax.random.PRNGKey(0), x, jnp.zeros((1,), jnp.int32), cond)["params"]
    steps = jnp.arange(STEPS)[::-1] * 6
    films = jax.jit(jax.vmap(lambda t: net.films(params, t[None], cond)))(steps)  # {block: (16, 1, 2C)}
    return net, params, films, x


def scan_steps(step_fn, films, x):
    """16 denoising steps in one scan; each feeds its output back in (a stand-in for the sampler's update)."""
    return jax.lax.scan(lambda x, f: (step_fn(x, f).astype(x.dtype), None), x, films)[0]


def time_call(fn, *args) -> float:
    for _ in range(3):
        jax.block_until_ready(fn(*args))
    ms = []
    for _ in range(_CALLS.value):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ms.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(ms))


def main(argv):
    del argv
    result = {**train.provenance(_COMMIT.value), "rows": []}

    def add(row):
        result["rows"].append(row)
        print(
            "  ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()), flush=True
        )
        if _OUT.value:
            train.write_json_atomic(Path(_OUT.value), result)

    for dtype in (jnp.float32, jnp.bfloat16):  # numerics: one step against the Flax module
        net, params, films, x = setup(dtype)
        one = jax.tree.map(lambda f: f[0], films)
        want = jax.jit(lambda p, x, f, net=net: net.apply({"params": p}, x, None, None, films=f))(params, x, one)
        fused = functools.partial(
            unet1d_pallas.denoise, down_dims=net.down_dims, n_groups=net.n_groups, dtype=dtype,
            interpret=_INTERPRET.value,
        )  # fmt: skip
        got = jax.jit(fused)(
            unet1d_pallas.prepare(params, ACTION_DIM), x, unet1d_pallas.pack_films(one, net.down_dims)
        )
        scale = float(jnp.abs(want.astype(jnp.float32)).max())
        diff = float(jnp.abs(got.astype(jnp.float32) - want.astype(jnp.float32)).max())
        add({"check": jnp.dtype(dtype).name, "max_abs_diff_over_max_abs": diff / scale})

    net, params, films, x = setup(jnp.bfloat16)
    params = jax.tree_util.tree_map_with_path(  # kernels in bf16, as the exported policy takes them
        lambda p, w: w.astype(jnp.bfloat16) if jax.tree_util.keystr(p).endswith("['kernel']") else w, params
    )
    xla = jax.jit(lambda p, f, x: scan_steps(lambda x, f: net.apply({"params": p}, x, None, None, films=f), f, x))
    add({"denoiser": "xla", "ms_per_step": time_call(xla, params, films, x) / STEPS})
    prepared = unet1d_pallas.prepare(params, ACTION_DIM)
    packed = unet1d_pallas.pack_films(films, net.down_dims)
    grid = itertools.product(*(map(int, f.value) for f in (_CHUNKS, _WARPS, _STAGES, _PROGRAMS)))
    for chunk, warps, stages, programs in grid:
        fused = functools.partial(
            unet1d_pallas.denoise, down_dims=net.down_dims, n_groups=net.n_groups, dtype=jnp.bfloat16,
            max_chunk=chunk, num_warps=warps, num_stages=stages, target_programs=programs, interpret=_INTERPRET.value,
        )  # fmt: skip
        fn = jax.jit(lambda p, f, x, fused=fused: scan_steps(lambda x, f: fused(p, x, f), f, x))
        row = {"denoiser": "triton", "max_chunk": chunk, "num_warps": warps, "num_stages": stages,
               "target_programs": programs}  # fmt: skip
        try:
            add({**row, "ms_per_step": time_call(fn, prepared, packed, x) / STEPS})
        except (
            jax.errors.JaxRuntimeError,
            ValueError,
        ) as e:  # a setting Triton cannot compile is a row, not a stop
            add({**row, "error": str(e).splitlines()[0][:200]})


if __name__ == "__main__":
    cli.run(main)
