r"""Where a training step's time goes: the whole step against its parts, and how the step is launched.

  XLA_FLAGS=... python benchmarks/step_profile.py --dataset_dir=.carry --variants=keypoint --dtypes=bfloat16 \
      [--parts=scan,single,grad,update] [--steps_per_call=50] [--conv=xla|matmul] [--mish=unet1d,jax] [--norm=flax,dot_sums] \
      [--encoder_norm=flax,dot_sums] [--out=profile.json]

For each variant it times (ms per optimizer step, steady state, median of --repeats):
  scan        the training step as `dp_jax.train` runs it: config.train.steps_per_call steps in one lax.scan
  single      one step per compiled call, dispatched back to back from Python
  grad        loss and gradients only, `steps` of them in one lax.scan
  update      AdamW + EMA only (training.apply_gradients, update_ema), on fixed gradients, in one lax.scan
and counts the kernels XLA emits for one step (fusions, library calls) from the compiled HLO. With --trace it also
profiles each part (jax.profiler) and lists the kernels that take the most device time, each beside the shapes and
bytes its HLO instruction reads and writes and the bandwidth that makes (`top_kernels`). Run it once per XLA_FLAGS
setting to compare launch modes or GEMM options (command buffers over while loops, say).
"""

from __future__ import annotations

import itertools
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import flax.linen
import jax
import jax.numpy as jnp
from absl import app, flags
from trace_summary import kernel_model, kinds_line, top_kernels, trace_summary
from train_throughput import _COMMIT, _DTYPES, _OUT, _STEPS_PER_CALL, _VARIANTS, dataset_path

from configs import pusht
from dp_jax import datasets, train, training
from dp_jax.models import unet1d
from dp_jax.policy import DiffusionPolicy

_PARTS = flags.DEFINE_list("parts", ["scan", "single", "grad", "update"], "What to time.")
_REPEATS = flags.DEFINE_integer("repeats", 5, "Timed repeats (median is reported).")
_TRACE = flags.DEFINE_bool("trace", False, "Profile two calls of each part and summarize GPU kernel time by name.")
_CONV = flags.DEFINE_enum("conv", "matmul", ["xla", "matmul"], "U-Net Conv1d as im2col matmul or XLA convolution.")
_MISH = flags.DEFINE_list(
    "mish", ["unet1d"], "The U-Net's Mish, one row each: unet1d (unet1d.mish, one exp) or jax (jax.nn.mish)."
)
_MISH_FNS = {"unet1d": unet1d.mish, "jax": jax.nn.mish}
_NORM = flags.DEFINE_list(
    "norm",
    ["dot_sums"],
    "GroupNorm + Mish's (U-Net) or LayerNorm's (transformer) gradient, one row each: flax, dot_sums (norm_impl).",
)
_ENCODER_NORM = flags.DEFINE_list(
    "encoder_norm",
    ["flax"],
    "The ResNets' GroupNorm gradient (image variants), one row each: flax, dot_sums (encoder_norm_impl).",
)


class XlaConv1d(unet1d.Conv1d):
    """The U-Net's Conv1d through XLA's convolution (lax.conv_general_dilated) instead of im2col matmul."""

    @flax.linen.compact
    def __call__(self, x):
        kernel = self.param("kernel", unet1d.torch_kernel_init, (self.kernel_size, x.shape[-1], self.features))
        bias = self.param("bias", flax.linen.initializers.zeros, (self.features,))
        x, kernel, bias = flax.linen.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
        pad = self.kernel_size // 2
        y = jax.lax.conv_general_dilated(
            x, kernel, (self.stride,), ((pad, pad),), dimension_numbers=("NWC", "WIO", "NWC")
        )
        return y + bias


def median_ms(fn, repeats: int, steps: int) -> float:
    """fn() runs `steps` optimizer steps and returns something to block on. Median ms per step over repeats."""
    jax.block_until_ready(fn())  # warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append((time.perf_counter() - t0) * 1e3 / steps)
    return statistics.median(times)


