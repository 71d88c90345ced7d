r"""Batch-1 inference latency of the exported two-view image CNN policy, as a robot host runs it.

  python benchmarks/infer_latency.py [--calls=300] [--samplers=ddim16,ddim10,ddpm100] [--dtypes=float32,bfloat16] \
      [--unrolls=1,16] [--quantize=none,int8] [--norm_impls=flax,dot_sums] [--encoder_conv_impls=im2col,xla] \
      [--packs=none,vectors,all] [--obs_transfers=arrays,buffer,pinned_buffer] \
      [--host_outputs=pinned,device] [--throughput_batch=256] [--out=latency.json] \
      [--backends=xla,unet_kernels] [--kernel_obs_transfers=fixed_buffer] [--prelude_batch_views=0,1] \
      [--merge_residuals=0,1] [--commit=SHA]

The policy is the robomimic image CNN of configs/square.py:image (two ResNet-18 views with GroupNorm and
SpatialSoftmax, eef pose + gripper, the 512/1024/2048 U-Net, 10-dim actions) with freshly initialised weights:
latency does not depend on their values. Two camera sizes: 96x96 views (center crop 84x84) and 240x320 views
(crop 216x288, the paper's real-robot setting). Each is written with ``dp_jax.export.write_artifact`` for this
machine's platform, loaded with ``dp_jax.runtime.ExportedPolicy`` and timed per call, host to host: uint8 images
and float32 state in, the (1, Ta, 10) action chunk back on the host. ``--quantize=int8`` exports the U-Net's
convolution kernels as int8 (``dp_jax.models.unet1d.int8_conv_kernels``). ``--throughput_batch`` also times one call
at that batch (actions/s, the evaluation setting). ``--backends=xla,unet_kernels`` also exports the DDIM settings
with ``unet_kernels`` and times `dp_jax.runtime`'s kernel backend on the same artifact, its actions beside the XLA
function's (max_abs_diff_vs_xla); ``--kernel_obs_transfers`` gives those rows observation transfers of their own,
``--prelude_batch_views=0,1`` exports the kernel prelude with the views' ResNets one after the other and as one
(``write_artifact(prelude_batch_views=)``; the xla rows come from the first artifact, the function being the same)
and ``--merge_residuals=0,1`` loads the kernel backend both ways (``ExportedPolicy(merge_residuals=)``).
``--packs=none,vectors,all`` times each backend with each of the runtime's
weight packings (``ExportedPolicy(pack=)``: fewer arguments a call), ``--obs_transfers=arrays,buffer,pinned_buffer``
with the observations sent one array at a time, as one buffer or as one buffer in pinned host memory
(``ExportedPolicy(obs_transfer=)``), ``--host_outputs=pinned,device`` with the actions written to pinned host memory
or left on the device (``ExportedPolicy(host_output=)``), and
``--encoder_conv_impls=im2col,xla`` with the ResNets exported as matrix products or convolution ops
(``write_artifact(encoder_conv_impl=)``). Each row carries its floor (``count_limits.weight_stream_floor_ms``: the
sampler's steps each reading every denoiser weight once, in the compute dtype or as int8 kernels, at an H100's copy
bandwidth) and p50's fraction of it; a throughput row also the floor of its batch's call (the larger of the call's
FLOPs at the bf16 matrix rate and the weight stream, ``count_limits.sampler_call_floor_ms``) as actions/s, and the
fraction of it reached. ``--trace`` profiles 3 batch-1 calls per setting and lists the GPU
kernels that take the most device time (the row's "trace": device ms per call by stream and by kernel;
"top_kernels": each beside the shapes and bytes of its HLO instruction and the bandwidth that makes).
"""

from __future__ import annotations

import functools
import itertools
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import numpy as np
from absl import flags
from count_limits import (
    WEIGHT_WIDTHS,
    denoiser_weight_bytes,
    sampler_call_floor_ms,
    sampler_call_flops,
    weight_stream_floor_ms,
)
from trace_summary import kinds_line, top_kernels, trace_summary
from two_view_policy import CROPS, make_policy, random_obs

from dp_jax import cli, train
from dp_jax.export import write_artifact
from dp_jax.runtime import ExportedPolicy

