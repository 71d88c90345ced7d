r"""Export a trained policy for a robot host: one serialized function, its weights and a manifest.

  python -m dp_jax.export --workdir=DIR [--checkpoint=STEP] --out=policy/ [--sampler=ddim --steps=16] \
      [--platforms=cpu,cuda] [--batch_size=0] [--quantize=int8] [--unet_kernels]

The EMA policy's whole inference (normalization, encoders, the sampler loop, unnormalization) is exported with
`jax.export` for the named platforms; weights go beside it in weights.npz; manifest.json carries the observation
and action specs, horizons, sampler, control rate, JAX version and a SHA-256 of every file. `dp_jax.runtime` loads
it with jax and numpy alone. --batch_size=0 (default) exports a batch-polymorphic function. --quantize=int8 stores
the U-Net's convolution kernels as int8 with one float32 scale per output channel
(`dp_jax.models.unet1d.int8_conv_kernels`): the denoiser, which reads every kernel at every step, then reads half
the bytes of bfloat16 kernels (`DiffusionPolicy.quantize_params`; `dp_jax.evaluate --quantize=int8` scores a
checkpoint that way). --unet_kernels (DDIM, U-Net policies) adds what `dp_jax.runtime` needs to run the denoising
loop on the hand-written CUDA kernels of `dp_jax.unet_kernels` at batch 1: prelude.jaxexport (the observation
features, every step's FiLM and x_T; for two or more camera views of one shape it runs their ResNets as one, on the
weights that prelude_weights.jaxexport prepares at load) and, in the manifest, the U-Net's shape and the DDIM
coefficients; the kernels read the U-Net's weights from weights.npz.
"""

from __future__ import annotations

import dataclasses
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
from dp_jax.models.vision import CONV_IMPLS as ENCODER_CONV_IMPLS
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
    unet_kernels=False,
    encoder_conv_impl="im2col",
):
    """Exports a training run's checkpoint (default: the latest) into out_dir (encoder_conv_impl: see
    write_artifact). Returns out_dir."""
    policy, params, config, step = load_policy(workdir, step)
    _, _, meta = checkpoint.Checkpointer(workdir, read_only=True).load_json(step)
    obs_spec = {k: (tuple(meta["obs_shapes"][k]), meta["obs_dtypes"][k]) for k in policy.obs_keys}
    source = {"workdir": str(Path(workdir).absolute()), "step": step}
    return write_artifact(
        policy, params, config.task, obs_spec, out_dir, sampler, steps, platforms, batch_size, source,
        quantize=quantize, unet_kernels=unet_kernels, encoder_conv_impl=encoder_conv_impl,
    )  # fmt: skip


def film_widths(unet) -> dict[str, int]:
    """{residual block: 2 C}, sorted by name: the column blocks of the kernel prelude's FiLM array."""
    return dict(sorted((name, 2 * dim) for name, dim in unet.residual_blocks()))


def encode_views_batched(policy, encoders, obs: dict) -> jax.Array:
    """PolicyNet.encode's condition with the camera views' ResNet-18s run as one: encoders, the views' encoder
    parameters stacked on a leading axis (policy.net.image_keys' order; prelude_weights), and the encoder vmapped
    over them, so that XLA runs each layer once for all views (batched matrix products: on prelude_weights the
    two-view kernel prelude compiles to 109 kernels instead of 236 for an H100 as the runtime calls it, counted
    without a device; benchmarks/gpu_kernel_count.py --kernel_prelude; on an H100 the prelude's call took 0.84
    against 1.30 ms, NOTES.md session 46). obs: normalized {key: (B, To, ...)}, every view of one shape. The same
    numbers up to rounding."""
    from dp_jax.models.vision import ResNet18Encoder

    net = policy.net
    keys = net.image_keys
    if len({obs[k].shape for k in keys}) != 1:
        raise ValueError(f"batched views: the views {', '.join(keys)} differ in shape")
    b, t = obs[keys[0]].shape[:2]
    encoder = ResNet18Encoder(dtype=net.dtype, norm_impl=net.encoder_norm_impl, conv_impl=net.encoder_conv_impl)
    images = jnp.stack([obs[k].reshape(b * t, *obs[k].shape[2:]) for k in keys])
    features = jax.vmap(lambda p, x: encoder.apply({"params": p}, x))(encoders, images)  # (views, B * To, F)
    parts = [f.reshape(b, t, -1) for f in features] + [obs[k].astype(net.dtype) for k in net.lowdim_keys]
    cond = jnp.concatenate(parts, axis=-1)
    return cond.reshape(b, -1) if net.flat_condition else cond


