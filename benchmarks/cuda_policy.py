r"""The two-view image CNN policy's batch-1 DDIM-16 call with its U-Net steps on unet_cuda.cu's kernels (#5):
one jitted XLA call computes the observation features, every step's FiLM and x_T; one CUDA graph runs the 16
denoising steps and their DDIM updates (unet_cuda.CudaStep); the action chunk comes back to the host. Timed host to
host (uint8 images and float32 state in, actions on the host) against the same policy's jitted predict_action in
the same run, and checked against it and against the float32 policy with the same (for int8: dequantized) weights.

  python benchmarks/cuda_policy.py [--calls=300] [--formats=bf16,int8] [--target=264] [--pdl] [--out=policy.json]

runs on a GPU machine with CuPy (benchmarks/gpu/unet_cuda.sh runs it after unet_cuda.py's checks).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parent)]

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

FLAGS = flags.FLAGS
STEPS = 16  # DDIM steps


def percentiles(ms: list[float]) -> dict:
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99))}


def film_widths(unet) -> dict[str, int]:
    """{residual block: 2 C}, sorted by name: the column blocks of the prelude's FiLM array."""
    return dict(sorted((name, 2 * dim) for name, dim in unet.residual_blocks()))


def split_films(flat: np.ndarray, widths: dict[str, int]) -> dict[str, np.ndarray]:
    """(S, F) prelude FiLMs -> {block: (S, 2 C)}."""
    bounds = np.cumsum([0, *widths.values()])
    return {n: flat[:, a:b] for n, a, b in zip(widths, bounds[:-1], bounds[1:])}


def make_prelude(policy, steps: int = STEPS):
    """(params, raw obs {key: (1, To, ...)}, raw uint32 key (2,)) -> ((S, F) float32 FiLMs of the S DDIM steps in
    sampling order, blocks side by side as film_widths lists them; (Tp, Da) float32 x_T): the part of
    ``policy.predict_action(params, obs, key, "ddim", steps)`` before its denoising loop, with the same numbers."""
    from dp_jax.diffusion import inference_timesteps
    from dp_jax.policy import PolicyNet

    unet = policy.net.denoiser
    timesteps = jnp.asarray(inference_timesteps(policy.schedule.num_train_steps, steps))
    names = list(film_widths(unet))

    def prelude(params, obs, raw_key):
        o = policy.normalize_obs({k: obs[k] for k in policy.obs_keys})
        cond = policy.net.apply({"params": params}, o, method=PolicyNet.encode)
        films = unet.films(params["denoiser"], timesteps, jnp.tile(cond, (steps, 1)))
        key = jax.random.wrap_key_data(raw_key, impl="threefry2x32")
        x_t = jax.random.normal(jax.random.split(key)[0], (1, policy.horizon, policy.action_dim), jnp.float32)
        return jnp.concatenate([films[n].astype(jnp.float32) for n in names], axis=1), x_t[0]

    return prelude


def plan_sample(policy, denoiser_params: dict, films: np.ndarray, x_t: np.ndarray, steps: int = STEPS):
    """The CUDA path's arithmetic in float64 NumPy: ``steps`` runs of unet_cuda's plan (run_plan), each followed
    by the ddim_update kernel's formula. films, x_t: make_prelude's outputs. Returns (Tp, Da) unnormalized actions."""
    from unet_cuda import ROWS, ddim_coefficients, run_plan, unet_plan

    unet = policy.net.denoiser
    plan = unet_plan(tuple(unet.down_dims), policy.action_dim, ROWS, unet.kernel_size)
    per_step = split_films(np.asarray(films, np.float64), film_widths(unet))
    coef = ddim_coefficients(np.asarray(policy.schedule.alphas_cumprod), steps, policy.clip_sample).astype(
        np.float64
    )
    x = np.asarray(x_t, np.float64)
    for i, c in enumerate(coef):
        eps = run_plan(plan, denoiser_params, {n: f[i] for n, f in per_step.items()}, x)["final_conv/out"][
            : len(x)
        ]
        x0 = (x - c[1] * eps) * c[0]
        x = c[2] * (np.clip(x0, -1, 1) if c[4] else x0) + c[3] * eps
    stats = policy.stats["action"]
    return (x - np.asarray(stats["offset"])) / np.asarray(stats["scale"])