_CALLS = flags.DEFINE_integer("calls", 300, "Timed batch-1 calls per setting (after 5 warm-up calls).")
_SAMPLERS = flags.DEFINE_list("samplers", ["ddim16", "ddim10", "ddpm100"], "<ddim|ddpm><steps> settings.")
_DTYPES = flags.DEFINE_list("dtypes", ["float32", "bfloat16"], "Compute dtypes (weights stay float32).")
_UNROLLS = flags.DEFINE_list("unrolls", ["1"], "Denoising steps per sampler-loop iteration (16: no loop).")
_QUANTIZE = flags.DEFINE_list("quantize", ["none"], "Weight formats: none (kernels in the compute dtype), int8.")
_SIZES = flags.DEFINE_list("sizes", ["96x96", "240x320"], "Camera image sizes HxW.")
_CONV_IMPLS = flags.DEFINE_list("conv_impls", ["im2col"], "U-Net convolution impls (im2col, shift_add).")
_ENCODER_CONV_IMPLS = flags.DEFINE_list(
    "encoder_conv_impls",
    ["im2col"],
    "ResNet convolution impls (im2col: matrix products, the export's default; xla).",
)
_NORM_IMPLS = flags.DEFINE_list("norm_impls", ["dot_sums"], "U-Net GroupNorm + Mish impls (flax, dot_sums).")
_BACKENDS = flags.DEFINE_list(
    "backends", ["xla"], "Runtime backends: xla, unet_kernels (DDIM settings; batch 1; CUDA and CuPy)."
)
_PACKS = flags.DEFINE_list("packs", ["none"], "Runtime weight packings (dp_jax.runtime.PACKS).")
_OBS_TRANSFERS = flags.DEFINE_list(
    "obs_transfers",
    ["buffer"],
    "How a call's observations reach the device: buffer (one copy, ExportedPolicy's default), arrays (one each), "
    "pinned_buffer (one buffer in pinned host memory, copied by the call), fixed_buffer (unet_kernels rows only: one "
    "device buffer that every call reads).",
)
_HOST_OUTPUTS = flags.DEFINE_list(
    "host_outputs", ["pinned"], "Where the call writes its actions: pinned (host memory, the default), device."
)
_KERNEL_OBS_TRANSFERS = flags.DEFINE_list(
    "kernel_obs_transfers", None, "The unet_kernels rows' observation transfers (default: --obs_transfers)."
)
_BATCH_VIEWS = flags.DEFINE_list(
    "prelude_batch_views",
    ["1"],
    "unet_kernels artifacts: write_artifact(prelude_batch_views=) 0 and/or 1 (1: the default).",
)
_MERGE_RESIDUALS = flags.DEFINE_list(
    "merge_residuals",
    ["1"],
    "unet_kernels rows with ExportedPolicy(merge_residuals=) 0 and/or 1 (1: the default).",
)
_THROUGHPUT_BATCH = flags.DEFINE_integer("throughput_batch", 256, "Batch of the throughput call; 0 skips it.")
_TRACE = flags.DEFINE_bool("trace", False, "Profile 3 batch-1 calls per setting; list the top kernels.")
_OUT = flags.DEFINE_string("out", None, "JSON output path.")
_COMMIT = flags.DEFINE_string("commit", "unknown", "Git commit of the code that ran.")
_MERGE_INTO = flags.DEFINE_string(
    "merge_into", None, "IN:OUT: copy the deploy_latency.json at IN to OUT with the DDIM-16 figures added."
)


def time_calls(fn, obs: dict, calls: int) -> np.ndarray:
    """Wall-clock ms of each fn(obs, key_data) call, a fresh key each (fn returns its result computed: the
    policy's actions on the host, or the prelude's device arrays ready)."""
    for i in range(5):
        fn(obs, np.array([0, i], np.uint32))
    ms = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        fn(obs, np.array([1, i], np.uint32))
        ms[i] = (time.perf_counter() - t0) * 1e3
    return ms


def kernel_phases(exported: ExportedPolicy, obs: dict, calls: int) -> dict:
    """Where a "unet_kernels" call's time goes: p50 ms of its prelude (the XLA part: encoders, FiLMs, x_T, until
    computed) and of its sampler graph alone (the CUDA graph, its input copies and x_0 back to the host)."""
    inputs = exported.prelude(obs, np.array([5, 0], np.uint32))
    prelude_ms = time_calls(exported.prelude, obs, calls)
    sampler_ms = time_calls(lambda *_: exported.sampler(inputs), obs, calls)
    return {"prelude_p50_ms": float(np.median(prelude_ms)), "sampler_p50_ms": float(np.median(sampler_ms))}