def prelude_weights(policy, params) -> list[jax.Array]:
    """The weights the batched kernel prelude reads, in the shapes it reads them: every kernel (the views' encoder
    kernels stacked on a leading axis, all residual blocks' cond_encoder kernels side by side as one (dsed + C, F)
    matrix, the step MLP's kernels), then everything else (biases, norm scales) as one float32 vector. Computed once
    when the runtime loads the policy (prelude_weights.jaxexport), so that no call stacks, concatenates or slices a
    matrix: with the runtime's packed weights each call copied every matrix it read out of its flat buffer (236
    kernels a call instead of 204, counted without a device; benchmarks/NOTES.md, session 45)."""
    leaves = jax.tree_util.tree_leaves_with_path(_prelude_tree(policy, params))
    vector = jnp.concatenate([w.astype(jnp.float32).reshape(-1) for path, w in leaves if not _is_matrix(path)])
    return [w for path, w in leaves if _is_matrix(path)] + [vector]


def _is_matrix(path) -> bool:
    """Whether a leaf of _prelude_tree is a layer's kernel (a matrix product's operand) rather than a vector."""
    return path[-1].key == "kernel"


def _prelude_tree(policy, params) -> dict:
    """{"encoders": the views' encoder params stacked, "film": {"kernel", "bias"} of every block side by side in
    film_widths' order, "step": the denoiser's step MLP}."""
    denoiser = params["denoiser"]
    names = list(film_widths(policy.net.denoiser))
    return {
        "encoders": jax.tree.map(
            lambda *v: jnp.stack(v), *[params[f"encoders_{k}"] for k in policy.net.image_keys]
        ),
        "film": {
            p: jnp.concatenate([denoiser[n]["cond_encoder"][p] for n in names], -1) for p in ("kernel", "bias")
        },
        "step": {n: denoiser[n] for n in ("step_dense0", "step_dense1")},
    }


def make_prelude(policy, steps: int, batched_params=None):
    """(params, raw obs {key: (1, To, ...)}, key_data (2,) uint32) -> ((S, F) float32 FiLMs of the S DDIM steps in
    sampling order, blocks side by side as film_widths lists them; (Tp, Da) float32 x_T): the part of
    ``policy.predict_action(params, obs, key, "ddim", steps)`` before its denoising loop, with the same numbers.
    batched_params: None, or the params (or their jax.ShapeDtypeStructs) for a prelude that takes their
    prelude_weights list instead of params, runs the views' encoders as one (`encode_views_batched`) and gets the
    FiLMs from one matrix product; the same numbers up to rounding."""
    from dp_jax.diffusion import inference_timesteps
    from dp_jax.policy import PolicyNet

    unet = policy.net.denoiser
    timesteps = jnp.asarray(inference_timesteps(policy.schedule.num_train_steps, steps))
    names = list(film_widths(unet))

    def x_t(key_data):
        key = jax.random.split(jax.random.wrap_key_data(key_data))[0]
        return jax.random.normal(key, (1, policy.horizon, policy.action_dim), jnp.float32)[0]

    def prelude(params, obs, key_data):
        o = policy.normalize_obs({k: obs[k] for k in policy.obs_keys})
        cond = jnp.tile(policy.net.apply({"params": params}, o, method=PolicyNet.encode), (steps, 1))
        films = unet.films(params["denoiser"], timesteps, cond)
        return jnp.concatenate([films[n].astype(jnp.float32) for n in names], axis=1), x_t(key_data)

    layout = None if batched_params is None else jax.eval_shape(lambda p: _prelude_tree(policy, p), batched_params)

    def batched_prelude(weights, obs, key_data):
        tree = _unpack_prelude_weights(layout, weights)
        o = policy.normalize_obs({k: obs[k] for k in policy.obs_keys})
        cond = jnp.tile(encode_views_batched(policy, tree["encoders"], o), (steps, 1))
        film = tree["film"]
        films = unet.concatenated_films(tree["step"], film["kernel"], film["bias"], timesteps, cond)
        return films.astype(jnp.float32), x_t(key_data)

    return prelude if batched_params is None else batched_prelude


