r"""The batch-1 U-Net denoising step on `dp_jax.unet_kernels`' hand-written CUDA kernels against XLA's step, on the
same card (#5, #6), every launch's output checked against the float64 NumPy plan.

  python benchmarks/unet_cuda.py [--targets=132,264,528] [--stages=3] [--warps=8,1] [--formats=bf16,int8]
      [--out=unet_cuda.json] [--xla_impls=im2col,shift_add] [--commit=SHA] [--check_only]
      [--skips=1,2,4,7] [--min_blocks=2,3,4] [--sources=a.cu,b.cu] [--merge_residuals=0,1]

runs on a GPU machine with CuPy and CUDA's headers (the lent machine's image has both; benchmarks/gpu/unet_cuda.sh).
"""

from __future__ import annotations

import itertools
import json
import os
import sys
import time
import traceback
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

sys.path[:0] = [str(Path(__file__).resolve().parents[1])]

from dp_jax.unet_kernels import ROWS, CudaStep, run_plan, submit, unet_plan

FLAGS = flags.FLAGS


def rel_err(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def time_graph(cp, stream, step, pdl: bool = False, repeats: int = 30) -> float:
    """Median ms per step of 16 steps captured as one CUDA graph."""
    with stream:
        stream.begin_capture()
        for _ in range(16):
            step.run(pdl=pdl)
        graph = stream.end_capture()
        graph.launch(stream)
        times = []
        for _ in range(repeats):
            start, stop = cp.cuda.Event(), cp.cuda.Event()
            start.record()
            graph.launch(stream)
            stop.record()
            stop.synchronize()
            times.append(cp.cuda.get_elapsed_time(start, stop) / 16)
    return float(np.median(times))


def time_launches(cp, stream, step, repeats: int = 20) -> list[float]:
    """GPU us of each convolution alone: ``repeats`` copies of the launch captured as one graph, median of 10
    replays (its output accumulates; the time does not depend on the values)."""
    us = []
    with stream:
        for launch in step.launches()[1 : 1 + len(step.grids)]:
            stream.begin_capture()
            for _ in range(repeats):
                submit(launch)
            graph = stream.end_capture()
            graph.launch(stream)
            times = []
            for _ in range(10):
                start, stop = cp.cuda.Event(), cp.cuda.Event()
                start.record()
                graph.launch(stream)
                stop.record()
                stop.synchronize()
                times.append(cp.cuda.get_elapsed_time(start, stop) * 1e3 / repeats)
            us.append(float(np.median(times)))
    return us


def check_step(cp, stream, step, plan, reference, pdl: bool = False) -> tuple[float, dict, list[float]]:
    """(relative error of the step's output, {buffer: relative error}, us of each launch run eagerly)."""
    with stream:
        step.run(pdl=pdl)
        stream.synchronize()
        errs = {l.out: rel_err(cp.asnumpy(step.buffers[l.out]), reference[l.out]) for l in plan}
        events = [cp.cuda.Event()]
        events[0].record()
        step.run(events)
        stream.synchronize()
    return (
        errs["final_conv/out"],
        errs,
        [cp.cuda.get_elapsed_time(a, b) * 1e3 for a, b in itertools.pairwise(events)],
    )


def main(argv):
    del argv
    import cupy as cp

    from configs import square
    from dp_jax.models.unet1d import ConditionalUnet1D, int8_conv_kernels

    targets = [int(t) for t in FLAGS.targets]
    u = square.get_config("image").policy.unet
    dims, action_dim, cond_dim = tuple(u.down_dims), 10, 2 * (2 * 64 + 9)  # two views' keypoints + state, To = 2
    net = ConditionalUnet1D(dims, u.kernel_size, u.n_groups, u.diffusion_step_embed_dim)
    key = jax.random.PRNGKey(0)
    sample = jax.random.normal(key, (1, ROWS, action_dim))
    cond = jax.random.normal(jax.random.PRNGKey(1), (1, cond_dim))
    params = net.init(key, sample, jnp.zeros((1,), jnp.int32), cond)["params"]
    # GroupNorm and biases off their 1 / 0 init, so that every term of the prologue shows in the check
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(2), len(leaves))
    params = jax.tree.unflatten(
        tree, [v + 0.1 * jax.random.normal(k, v.shape) if v.ndim == 1 else v for v, k in zip(leaves, keys)]
    )
    films = net.films(params, jnp.array([37]), cond)
    np_films = {n: np.asarray(f[0]) for n, f in films.items()}  # run_plan's (2 C,); CudaStep's (1, 2 C)
    step_films = {n: np.asarray(f) for n, f in films.items()}
    plan = unet_plan(dims, action_dim)
    xla_net = net.clone(dtype=jnp.bfloat16)
    bf16_films = jax.tree.map(lambda f: f.astype(jnp.bfloat16), films)
    result = {
        "device": cp.cuda.runtime.getDeviceProperties(0)["name"].decode(),
        "jax_version": jax.__version__,
        "cupy_version": cp.__version__,
        "commit": FLAGS.commit,
        "date": time.strftime("%Y-%m-%d"),
        "what": "one batch-1 denoising step of the two-view image U-Net (512/1024/2048, T=16, 10-dim actions); "
        "XLA: 16 steps in a lax.scan, ms per step; CUDA: 16 steps of dp_jax/unet_kernels.cu's 35 launches (and the arena's "
        "zeroing) replayed as one CUDA graph, ms per step (pdl_: with programmatic dependent launches). rel_err: |out - ref| / |ref| against the float64 NumPy plan "
        "with the same (for int8: dequantized) weights",
        "rows": [],
    }
    stream = cp.cuda.Stream(non_blocking=True)

    def format_row(fmt: str) -> dict:
        """The XLA and CUDA figures for one weight format (bf16 or int8)."""
        weights = jax.jit(int8_conv_kernels)(params) if fmt == "int8" else params
        np_params = jax.tree.map(np.asarray, weights)
        exact = (
            jax.tree.map(np.asarray, jax.jit(dequantized)(weights)) if fmt == "int8" else np_params
        )  # what the kernels compute with, in float64 below
        reference = run_plan(plan, exact, np_films, np.asarray(sample[0]))
        xla_params = jax.tree.map(lambda v: v if v.dtype == jnp.int8 else v.astype(jnp.bfloat16), weights)
        xla_out = jax.jit(lambda p, f, x: xla_net.apply({"params": p}, x, None, None, films=f))(
            xla_params, bf16_films, sample
        )
        row = {"weights": fmt, "xla_rel_err": rel_err(xla_out[0], reference["final_conv/out"][:ROWS])}
        if FLAGS.check_only:  # the kernels' outputs only (fast enough under compute-sanitizer)
            step = CudaStep(plan, np_params, step_films, np.asarray(sample[0]), targets[0],
                            stages=int(FLAGS.stages[0]), max_warps=int(FLAGS.warps[0]),
                            min_blocks=int(FLAGS.min_blocks[0]), cu_path=(FLAGS.sources or [None])[0])  # fmt: skip
            err, errs, _ = check_step(cp, stream, step, plan, reference)
            row["cuda"] = [{"target_blocks": targets[0], "rel_err": err, "layer_rel_err": errs}]
            print(
                f"{fmt} CUDA check, {targets[0]} blocks a launch: rel err {err:.2e}, XLA {row['xla_rel_err']:.2e}"
            )
            for out, e in errs.items():
                print(f"  {out:32s} err {e:.1e}")
            return row
        for impl in FLAGS.xla_impls:
            row[f"xla_{impl}_ms_per_step"] = xla_steps(
                xla_net.clone(conv_impl=impl), xla_params, bf16_films, sample
            )
        print(f"{fmt} XLA: " + ", ".join(f"{i} {row[f'xla_{i}_ms_per_step']:.4f}" for i in FLAGS.xla_impls)
              + f" ms/step, rel err {row['xla_rel_err']:.2e}", flush=True)  # fmt: skip
        row["cuda"] = []
        settings = itertools.product(
            FLAGS.sources or [None],
            map(int, FLAGS.stages),
            targets,
            map(int, FLAGS.warps),
            map(int, FLAGS.min_blocks),
            [bool(int(m)) for m in FLAGS.merge_residuals],
        )
        for source, stages, target, warps, min_blocks, merge in settings:
            step = CudaStep(plan, np_params, step_films, np.asarray(sample[0]), target, stages=stages,
                            max_warps=warps, min_blocks=min_blocks, cu_path=source,
                            merge_residuals=merge)  # fmt: skip
            err, errs, launch_us = check_step(cp, stream, step, plan, reference)
            ms = time_graph(cp, stream, step)
            alone_us = time_launches(cp, stream, step)
            try:  # each launch's weight copies overlapping the previous launch's tail
                pdl = {"pdl_rel_err": check_step(cp, stream, step, plan, reference, pdl=True)[0],
                       "pdl_ms_per_step": time_graph(cp, stream, step, pdl=True)}  # fmt: skip
            except Exception as e:  # noqa: BLE001 (the row without it still counts)
                pdl = {"pdl_error": f"{type(e).__name__}: {e}"[:300]}
            row["weights_mb"] = sum(g[4] for g in step.grids) / 1e6
            row["cuda"].append({
                "stages": stages,
                "target_blocks": target,
                "max_warps": warps,
                "min_blocks": min_blocks,
                "source": source,  # None: dp_jax/unet_kernels.cu
                "ms_per_step": ms,
                "rel_err": err,
                **pdl,
                "worst_layer_rel_err": max(errs.items(), key=lambda kv: kv[1]),
                "merge_residuals": merge,
                "launches": [
                    {"out": "+".join(plan[i].out for i in group), "grid": list(g[1]), "k_slice": g[3],
                     "weight_mb": g[4] / 1e6, "us_eager": us, "us_alone": alone,
                     "rel_err": max(errs[plan[i].out] for i in group)}
                    for group, g, us, alone in zip(step.groups, step.grids, launch_us, alone_us)
                ],
            })  # fmt: skip
            print(f"{fmt} CUDA{'' if source is None else ' (' + source + ')'}, {stages} stages, {target} blocks a launch, {warps}-warp blocks, min {min_blocks} an SM, {len(step.grids)} launches: {ms:.4f} ms/step, rel err {err:.2e}, worst layer "
                  f"{row['cuda'][-1]['worst_layer_rel_err']}; launches alone {sum(alone_us):.0f} us; {pdl}", flush=True)  # fmt: skip
            del step
        best = min(row["cuda"], key=lambda r: min(r["ms_per_step"], r.get("pdl_ms_per_step", np.inf)))
        print(f"  launches of the fastest ({best['stages']} stages, {best['target_blocks']} blocks a launch, "
              f"{best['max_warps']}-warp blocks):")  # fmt: skip
        for launch in best["launches"]:
            print(f"  {launch['out']:32s} grid {launch['grid']} k_slice {launch['k_slice']:4d} "
                  f"{launch['weight_mb']:7.2f} MB {launch['us_alone']:7.1f} us alone "
                  f"({launch['weight_mb'] / launch['us_alone']:5.2f} TB/s) err {launch['rel_err']:.1e}")  # fmt: skip
        if FLAGS.skips:
            row["skip_parts"] = skip_parts(cp, stream, plan, np_params, step_films, sample, best)
        return row

    for fmt in FLAGS.formats:
        try:
            result["rows"].append(format_row(fmt))
        except Exception as e:  # noqa: BLE001 (a format that fails leaves the others)
            traceback.print_exc()
            result["rows"].append({"weights": fmt, "error": f"{type(e).__name__}: {e}"[:500]})
        if FLAGS.out:
            Path(FLAGS.out).write_text(json.dumps(result, indent=1))