def trace_and_throughput(row: dict, exported: ExportedPolicy, obs_spec: dict, n_obs: int, rng, backend: str):
    """Adds --trace's device profile and --throughput_batch's actions/s (XLA backend only) to the row."""
    if _TRACE.value:
        obs, key = random_obs(obs_spec, 1, n_obs, rng), np.array([3, 0], np.uint32)
        row["trace"] = trace_summary(functools.partial(exported, obs, key), calls=3, top=40)
        if backend == "xla":
            row["top_kernels"] = top_kernels(row["trace"], exported.compiled_text(obs, key))
        print(f"device ms per call by stream: {row['trace']['lines']}, kernels: {row['trace']['events']}")
        print(f"by kind: {kinds_line(row['trace'])}")
        for k in row.get("top_kernels", [])[:15]:
            seen = f"{k['bytes'] / 1e6:7.1f} MB {k['gb_per_s']:5.0f} GB/s" if "bytes" in k else ""
            print(f"  {k['us']:7.1f} us x{k['count']:<4d} {k['name'][:60]:60s} {seen}")
    b = _THROUGHPUT_BATCH.value
    if b and backend == "xla":
        big = random_obs(obs_spec, b, n_obs, rng)
        exported(big, np.array([2, 0], np.uint32))  # compile for this batch
        t0 = time.perf_counter()
        actions = exported(big, np.array([2, 1], np.uint32))
        dt = time.perf_counter() - t0
        row.update(throughput_batch=b, throughput_actions_per_s=actions.shape[0] * actions.shape[1] / dt)


def summarize(rows: list[dict], platform: str) -> tuple[dict, dict]:
    """(best, result): the fastest DDIM-16 p50/p99 per camera size under deploy_latency.json's key names, and the
    whole result file's contents."""
    best = {}
    for size, name in (((96, 96), "two_view"), ((240, 320), "two_view_240x320")):
        cands = [r for r in rows if r["image_size"] == list(size) and r["sampler"] == "ddim" and r["steps"] == 16]
        if cands:
            r = min(cands, key=lambda r: r["p50_ms"])
            prefix = "gpu" if platform == "cuda" else platform
            best[f"{prefix}_p50_ms_{name}_ddim16"] = r["p50_ms"]
            best[f"{prefix}_p99_ms_{name}_ddim16"] = r["p99_ms"]
            best[f"{prefix}_{name}_ddim16_dtype"] = r["compute_dtype"]
            best[f"{prefix}_{name}_ddim16_unroll"] = r["unroll"]
            best[f"{prefix}_{name}_ddim16_quantize"] = r["quantize"]
            best[f"{prefix}_{name}_ddim16_conv_impl"] = r["conv_impl"]
            best[f"{prefix}_{name}_ddim16_norm_impl"] = r["norm_impl"]
            best[f"{prefix}_{name}_ddim16_backend"] = r.get("backend", "xla")
            best[f"{prefix}_{name}_ddim16_encoder_conv_impl"] = r["encoder_conv_impl"]
            best[f"{prefix}_{name}_ddim16_obs_transfer"] = r["obs_transfer"]
            best[f"{prefix}_{name}_ddim16_pack"] = r["pack"]
            best[f"{prefix}_{name}_ddim16_host_output"] = r["host_output"]
            best[f"{prefix}_{name}_ddim16_prelude_batch_views"] = r.get("prelude_batch_views")  # kernel rows'
            best[f"{prefix}_{name}_ddim16_merge_residuals"] = r.get("merge_residuals")
            best[f"{prefix}_{name}_ddim16_floor_ms"] = r["floor_ms"]
            best[f"{prefix}_{name}_ddim16_fraction_of_floor"] = r["fraction_of_floor"]
    result = {
        **train.provenance(_COMMIT.value),
        "platform": platform,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        **best,
        "rows": rows,
    }
    return best, result


