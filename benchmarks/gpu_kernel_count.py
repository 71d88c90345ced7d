r"""Kernels XLA emits for an H100, counted on a machine without a GPU (deviceless compilation).

  python3 -m venv /tmp/cudavenv && /tmp/cudavenv/bin/pip install -e ".[cuda]" h5py   # tested: jax[cuda12]==0.10.2
  /tmp/cudavenv/bin/python benchmarks/gpu_kernel_count.py --dataset_dir=.carry --variants=keypoint,image,two_view \
      [--nodenoise] [--policy_call] [--kernel_prelude] [--buffer_conflicts] [--out=benchmarks/results/gpu_kernel_counts.json]

The CUDA plugin goes in its own virtual environment: no GPU or driver is needed to compile, but in the dev
environment it would make every JAX process probe for a GPU. At small batch a step's time on the GPU follows its
kernel count more than its FLOPs or bytes (benchmarks/NOTES.md), so this is the quick check of a change before a
GPU run. Each row compiles one bf16 training step of a benchmarks/train_throughput.py variant (steps_per_call 1)
for an H100 described by TARGET_CONFIG and counts the kernels in the optimized HLO: every fusion, library call
(cuBLAS, cuDNN) and copy outside fused computations, loop bodies counted once. Two last rows count one denoising
step of the two-view image U-Net at batch 1 (every FiLM precomputed, as the exported policy runs it), with bf16
and with int8 conv kernels (--nodenoise skips both); --policy_call adds the policy's whole batch-1 call as
`dp_jax.export` exports it (encoders, FiLMs, the sampler loop's body once); --kernel_prelude adds the CUDA-kernel
backend's prelude with the views' ResNets one after the other and batched (`write_artifact(prelude_batch_views=)`).
Without a device there is no autotuning, so GEMM tilings (split-K or not) are XLA's defaults: one denoising step
counted 131 kernels here and ~133 in an H100 trace.

Each row also carries a model of the step's time on an H100 (trace_summary.kernel_model): every launch takes the
longest of its bytes at the copy bandwidth, its dot FLOPs at the bf16 matrix rate and a fixed cost per launch
(trace_summary.MODEL), and the step the sum. It ignores caches, overlap and cuDNN's FLOPs, so it ranks where time
goes rather than predicting it. `critical_path_ms` is the same launches' longest chain of dependencies
(trace_summary.critical_path): what the step would take under the model if every kernel started as soon as its
operands were ready, however many ran at once. --buffer_conflicts adds `critical_path_with_buffers_ms`: the same chain
with an edge wherever two kernels touch overlapping bytes of one buffer and one of them writes, from XLA's buffer
assignment, which is how XLA derives the edges of a concurrent command buffer.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

# With JAX_PLATFORMS=cpu the CUDA plugin loads only for the topology below, instead of failing at cuInit.
os.environ["JAX_PLATFORMS"] = "cpu"
sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parent)]

import jax
import jax.numpy as jnp
from absl import app, flags
from jax.experimental import topologies
from jax.experimental.layout import Format, Layout
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P
from trace_summary import MODEL, buffer_accesses, critical_path, kernel_model
from train_throughput import _COMMIT, _DTYPES, _OUT, _SET, _VARIANTS, override, variant_config
from two_view_policy import two_view_policy

from configs import square
from dp_jax import datasets, train, training
from dp_jax.export import make_prelude, prelude_weights
from dp_jax.models.unet1d import ConditionalUnet1D, int8_conv_kernels
from dp_jax.policy import DiffusionPolicy
from dp_jax.runtime import packed_weights, sampler_inputs

_DENOISE = flags.DEFINE_bool(
    "denoise", True, "Also count one batch-1 denoising step of the two-view U-Net (bf16 and int8 kernels)."
)
_POLICY_CALL = flags.DEFINE_bool(
    "policy_call", False, "Also count the whole batch-1 call of the two-view bf16 DDIM-16 policy."
)
_BUFFER_CONFLICTS = flags.DEFINE_bool(
    "buffer_conflicts",
    False,
    "Also give each training step's longest chain with the edges buffer reuse adds (critical_path's buffers).",
)
_KERNEL_PRELUDE = flags.DEFINE_bool(
    "kernel_prelude",
    False,
    "Also count the two-view policy's CUDA-kernel prelude, views one at a time and batched.",
)

# An H100 SXM as XLA's GPU compiler sees it (stream_executor GpuTargetConfig, text format).
TARGET_CONFIG = """
gpu_device_info {
  threads_per_block_limit: 1024 threads_per_warp: 32 shared_memory_per_block: 49152
  shared_memory_per_core: 233472 threads_per_core_limit: 2048 core_count: 132 fpus_per_core: 128
  block_dim_limit_x: 2147483647 block_dim_limit_y: 65535 block_dim_limit_z: 65535
  memory_bandwidth: 3352320000000 l2_cache_size: 52428800 clock_rate_ghz: 1.98
  device_memory_size: 84929347584 shared_memory_per_block_optin: 232448
  cuda_compute_capability { major: 9 } registers_per_core_limit: 65536 registers_per_block_limit: 65536
}
platform_name: "CUDA"
dnn_version_info { major: 9 minor: 7 }
runtime_version { major: 12 minor: 8 patch: 0 }
device_description_str: "NVIDIA H100 80GB HBM3"
"""


# The two-view policy's condition: To=2 steps of two views' 64-wide SpatialSoftmax features (32 keypoints, x and y)
# and 9 low-dim values.
TWO_VIEW_COND_DIM = 2 * (2 * 64 + 9)


def h100_mesh() -> jax.sharding.Mesh:
    topology = topologies.get_topology_desc(platform="cuda", target_config=TARGET_CONFIG, topology="1x1x1")
    return topologies.make_mesh(topology, (1,), ("data",))


def on_mesh(tree, mesh):
    """Abstract arrays (ShapeDtypeStruct) of tree's leaves, replicated on mesh."""
    sharding = NamedSharding(mesh, P())
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), tree)