def skip_parts(cp, stream, plan, params, films, sample, best: dict) -> list[dict]:
    """The fastest setting rebuilt with each --skips mask (unet_kernels.cu's SKIP: 1 the prologue, 2 the products,
    4 the atomic adds left out; outputs wrong, times only): ms per step (PDL) and each launch alone, in us."""
    rows, full = [], [l["us_alone"] for l in best["launches"]]
    for skip in map(int, FLAGS.skips):
        step = CudaStep(plan, params, films, np.asarray(sample[0]), best["target_blocks"], stages=best["stages"],
                        max_warps=best["max_warps"], min_blocks=best["min_blocks"], skip=skip,
                        cu_path=best["source"], merge_residuals=best["merge_residuals"])  # fmt: skip
        us = time_launches(cp, stream, step)
        rows.append({"skip": skip, "pdl_ms_per_step": time_graph(cp, stream, step, pdl=True), "us_alone": us})
        del step
    print(
        "  us alone by part left out (SKIP bits: 1 prologue, 2 products, 4 atomics); launches of 10+ MB, then all:"
    )
    print("  " + " " * 32 + f"{'full':>7s}" + "".join(f"{'skip ' + str(r['skip']):>9s}" for r in rows))
    big = [i for i, l in enumerate(best["launches"]) if l["weight_mb"] >= 10]
    for i in big:
        print(
            f"  {best['launches'][i]['out']:32s}{full[i]:7.1f}" + "".join(f"{r['us_alone'][i]:9.1f}" for r in rows)
        )
    print(f"  {'sum of all launches':32s}{sum(full):7.1f}" + "".join(f"{sum(r['us_alone']):9.1f}" for r in rows))
    print(f"  {'ms per step (PDL)':32s}{best.get('pdl_ms_per_step', float('nan')):7.3f}"
          + "".join(f"{r['pdl_ms_per_step']:9.3f}" for r in rows))  # fmt: skip
    return rows