def write_results(rows: list[dict], platform: str) -> dict:
    """Writes --out (and --merge_into) from the rows so far; returns the best figures."""
    best, result = summarize(rows, platform)
    if _OUT.value:
        train.write_json_atomic(Path(_OUT.value), result)
    if _MERGE_INTO.value and best:  # the robot-host figures beside the CPU loopback ones of deploy_latency.py
        src, dst = _MERGE_INTO.value.split(":")
        merged = json.loads(Path(src).read_text())
        note = (
            f"benchmarks/infer_latency.py --out={_OUT.value or '(none)'}: exported two-view image CNN policy"
            f" ({rows[0]['n_params'] / 1e6:.0f}M parameters, random weights), batch 1, DDIM 16, {_CALLS.value} timed"
            " calls a row; the fastest row at each camera size, its settings in the *_ddim16_* keys"
        )
        merged.update(best, inference_device=result["device"], inference_jax_version=jax.__version__,
                      inference_commit=_COMMIT.value, inference_date=result["date"],
                      inference_xla_flags=result["xla_flags"], inference_note=note)  # fmt: skip
        train.write_json_atomic(Path(dst), merged)
    return best


def runtime_settings(kernels: bool, with_xla: bool) -> list[tuple]:
    """(backend, pack, obs transfer, host output, merge_residuals) of each row an artifact gets: the xla rows
    (with_xla) and, where it was exported with unet_kernels, the kernel backend's."""
    settings = []
    if with_xla:
        xla_obs = [t for t in _OBS_TRANSFERS.value if t != "fixed_buffer"]  # the kernels' only
        settings += [("xla", *s, False) for s in itertools.product(_PACKS.value, xla_obs, _HOST_OUTPUTS.value)]
    if kernels:
        merges = [bool(int(m)) for m in _MERGE_RESIDUALS.value]
        kernel_obs = _KERNEL_OBS_TRANSFERS.value or _OBS_TRANSFERS.value
        product = itertools.product(_PACKS.value, kernel_obs, _HOST_OUTPUTS.value, merges)
        settings += [("unet_kernels", *s) for s in product]
    return settings


def time_setting(out: Path, setting: tuple, check: list, obs_spec: dict, n_obs: int, rng) -> tuple[dict, list]:
    """(the row's runtime fields and timings, the actions for check's (obs, key) pairs) of artifact out loaded
    with one of runtime_settings' settings."""
    backend, pack, transfer, host_output, merge = setting
    exported = ExportedPolicy(
        out, backend, pack=pack, obs_transfer=transfer, host_output=host_output == "pinned", merge_residuals=merge
    )
    actions = [exported(o, k) for o, k in check]
    ms = time_calls(exported, random_obs(obs_spec, 1, n_obs, rng), _CALLS.value)
    row = {
        "backend": backend,
        "pack": pack,
        "obs_transfer": transfer,
        "host_output": host_output,
        "merge_residuals": merge if backend == "unet_kernels" else None,
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
        "calls": _CALLS.value,
    }
    if backend == "unet_kernels":
        row.update(kernel_phases(exported, random_obs(obs_spec, 1, n_obs, rng), _CALLS.value))
    trace_and_throughput(row, exported, obs_spec, n_obs, rng, backend)
    return row, actions


def print_row(row: dict) -> None:
    b = row.get("throughput_batch")
    kernels = row["backend"] == "unet_kernels"
    print(
        f"{row['image_size'][0]}x{row['image_size'][1]} {row['compute_dtype']:8s} {row['sampler']}{row['steps']:<3d} "
        f"unroll {row['unroll']:2d} {row['quantize']:4s} {row['conv_impl']:9s} {row['norm_impl']:8s} "
        f"resnet {row['encoder_conv_impl']:6s} {row['backend']:12s} pack {row['pack']:7s} "
        f"obs {row['obs_transfer']:6s} out {row['host_output']:6s}"
        + (f" batch_views {row['prelude_batch_views']:d} merge {row['merge_residuals']:d}" if kernels else "")
        + f": p50 {row['p50_ms']:.2f} ms ({row['fraction_of_floor']:.2f} of its floor), p99 {row['p99_ms']:.2f} ms"
        + (f", batch {b}: {row['throughput_actions_per_s']:.0f} actions/s" if b else "")
        + (f", max |kernels - xla| {row['max_abs_diff_vs_xla']:.3g} (actions spread "
           f"{row['xla_action_spread']:.3g})" if "max_abs_diff_vs_xla" in row else "")
        + (f"; prelude p50 {row['prelude_p50_ms']:.2f} ms, sampler graph p50 "
           f"{row['sampler_p50_ms']:.2f} ms" if "prelude_p50_ms" in row else ""),
        flush=True,
    )  # fmt: skip