def train_step_hlo(variant: str, dtype: str, mesh) -> tuple[str, dict | None]:
    """The compiled step's HLO text, and with --buffer_conflicts its buffer_accesses (else None)."""
    with tempfile.TemporaryDirectory() as tmp:
        config = variant_config(variant, dtype, tmp)
        config.train.steps_per_call = 1
        data = datasets.load_training_data(config)
    policy = DiffusionPolicy.from_config(config, data.stats, data.action_dim)
    optimizer = training.make_optimizer(config)
    init = lambda r: training.create_train_state(policy, optimizer, r, data.example_obs)
    state = jax.eval_shape(init, jax.random.PRNGKey(0))
    step = training.make_train_step(policy, optimizer, config, mesh)
    lowered = step.lower(on_mesh(state, mesh), on_mesh(data.device_data, mesh))
    if not _BUFFER_CONFLICTS.value:
        return lowered.compile().as_text(), None
    with tempfile.TemporaryDirectory() as dump:
        hlo = lowered.compile(compiler_options={"xla_dump_to": dump}).as_text()
        (assignment,) = Path(dump).glob("*after_optimizations-buffer-assignment.txt")
        (values,) = Path(dump).glob("*after_optimizations-buffer-assignment-values.txt")
        return hlo, buffer_accesses(assignment.read_text(), values.read_text())


def two_view_policy_config():
    """configs/square.py:image's policy config with the --set overrides (e.g. policy.unet.norm_impl=flax)."""
    return override(square.get_config("image"), _SET.value).policy


def denoise_step_hlo(mesh, int8: bool = False) -> str:
    """One batch-1 denoising step of the two-view U-Net, weights in bf16 as exported (int8: its conv kernels int8
    with their scales, as `dp_jax.export --quantize=int8` stores them)."""
    u = two_view_policy_config().unet
    net = ConditionalUnet1D(
        tuple(u.down_dims), u.kernel_size, u.n_groups, u.diffusion_step_embed_dim, jnp.bfloat16,
        conv_impl=u.conv_impl, norm_impl=u.norm_impl,
    )  # fmt: skip
    x = jnp.zeros((1, 16, 10))
    params = jax.eval_shape(
        lambda: net.init(jax.random.PRNGKey(0), x, jnp.zeros((1,), jnp.int32), jnp.zeros((1, TWO_VIEW_COND_DIM)))
    )["params"]
    if int8:
        params = jax.eval_shape(int8_conv_kernels, params)
    params = jax.tree.map(  # as exported: bf16, but int8 kernels stay int8
        lambda p: p if p.dtype == jnp.int8 else jax.ShapeDtypeStruct(p.shape, jnp.bfloat16), params
    )
    films = {name: jax.ShapeDtypeStruct((1, 2 * dim), jnp.bfloat16) for name, dim in net.residual_blocks()}

    def step(params, films, x):
        return net.apply({"params": params}, x, None, None, films=films)

    abstract = on_mesh((params, films, jax.ShapeDtypeStruct(x.shape, jnp.float32)), mesh)
    return jax.jit(step).lower(*abstract).compile().as_text()


def policy_call_hlo(mesh) -> str:
    """The whole batch-1 call of the two-view 96x96 bf16 DDIM-16 policy that infer_latency.py times: encoders,
    FiLMs and sampler loop, as `dp_jax.export` exports it, with the weights in the layouts XLA picks (as
    `dp_jax.runtime` places them); its loop body is counted once."""
    p = two_view_policy_config()
    policy, obs_spec, n_obs = two_view_policy(
        (96, 96), "bfloat16", p.unet.conv_impl, p.unet.norm_impl, p.encoder_norm_impl
    )
    obs = {k: jax.ShapeDtypeStruct((1, n_obs, *s), d) for k, (s, d) in obs_spec.items()}
    params = jax.eval_shape(policy.init, jax.random.PRNGKey(0), obs)
    params = jax.tree.map(lambda p: jax.ShapeDtypeStruct(p.shape, jnp.bfloat16), params)  # as exported
    call = lambda p, o, key: policy.predict_action(p, o, key, "ddim", 16)["action"]
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    sharding = NamedSharding(mesh, P())
    weights = jax.tree.map(lambda _: Format(Layout.AUTO, sharding), params)
    call = jax.jit(call, in_shardings=(weights, sharding, sharding))
    return call.lower(*on_mesh((params, obs, key), mesh)).compile().as_text()


