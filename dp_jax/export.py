r"""Export a trained policy for a robot host: one serialized function, its weights and a manifest.

  python -m dp_jax.export --workdir=DIR [--checkpoint=STEP] --out=policy/ [--sampler=ddim --steps=16] \
      [--platforms=cpu,cuda] [--batch_size=0] [--quantize=int8]

The EMA policy's whole inference (normalization, encoders, the sampler loop, unnormalization) is exported with
`jax.export` for the named platforms; weights go beside it in weights.npz; manifest.json carries the observation
and action specs, horizons, sampler, control rate, JAX version and a SHA-256 of every file. `dp_jax.runtime` loads
it with jax and numpy alone. --batch_size=0 (default) exports a batch-polymorphic function. --quantize=int8 stores
the U-Net's convolution kernels as int8 with one float32 scale per output channel
(`dp_jax.models.unet1d.int8_conv_kernels`): the denoiser, which reads every kernel at every step, then reads half
the bytes of bfloat16 kernels (`DiffusionPolicy.quantize_params`; `dp_jax.evaluate --quantize=int8` scores a
checkpoint that way).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from dp_jax import checkpoint, cli
from dp_jax.evaluate import load_policy
from dp_jax.runtime import MANIFEST, sha256

# What the actions mean and how often the policy runs, per task.
TASKS = {
    "pusht": {
        "action_meaning": "absolute pusher target (x, y) in pixels of the 512x512 workspace",
        "control_hz": 10,
    },
}


def export_policy(
    workdir,
    out_dir,
    step=None,
    sampler=None,
    steps=None,
    platforms=("cpu", "cuda"),
    batch_size=0,
    quantize=None,
):
    """Exports a training run's checkpoint (default: the latest) into out_dir. Returns out_dir."""
    policy, params, config, step = load_policy(workdir, step)
    _, _, meta = checkpoint.Checkpointer(workdir, read_only=True).load_json(step)
    obs_spec = {k: (tuple(meta["obs_shapes"][k]), meta["obs_dtypes"][k]) for k in policy.obs_keys}
    source = {"workdir": str(Path(workdir).absolute()), "step": step}
    return write_artifact(
        policy, params, config.task, obs_spec, out_dir, sampler, steps, platforms, batch_size, source,
        quantize=quantize,
    )  # fmt: skip


def write_artifact(
    policy,
    params,
    task: str,
    obs_spec: dict,
    out_dir,
    sampler=None,
    steps=None,
    platforms=("cpu", "cuda"),
    batch_size=0,
    source=None,
    unroll=1,
    quantize=None,
):
    """Writes the artifact of (policy, params) into out_dir (atomically: a temporary directory renamed when
    complete). obs_spec: {name: (per-frame shape, dtype name)} in policy.obs_keys order; source: where the
    weights came from (recorded in the manifest); unroll: denoising steps per sampler-loop iteration;
    quantize: None, or "int8" (`DiffusionPolicy.quantize_params`; U-Net policies only). Returns out_dir."""
    sampler = sampler or policy.sampler
    steps = steps or policy.num_inference_steps
    params = policy.quantize_params(params, quantize)
    with_paths, treedef = jax.tree_util.tree_flatten_with_path(params)
    weights = [w for _, w in with_paths]
    # Every layer casts its kernel to the compute dtype on use; taking the kernels in that dtype moves the cast (of
    # ~all the weights, at every denoising step) to load time, with bit-identical results. The file keeps float32
    # (and int8 kernels); dp_jax.runtime casts to the function's input dtypes when it loads the weights.
    kernel_dtype = jnp.dtype(policy.net.dtype)
    weight_specs = [
        jax.ShapeDtypeStruct(
            w.shape,
            kernel_dtype if jax.tree_util.keystr(path).endswith("['kernel']") and w.dtype != jnp.int8 else w.dtype,
        )
        for path, w in with_paths
    ]
    obs_keys = policy.obs_keys

    def infer(flat_weights, *obs_and_key):
        *obs, key_data = obs_and_key
        p = jax.tree.unflatten(treedef, flat_weights)
        key = jax.random.wrap_key_data(key_data)
        obs = dict(zip(obs_keys, obs))
        return policy.predict_action(p, obs, key, sampler, steps, unroll)["action"]

    b = batch_size or jax.export.symbolic_shape("b")[0]
    obs_specs = [
        jax.ShapeDtypeStruct((b, policy.n_obs_steps, *obs_spec[k][0]), jnp.dtype(obs_spec[k][1])) for k in obs_keys
    ]
    key_spec = jax.ShapeDtypeStruct((2,), jnp.uint32)
    exported = jax.export.export(jax.jit(infer), platforms=tuple(platforms))(weight_specs, *obs_specs, key_spec)

    out_dir = Path(out_dir)
    if out_dir.exists():
        raise FileExistsError(f"{out_dir} exists; choose a new --out (nothing was written)")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        (tmp / "policy.jaxexport").write_bytes(exported.serialize())
        np.savez(tmp / "weights.npz", **{f"w{i}": np.asarray(w) for i, w in enumerate(weights)})
        task_info = TASKS.get(task, {"action_meaning": "see the training config", "control_hz": None})
        manifest = {
            "format": "dp_jax exported policy v1",
            "function": "policy.jaxexport",
            "weights": "weights.npz",
            "call": "fn(weights: list, *observations in 'observations' order, key_data (2,) uint32) -> (B, Ta, Da)",
            "observations": {k: {"shape": list(obs_spec[k][0]), "dtype": obs_spec[k][1]} for k in obs_keys},
            "action": {"dim": policy.action_dim, "meaning": task_info["action_meaning"], "dtype": "float32"},
            "n_obs_steps": policy.n_obs_steps,
            "horizon": policy.horizon,
            "n_action_steps": policy.n_action_steps,
            "sampler": sampler,
            "num_inference_steps": steps,
            "sampler_unroll": unroll,
            "quantization": "int8 U-Net convolution kernels, one float32 scale per output channel"
            if quantize
            else None,
            "control_hz": task_info["control_hz"],
            "batch_size": batch_size or "any",
            "platforms": list(platforms),
            "jax_version": jax.__version__,
            "task": task,
            "checkpoint": source,
        }
        manifest["sha256"] = {name: sha256(tmp / name) for name in ("policy.jaxexport", "weights.npz")}
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2))
        os.chmod(tmp, 0o755)
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {' '.join(argv[1:])}")
    f = flags.FLAGS
    if not f.workdir or not f.out:
        raise app.UsageError("--workdir and --out are required")
    out = export_policy(
        f.workdir, f.out, f.checkpoint, f.sampler, f.steps, f.platforms, f.batch_size, f.quantize or None
    )
    print(f"exported policy: {out} (load it with dp_jax.runtime.ExportedPolicy)")


if __name__ == "__main__":
    flags.DEFINE_string("workdir", None, "Training directory holding checkpoints/.")
    flags.DEFINE_integer("checkpoint", None, "Checkpoint step (default: the latest).")
    flags.DEFINE_string("out", None, "Artifact directory to create.")
    flags.DEFINE_enum("sampler", None, ["ddpm", "ddim"], "Sampler (default: the config's).")
    flags.DEFINE_integer("steps", None, "Denoising steps (default: the config's).")
    flags.DEFINE_list("platforms", ["cpu", "cuda"], "Platforms to export for.")
    flags.DEFINE_integer("batch_size", 0, "Fixed batch size; 0 exports a batch-polymorphic function.")
    flags.DEFINE_enum("quantize", "", ["", "int8"], "int8: U-Net convolution kernels as int8 (weight-only).")
    cli.run(main)