def main(argv):
    del argv
    platform = {"gpu": "cuda"}.get(jax.default_backend(), jax.default_backend())  # jax.export names
    rows = []
    rng = np.random.default_rng(1)
    for size_str in _SIZES.value:
        size = tuple(int(v) for v in size_str.split("x"))
        impls = itertools.product(_DTYPES.value, _CONV_IMPLS.value, _NORM_IMPLS.value, _ENCODER_CONV_IMPLS.value)
        for dtype, conv_impl, norm_impl, encoder_conv_impl in impls:
            policy, params, obs_spec, n_obs = make_policy(size, dtype, conv_impl, norm_impl, encoder_conv_impl)
            n_params = sum(x.size for x in jax.tree.leaves(params))
            width = WEIGHT_WIDTHS["bf16" if dtype == "bfloat16" else "fp32"]
            weight_bytes = {  # what one denoiser call must read, for the floor
                q: denoiser_weight_bytes(params["denoiser"], width, int8_kernels=q == "int8")
                for q in _QUANTIZE.value
            }
            batch, call_flops = _THROUGHPUT_BATCH.value, {}
            batch_obs = {k: jax.ShapeDtypeStruct((batch, n_obs, *s), d) for k, (s, d) in obs_spec.items()}
            for setting, unroll, quantize in itertools.product(
                _SAMPLERS.value, map(int, _UNROLLS.value), _QUANTIZE.value
            ):
                sampler, steps = setting[:4], int(setting[4:])
                if batch and setting not in call_flops:  # the throughput call's, for its floor
                    call_flops[setting] = sampler_call_flops(policy, params, batch_obs, sampler, steps)
                kernels = "unet_kernels" in _BACKENDS.value and sampler == "ddim"
                check = [(random_obs(obs_spec, 1, n_obs, rng), np.array([4, i], np.uint32)) for i in range(4)]
                xla_actions = None  # the XLA function's, the same for every artifact of these weights
                for batch_views in [bool(int(v)) for v in (_BATCH_VIEWS.value if kernels else ["0"])]:
                    with tempfile.TemporaryDirectory() as tmp:
                        out = write_artifact(
                            policy, params, "square", obs_spec, Path(tmp) / "policy", sampler, steps, (platform,),
                            unroll=unroll, quantize=None if quantize == "none" else quantize, unet_kernels=kernels,
                            encoder_conv_impl=encoder_conv_impl, prelude_batch_views=batch_views,
                        )  # fmt: skip
                        with_xla = xla_actions is None and "xla" in _BACKENDS.value
                        for runtime in runtime_settings(kernels, with_xla):
                            row, actions = time_setting(out, runtime, check, obs_spec, n_obs, rng)
                            if row["backend"] == "xla":
                                xla_actions = xla_actions or actions
                            elif xla_actions is not None:  # the same observations' actions: kernels against XLA's
                                diff = max(np.abs(a - b).max() for a, b in zip(actions, xla_actions))
                                spread = max(np.abs(b - b.mean()).max() for b in xla_actions)
                                row.update(max_abs_diff_vs_xla=float(diff), xla_action_spread=float(spread))
                            floor_ms = weight_stream_floor_ms(weight_bytes[quantize], steps)
                            if "throughput_actions_per_s" in row:  # the larger of FLOPs and weights
                                flops = call_flops[setting]
                                call_floor_s = sampler_call_floor_ms(flops, weight_bytes[quantize], steps) / 1e3
                                floor_rate = batch * policy.n_action_steps / call_floor_s
                                row.update(
                                    throughput_floor_actions_per_s=floor_rate,
                                    throughput_fraction_of_floor=row["throughput_actions_per_s"] / floor_rate,
                                )
                            row.update(
                                floor_ms=floor_ms, fraction_of_floor=floor_ms / row["p50_ms"],
                                prelude_batch_views=batch_views if row["backend"] == "unet_kernels" else None,
                                image_size=list(size), crop=list(CROPS[size]), views=2, compute_dtype=dtype,
                                conv_impl=conv_impl, norm_impl=norm_impl, encoder_conv_impl=encoder_conv_impl,
                                sampler=sampler, steps=steps, unroll=unroll, quantize=quantize,
                                n_params=int(n_params),
                            )  # fmt: skip
                            rows.append(row)
                            write_results(rows, platform)  # a run cut short keeps its rows
                            print_row(row)

    best = write_results(rows, platform)
    print(json.dumps(best, indent=2))


if __name__ == "__main__":
    cli.run(main)