def profile(variant: str, dtype: str, mish: str, norm: str, encoder_norm: str) -> dict:
    config = pusht.get_config(variant)
    config.dataset.path = dataset_path(variant)
    config.policy.compute_dtype = dtype
    config.policy.unet.norm_impl = config.policy.transformer.norm_impl = norm
    config.policy.encoder_norm_impl = encoder_norm
    steps = _STEPS_PER_CALL.value
    config.train.num_steps = 100 * steps
    mesh = training.make_mesh()
    data = datasets.load_training_data(config)
    policy = DiffusionPolicy.from_config(config, data.stats, data.action_dim)
    optimizer = training.make_optimizer(config)
    example = data.example_obs
    init = jax.jit(lambda r: training.create_train_state(policy, optimizer, r, example))
    device_data = training.replicate(data.device_data, mesh)
    row = {
        "variant": variant,
        "dtype": dtype,
        "conv": _CONV.value,
        "mish": mish,
        "norm": norm,
        "encoder_norm": encoder_norm,
        "batch_size": config.train.batch_size,
    }

    def fresh_state():
        return training.replicate(init(jax.random.PRNGKey(0)), mesh)

    def build(part):
        """Returns (compiled program, run) for one part; run() does `steps` optimizer steps."""
        if part in ("scan", "single"):
            config.train.steps_per_call = steps if part == "scan" else 1
            step_fn = training.make_train_step(policy, optimizer, config, mesh)
            box = [fresh_state()]
            compiled = step_fn.lower(box[0], device_data).compile()
            calls = 1 if part == "scan" else steps

            def run():
                for _ in range(calls):
                    box[0], m = step_fn(box[0], device_data)
                return m

        elif part == "grad":  # loss and gradients in a scan; params move by 1e-12 * grad so nothing is hoisted.
            # That pass over every leaf (and the bf16 cast of each leaf it brings) is part of this figure.
            state = fresh_state()

            def grad_steps(params, d, rng):
                def body(p, r):
                    batch = training.sample_batch(policy, d, r, config.train.batch_size)
                    g = jax.grad(policy.loss)(p, batch, r)
                    return jax.tree.map(lambda x, y: x - 1e-12 * y, p, g), None

                return jax.lax.scan(body, params, jax.random.split(rng, steps))[0]

            grad_fn = jax.jit(grad_steps, donate_argnums=0)
            box = [state.params]
            compiled = grad_fn.lower(box[0], device_data, jax.random.PRNGKey(1)).compile()

            def run():
                box[0] = grad_fn(box[0], device_data, jax.random.PRNGKey(1))
                return box[0]

        elif part == "update":  # AdamW + EMA (apply_gradients, update_ema) in a scan, on fixed gradients
            state = fresh_state()
            grads = jax.tree.map(lambda p: jnp.full_like(p, 1e-3), state.params)

            def update_steps(s, g):
                def body(c, _):
                    c = training.apply_gradients(c, g, optimizer)
                    return training.update_ema(c, config.ema.power, config.ema.max_decay), None

                return jax.lax.scan(body, s, None, length=steps)[0]

            update_fn = jax.jit(update_steps, donate_argnums=0)
            box = [state]
            compiled = update_fn.lower(box[0], grads).compile()

            def run():
                box[0] = update_fn(box[0], grads)
                return box[0].step

        else:
            raise ValueError(f"--parts: unknown part {part!r}")
        return compiled, run

    for part in _PARTS.value:
        t0 = time.perf_counter()
        compiled, run = build(part)
        compile_s = time.perf_counter() - t0
        ms = median_ms(run, _REPEATS.value, steps)
        hlo = compiled.as_text()
        row[part] = {"ms_per_step": ms, "compile_s": compile_s, "kernels": kernel_model(hlo)}
        if _TRACE.value:
            row[part]["trace"] = trace_summary(run, top=40)
            row[part]["top_kernels"] = top_kernels(row[part]["trace"], hlo)
            print(f"    by kind: {kinds_line(row[part]['trace'])}")
            for k in row[part]["top_kernels"][:16]:
                seen = ""
                if "bytes" in k:  # an XLA fusion found in the HLO, not a library kernel
                    seen = f"{k['bytes'] / 1e6:8.1f} MB {k['gb_per_s']:6.0f} GB/s <- {k['operand_types']}"
                print(f"    {k['us']:8.1f} us x{k['count']:<5d} {k['name'][:48]:48s} {seen[:150]}")
        print(
            f"{variant:22s} {dtype:9s} {_CONV.value:6s} {mish:6s} {norm:8s} {encoder_norm:8s} {part:7s} {ms:8.3f} ms/step  "
            f"{row[part]['kernels']['kernels']} kernels (modeled {row[part]['kernels']['modeled_ms']:.2f} ms)",
            flush=True,
        )
    return row


def main(argv):
    del argv
    if _CONV.value == "xla":
        unet1d.Conv1d = XlaConv1d
    result = {**train.provenance(_COMMIT.value), "xla_flags": os.environ.get("XLA_FLAGS", ""), "rows": []}
    for name in _MISH.value:
        if name not in _MISH_FNS:
            raise app.UsageError(f"--mish: unknown {name!r}; expected one of {', '.join(_MISH_FNS)}")
    combinations = itertools.product(_VARIANTS.value, _DTYPES.value, _MISH.value, _NORM.value, _ENCODER_NORM.value)
    for variant, dtype, mish, norm, encoder_norm in combinations:
        unet1d.mish = _MISH_FNS[mish]  # looked up when the U-Net is traced
        result["rows"].append(profile(variant, dtype, mish, norm, encoder_norm))
        if _OUT.value:  # after every row, so a run cut off by its time limit keeps the rows it measured
            train.write_json_atomic(Path(_OUT.value), result)


if __name__ == "__main__":
    app.run(main)