def _unpack_prelude_weights(layout, weights: list) -> dict:
    """prelude_weights' list back as _prelude_tree's dict (layout: its jax.ShapeDtypeStructs): the matrices as
    given, the rest sliced from the vector."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(layout)
    matrices, vector, start, out = iter(weights[:-1]), weights[-1], 0, []
    for path, leaf in leaves:
        if _is_matrix(path):
            out.append(next(matrices))
        else:
            size = int(np.prod(leaf.shape))
            out.append(vector[start : start + size].reshape(leaf.shape).astype(leaf.dtype))
            start += size
    return jax.tree.unflatten(treedef, out)


def unet_kernel_manifest(policy, sampler: str, steps: int) -> dict:
    """The manifest's "unet_kernels" entry: what dp_jax.runtime needs beside prelude.jaxexport and the U-Net's
    weights to run the DDIM loop on dp_jax.unet_kernels. Raises ValueError where the kernels do not apply."""
    from dp_jax.unet_kernels import ROWS, ddim_coefficients

    unet = policy.net.denoiser
    if not policy.net.flat_condition:
        raise ValueError("--unet_kernels: the kernels run a U-Net denoiser; this policy's is a transformer")
    if sampler != "ddim":
        raise ValueError(f"--unet_kernels: the kernels' loop is DDIM's; got --sampler={sampler}")
    if policy.horizon != ROWS or unet.n_groups != 8:
        raise ValueError(f"--unet_kernels: the kernels take horizon {ROWS} and 8 GroupNorm groups; this policy has "
                         f"horizon {policy.horizon} and {unet.n_groups} groups")  # fmt: skip
    stats = policy.stats["action"]
    return {
        "prelude": "prelude.jaxexport",
        "call": "prelude(weights, *observations (batch 1), key_data) -> (films (S, F) float32, x_T (Tp, Da))",
        "down_dims": [int(d) for d in unet.down_dims],
        "kernel_size": int(unet.kernel_size),
        "film_widths": film_widths(unet),
        "ddim_coefficients": ddim_coefficients(
            np.asarray(policy.schedule.alphas_cumprod), steps, policy.clip_sample
        ).tolist(),
        "action_offset": np.asarray(stats["offset"], np.float32).tolist(),
        "action_scale": np.asarray(stats["scale"], np.float32).tolist(),
    }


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
    unet_kernels=False,
    encoder_conv_impl="im2col",
    prelude_batch_views=None,
):
    """Writes the artifact of (policy, params) into out_dir (atomically: a temporary directory renamed when
    complete). obs_spec: {name: (per-frame shape, dtype name)} in policy.obs_keys order; source: where the
    weights came from (recorded in the manifest); unroll: denoising steps per sampler-loop iteration;
    quantize: None, or "int8" (`DiffusionPolicy.quantize_params`; U-Net policies only); unet_kernels: also write
    the kernel prelude (see the module docstring); encoder_conv_impl: how the exported ResNets run their
    convolutions (`dp_jax.models.vision.CONV_IMPLS`, the same parameters; None: as the policy trained). The default
    "im2col" leaves XLA no convolution op, so on a GPU the encoders run as one command buffer instead of ~150
    launches: an H100's batch-1 DDIM-1 call of the two-view policy took 3.57 ms against 6.01 (benchmarks/NOTES.md,
    session 40). prelude_batch_views: the kernel prelude runs the camera views' encoders as one
    (`encode_views_batched`) on weights stacked once at load (prelude_weights.jaxexport, `prelude_weights`); None
    (default): where the policy has two or more camera views of one shape. An H100's int8 two-view DDIM-16 call
    took 4.95 ms against 5.24 at 96x96 and 5.67 against 5.86 at 240x320 (benchmarks/NOTES.md, session 46).
    Returns out_dir."""
    if encoder_conv_impl is not None:
        if encoder_conv_impl not in ENCODER_CONV_IMPLS:
            raise ValueError(
                f"encoder_conv_impl {encoder_conv_impl!r}: expected one of {', '.join(ENCODER_CONV_IMPLS)}"
            )
        policy = dataclasses.replace(policy, net=policy.net.clone(encoder_conv_impl=encoder_conv_impl))
    sampler = sampler or policy.sampler
    steps = steps or policy.num_inference_steps
    if prelude_batch_views is None:
        views = policy.net.image_keys
        prelude_batch_views = len(views) > 1 and len({tuple(obs_spec[k][0]) for k in views}) == 1
    kernels = unet_kernel_manifest(policy, sampler, steps) if unet_kernels else None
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
    files = {"policy.jaxexport": exported.serialize()}
    if unet_kernels:
        one = [jax.ShapeDtypeStruct((1, *s.shape[1:]), s.dtype) for s in obs_specs]
        if prelude_batch_views:  # the prelude takes prelude_weights' list, made from the weights once, at load
            prepare = jax.jit(lambda flat: prelude_weights(policy, jax.tree.unflatten(treedef, flat)))
            files["prelude_weights.jaxexport"] = jax.export.export(prepare, platforms=tuple(platforms))(
                weight_specs
            ).serialize()
            prelude = make_prelude(policy, steps, jax.tree.unflatten(treedef, weight_specs))
            prelude_specs, as_params = jax.eval_shape(prepare, weight_specs), lambda weights: weights
            kernels["prelude_weights"] = "prelude_weights.jaxexport"
            kernels["call"] = kernels["call"].replace("prelude(weights,", "prelude(prelude_weights(weights),")
        else:
            prelude, prelude_specs = make_prelude(policy, steps), weight_specs
            as_params = lambda flat: jax.tree.unflatten(treedef, flat)
        kernels["prelude_batch_views"] = bool(prelude_batch_views)

        def kernel_prelude(weights, *obs_and_key):
            *obs, key_data = obs_and_key
            return prelude(as_params(weights), dict(zip(obs_keys, obs)), key_data)

        files["prelude.jaxexport"] = jax.export.export(jax.jit(kernel_prelude), platforms=tuple(platforms))(
            prelude_specs, *one, key_spec
        ).serialize()

    out_dir = Path(out_dir)
    if out_dir.exists():
        raise FileExistsError(f"{out_dir} exists; choose a new --out (nothing was written)")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        for name, data in files.items():
            (tmp / name).write_bytes(data)
        np.savez(tmp / "weights.npz", **{f"w{i}": np.asarray(w) for i, w in enumerate(weights)})
        task_info = TASKS.get(task, {"action_meaning": "see the training config", "control_hz": None})
        manifest = {
            "format": "dp_jax exported policy v1",
            "function": "policy.jaxexport",
            "weights": "weights.npz",
            "weight_paths": ["/".join(str(k.key) for k in path) for path, _ in with_paths],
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
            "unet_kernels": kernels,
            "encoder_conv_impl": policy.net.encoder_conv_impl if policy.net.image_keys else None,
        }
        manifest["sha256"] = {name: sha256(tmp / name) for name in (*files, "weights.npz")}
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
        f.workdir, f.out, f.checkpoint, f.sampler, f.steps, f.platforms, f.batch_size, f.quantize or None,
        f.unet_kernels, None if f.encoder_conv_impl == "trained" else f.encoder_conv_impl,
    )  # fmt: skip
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
    flags.DEFINE_bool("unet_kernels", False, "Also export the prelude of the CUDA-kernel DDIM loop (batch 1).")
    flags.DEFINE_enum(
        "encoder_conv_impl", "im2col", [*ENCODER_CONV_IMPLS, "trained"],
        "How the ResNets run their convolutions: im2col (matrix products; fastest measured), xla (convolution ops) "
        "or trained (as the training config says).",
    )  # fmt: skip
    cli.run(main)