def dequantized(params: dict) -> dict:
    """int8 kernels times their scales (float32), the rest as is: the weights an int8 step computes with."""
    out = {}
    for name, value in params.items():
        if isinstance(value, dict):
            out[name] = dequantized(value)
        elif name == "kernel" and "kernel_scale" in params:
            out[name] = value.astype("float32") * params["kernel_scale"]
        elif name != "kernel_scale":
            out[name] = value
    return out


def xla_steps(net, params, films, sample, repeats: int = 30) -> float:
    """Median ms per step of 16 XLA denoising steps in one lax.scan (each step's output feeds the next)."""

    def steps(p, f, x):
        def body(x, _):
            return x + 0.01 * net.apply({"params": p}, x, None, None, films=f).astype(jnp.float32), None

        return jax.lax.scan(body, x, None, length=16)[0]

    fn = jax.jit(steps)
    fn(params, films, sample).block_until_ready()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(params, films, sample).block_until_ready()
        times.append((time.perf_counter() - t0) * 1e3 / 16)
    return float(np.median(times))


if __name__ == "__main__":  # the flags live here: tests import this module beside others that define --out
    flags.DEFINE_list("targets", ["132", "264", "528"], "Blocks per launch to aim for (one row each).")
    flags.DEFINE_list("stages", ["3"], "Weight-tile buffers per block (one row per stages x target x warps).")
    flags.DEFINE_list("warps", ["8"], "Warps a block for launches of 128+ output channels: 8 and/or 1.")
    flags.DEFINE_list("sources", [], "unet_kernels.cu versions to time in turn (A/B in one process); default: "
                      "dp_jax's. --check_only uses the first, --skips the fastest row's.")  # fmt: skip
    flags.DEFINE_list("min_blocks", ["2"], "8-warp blocks an SM the kernels' registers must allow (MIN_BLOCKS).")
    flags.DEFINE_list(
        "merge_residuals", ["1"], "CudaStep(merge_residuals=): 0 and/or 1 (one row each; 1: the default)."
    )
    flags.DEFINE_list("xla_impls", ["im2col", "shift_add"], "XLA U-Net conv_impls to time beside the kernels.")
    flags.DEFINE_list("formats", ["bf16", "int8"], "Convolution kernel formats: bf16, int8.")
    flags.DEFINE_string("out", None, "JSON output path (written after each format).")
    flags.DEFINE_string("commit", "unknown", "Git commit of the code that ran.")
    flags.DEFINE_list("skips", [], "SKIP masks (1 prologue, 2 products, 4 atomics) to time the fastest row with.")
    flags.DEFINE_bool(
        "check_only", False, "Only check the kernels' outputs (first target, stages, warps), no timings."
    )
    os.environ.setdefault(
        "XLA_PYTHON_CLIENT_PREALLOCATE", "false"
    )  # read at JAX's first device use; CuPy needs it
    app.run(main)