def kernel_prelude_hlo(mesh, batch_views: bool, pack: str = "none") -> str:
    """The two-view 96x96 bf16 DDIM-16 policy's kernel prelude (encoders, every step's FiLM, x_T) as
    ``dp_jax.export`` writes it with ``unet_kernels``, its weights as ``dp_jax.runtime`` passes them: the views'
    ResNets one after the other, the weights one array each (pack "none") or one flat buffer per dtype that the call
    slices (pack "all", the GPU default); or as one vmapped ResNet (``prelude_batch_views``) on the weights
    `export.prelude_weights` made once (pack not used)."""
    p = two_view_policy_config()
    policy, obs_spec, n_obs = two_view_policy(
        (96, 96), "bfloat16", p.unet.conv_impl, p.unet.norm_impl, None, "im2col"
    )
    obs = {k: jax.ShapeDtypeStruct((1, n_obs, *s), d) for k, (s, d) in obs_spec.items()}
    params = jax.eval_shape(policy.init, jax.random.PRNGKey(0), obs)
    params = jax.tree.map(lambda p: jax.ShapeDtypeStruct(p.shape, jnp.bfloat16), params)  # as exported
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    if batch_views:
        weights = jax.eval_shape(lambda p: prelude_weights(policy, p), params)
        prelude = make_prelude(policy, 16, params)
    elif pack == "none":
        weights, prelude = params, make_prelude(policy, 16)
    else:
        leaves, treedef = jax.tree.flatten(params)
        prelude = lambda flat, obs, key: make_prelude(policy, 16)(jax.tree.unflatten(treedef, flat), obs, key)
        prelude, others, flats = packed_weights(prelude, leaves, pack)
        weights = (others, flats)
    prelude = sampler_inputs(prelude)  # as the runtime calls it
    return jax.jit(prelude).lower(*on_mesh((weights, obs, key), mesh)).compile().as_text()


def row(what: str, dtype: str, hlo: str, buffers: dict | None = None) -> dict:
    r = {"what": what, "dtype": dtype, **kernel_model(hlo), **critical_path(hlo)}
    if buffers is not None:
        r["critical_path_with_buffers_ms"] = critical_path(hlo, buffers)["critical_path_ms"]
    return r


def print_row(r: dict) -> None:
    top = ", ".join(f"{kind.split(':')[-1]} {ms:.2f}" for kind, ms in list(r["modeled_ms_by_kind"].items())[:3])
    print(
        f"{r['what']:28s} {r['dtype']:9s} {r['kernels']:5d} kernels {r['gb']:6.2f} GB {r['tflop']:6.3f} TFLOP "
        f"model {r['modeled_ms']:6.2f} ms ({r['launches_at_launch_cost']} at the launch cost; {top}); "
        f"longest dependency chain {r['critical_path_ms']:.2f} ms"
        + (
            f", {r['critical_path_with_buffers_ms']:.2f} with buffer reuse"
            if "critical_path_with_buffers_ms" in r
            else ""
        ),
        flush=True,
    )


def main(argv):
    del argv
    mesh = h100_mesh()
    rows = []
    for variant in _VARIANTS.value:
        for dtype in _DTYPES.value:
            rows.append(row(f"train step {variant}", dtype, *train_step_hlo(variant, dtype, mesh)))
            print_row(rows[-1])
    if _POLICY_CALL.value:
        rows.append(row("policy call two_view b=1", "bfloat16", policy_call_hlo(mesh)))
        print_row(rows[-1])
    if _KERNEL_PRELUDE.value:
        for batch_views, pack in ((False, "none"), (False, "all"), (True, "none")):
            what = "kernel prelude b=1 batched" if batch_views else f"kernel prelude b=1 pack {pack}"
            rows.append(row(what, "bfloat16", kernel_prelude_hlo(mesh, batch_views, pack)))
            print_row(rows[-1])
    if _DENOISE.value:
        rows.append(row("denoise step two_view b=1", "bfloat16", denoise_step_hlo(mesh)))
        print_row(rows[-1])
        rows.append(row("denoise step two_view b=1 int8", "bfloat16", denoise_step_hlo(mesh, int8=True)))
        print_row(rows[-1])
    result = {
        **train.provenance(_COMMIT.value),
        "device": "NVIDIA H100 80GB HBM3 (deviceless compilation, no autotuning)",
        "model": MODEL,
        "rows": rows,
    }
    if _OUT.value:
        train.write_json_atomic(Path(_OUT.value), result)


if __name__ == "__main__":
    flags.FLAGS.set_default("dtypes", ["bfloat16"])
    app.run(main)