def main(argv):
    del argv
    import cupy as cp
    from two_view_policy import two_view_policy
    from unet_cuda import CudaStep, ddim_coefficients, dequantized, rel_err, unet_plan

    policy, obs_spec, n_obs_steps = two_view_policy((96, 96), "bfloat16")
    policy32, _, _ = two_view_policy((96, 96), "float32")
    example = {k: np.zeros((1, n_obs_steps, *s), d) for k, (s, d) in obs_spec.items()}
    params = jax.jit(policy.init)(jax.random.PRNGKey(0), example)
    leaves, tree = jax.tree.flatten(params)  # biases and GroupNorm off their 0 / 1 init: every term shows
    keys = jax.random.split(jax.random.PRNGKey(2), len(leaves))
    params = jax.tree.unflatten(
        tree, [v + 0.1 * jax.random.normal(k, v.shape) if v.ndim == 1 else v for v, k in zip(leaves, keys)]
    )
    rng = np.random.default_rng(0)
    obs_list = [
        {k: (rng.integers(0, 256, (1, n_obs_steps, *shape)) if d == "uint8" else rng.normal(size=(1, n_obs_steps, *shape))).astype(d)
         for k, (shape, d) in obs_spec.items()}
        for _ in range(8)
    ]  # fmt: skip
    key_list = [np.array([0, i], np.uint32) for i in range(8)]
    u = policy.net.denoiser
    plan = unet_plan(tuple(u.down_dims), policy.action_dim)
    stats = {k: np.asarray(v) for k, v in policy.stats["action"].items()}
    result = {
        "device": cp.cuda.runtime.getDeviceProperties(0)["name"].decode(),
        "jax_version": jax.__version__,
        "cupy_version": cp.__version__,
        "commit": FLAGS.commit,
        "date": time.strftime("%Y-%m-%d"),
        "what": "batch-1 DDIM-16 call of the two-view 96x96 image CNN policy, host to host, ms: xla = jitted "
        "predict_action (bf16 compute); cuda = one jitted XLA call (features, 16 steps' FiLMs, x_T) then the 16 "
        "U-Net steps and DDIM updates as one CUDA graph of unet_cuda.cu's kernels. rel_err: |action_pred - "
        "ref| / |ref| against the float32 policy with the same (int8: dequantized) weights",
        "target_blocks": FLAGS.target,
        "pdl": FLAGS.pdl,
        "rows": [],
    }

    def predict(pol):
        def fn(p, obs, raw_key):
            out = pol.predict_action(p, obs, jax.random.wrap_key_data(raw_key, impl="threefry2x32"), "ddim", STEPS)
            return out["action_pred"]

        return jax.jit(fn)

    prelude_jit = jax.jit(make_prelude(policy))
    widths = film_widths(u)
    stream = cp.cuda.Stream(non_blocking=True)

    def format_row(fmt: str) -> dict:
        p = policy.quantize_params(params, "int8" if fmt == "int8" else None)
        p32 = {**p, "denoiser": dequantized(p["denoiser"])} if fmt == "int8" else p
        xla, ref = predict(policy), predict(policy32)
        films0, x_t0 = prelude_jit(p, obs_list[0], key_list[0])
        step = CudaStep(
            plan,
            jax.tree.map(np.asarray, p["denoiser"]),
            split_films(np.asarray(films0), widths),
            np.asarray(x_t0),
            FLAGS.target,
            ddim=ddim_coefficients(np.asarray(policy.schedule.alphas_cumprod), STEPS, policy.clip_sample),
        )
        with stream:
            stream.begin_capture()
            for i in range(STEPS):
                step.run(pdl=FLAGS.pdl, step=i)
            graph = stream.end_capture()

        assert step.film_names == list(widths)

        def cuda_call(obs, raw_key):
            """(Tp, Da) unnormalized action_pred on the host."""
            flat, x_t = prelude_jit(p, obs, raw_key)
            flat.block_until_ready()
            with stream:
                step.film_arena[...] = cp.from_dlpack(flat)
                step.buffers["sample"][...] = cp.from_dlpack(x_t)
                graph.launch(stream)
                x0 = cp.asnumpy(step.buffers["sample"], stream=stream)
                stream.synchronize()
            return (x0 - stats["offset"]) / stats["scale"]

        row = {"weights": fmt}
        errs = {"xla": [], "cuda": [], "cuda_vs_xla": []}
        for obs, raw_key in zip(obs_list, key_list):
            r = np.asarray(ref(p32, obs, raw_key))[0]
            a_xla = np.asarray(xla(p, obs, raw_key))[0]
            a_cuda = cuda_call(obs, raw_key)
            errs["xla"].append(rel_err(a_xla, r))
            errs["cuda"].append(rel_err(a_cuda, r))
            errs["cuda_vs_xla"].append(rel_err(a_cuda, a_xla))
        row.update({f"{k}_rel_err_max": float(max(v)) for k, v in errs.items()})
        for name, call in (("xla", lambda o, k: np.asarray(xla(p, o, k))[0]), ("cuda", cuda_call)):
            for i in range(5):
                call(obs_list[i % 8], key_list[i % 8])
            ms = []
            for i in range(FLAGS.calls):
                t0 = time.perf_counter()
                call(obs_list[i % 8], key_list[i % 8])  # the whole (Tp, Da) prediction; the chunk is a slice of it
                ms.append((time.perf_counter() - t0) * 1e3)
            row[name] = percentiles(ms)
        parts = {}  # where the cuda call's time goes
        for name, fn in (
            ("prelude", lambda: prelude_jit(p, obs_list[0], key_list[0])[0].block_until_ready()),
            ("graph", lambda: (graph.launch(stream), stream.synchronize())),
        ):
            fn()
            ms = []
            for _ in range(50):
                t0 = time.perf_counter()
                fn()
                ms.append((time.perf_counter() - t0) * 1e3)
            parts[name] = float(np.median(ms))
        row["cuda_parts_ms"] = parts
        print(f"{fmt}: xla p50 {row['xla']['p50_ms']:.2f} p99 {row['xla']['p99_ms']:.2f} ms | cuda p50 "
              f"{row['cuda']['p50_ms']:.2f} p99 {row['cuda']['p99_ms']:.2f} ms (prelude {parts['prelude']:.2f}, "
              f"graph {parts['graph']:.2f}) | rel err vs f32: xla {row['xla_rel_err_max']:.2e} cuda "
              f"{row['cuda_rel_err_max']:.2e}, cuda vs xla {row['cuda_vs_xla_rel_err_max']:.2e}", flush=True)  # fmt: skip
        return row

    for fmt in FLAGS.formats:
        try:
            result["rows"].append(format_row(fmt))
        except Exception as e:  # noqa: BLE001 (a format that fails leaves the others)
            import traceback

            traceback.print_exc()
            result["rows"].append({"weights": fmt, "error": f"{type(e).__name__}: {e}"[:500]})
        if FLAGS.out:
            Path(FLAGS.out).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    flags.DEFINE_integer("calls", 300, "Timed calls per path (after 5 warm-up calls).")
    flags.DEFINE_list("formats", ["bf16", "int8"], "U-Net convolution kernel formats: bf16, int8.")
    flags.DEFINE_integer("target", 264, "Blocks per launch to aim for (unet_cuda.k_slice_for).")
    flags.DEFINE_bool("pdl", False, "Programmatic dependent launches in the graph.")
    flags.DEFINE_string("out", None, "JSON output path (written after each format).")
    flags.DEFINE_string("commit", "unknown", "Git commit of the code that ran.")
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # CuPy needs memory beside JAX's
    app.run(main)
