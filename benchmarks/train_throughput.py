r"""Steady-state training throughput of dp_jax configs (data pipeline, optimizer and EMA included).

  python benchmarks/train_throughput.py --dataset_dir=DIR --variants=keypoint,image,two_view \
      --dtypes=float32,bfloat16 [--calls=5] [--set=optim.mu_dtype=bfloat16,ema.every=10] [--gpus=1,2,4,8] \
      [--out=throughput.json]

Variants are configs/pusht.py's (DIR holds pusht_keypoint.zarr / pusht_image.zarr, or the full
pusht_cchi_v7_replay.zarr for both) plus ``two_view``: configs/square.py:image (two 84x84 views cropped to
76x76, eef pose and gripper, 10-dim actions, batch 64) on a synthetic robomimic file of Lift ph's size (9,666
steps, random pixels; speed does not depend on the values), written to a temporary folder. Each row is one
(variant, dtype): compile time, then `calls` timed calls of the jitted multi-step train step. --set overrides
config entries of every variant (each value parsed as the type of the entry it replaces), so an option's A/B is
two runs of this script on one machine.

--gpus=1,2,4,8 times every row on each of those device counts (data parallel over the first N devices, the config's
batch size per device, so the global batch grows with N; counts above the devices present are left out) and adds
the data-parallel scaling: per (variant, dtype) the samples/s at each count and the scaling efficiency at the
largest, samples/s(N) / (N / n * samples/s(n)) against the smallest count n; the top-level ``scaling_efficiency``
is the lowest of these (benchmarks/gpu/scaling.sh writes it as results/scaling_<card>.json).
"""

from __future__ import annotations

import datetime
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import h5py
import jax
import numpy as np
from absl import app, flags

from configs import pusht, square
from dp_jax import datasets, train, training
from dp_jax.policy import DiffusionPolicy

_DATASET_DIR = flags.DEFINE_string("dataset_dir", ".carry", "Directory with the Push-T zarr files.")
_VARIANTS = flags.DEFINE_list("variants", ["keypoint", "image"], "configs/pusht.py variants, or two_view.")
_DTYPES = flags.DEFINE_list("dtypes", ["float32", "bfloat16"], "Compute dtypes.")
_CALLS = flags.DEFINE_integer("calls", 5, "Timed calls per row.")
_STEPS_PER_CALL = flags.DEFINE_integer("steps_per_call", 50, "Optimizer steps per call.")
_SET = flags.DEFINE_list("set", [], "Config overrides for every variant, KEY=VALUE (e.g. ema.every=10).")
_GPUS = flags.DEFINE_list("gpus", [], "Device counts to time each row on, e.g. 1,2,4,8 (empty: every device).")
_COMMIT = flags.DEFINE_string("commit", "unknown", "Git commit of the code that ran.")
_OUT = flags.DEFINE_string("out", None, "JSON output path.")


def dataset_path(variant: str) -> str:
    d = Path(_DATASET_DIR.value)
    obs = "image" if "image" in variant else "keypoint"
    for name in (f"pusht_{obs}.zarr", "pusht_cchi_v7_replay.zarr"):
        if (d / name).exists():
            return str(d / name)
    raise FileNotFoundError(f"{d}: no pusht_{obs}.zarr or pusht_cchi_v7_replay.zarr")


def write_synthetic_robomimic(path: Path, n_steps: int = 9666, episode_len: int = 150, seed: int = 0) -> None:
    """A robomimic-layout file for configs/square.py:image: ``n_steps`` steps in episodes of ``episode_len``,
    random uint8 84x84 views, eef pose, gripper and absolute 7-dim actions (pos, axis-angle, gripper +-1)."""
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        for i, start in enumerate(range(0, n_steps, episode_len)):
            n = min(episode_len, n_steps - start)
            g = f.create_group(f"data/demo_{i}")
            for key in ("agentview_image", "robot0_eye_in_hand_image"):
                g[f"obs/{key}"] = rng.integers(0, 256, (n, 84, 84, 3), dtype=np.uint8)
            g["obs/robot0_eef_pos"] = rng.normal(size=(n, 3))
            quat = rng.normal(size=(n, 4))
            g["obs/robot0_eef_quat"] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
            g["obs/robot0_gripper_qpos"] = rng.normal(size=(n, 2))
            g["actions"] = np.concatenate(
                [rng.uniform(-0.5, 0.5, (n, 3)), rng.uniform(-1.5, 1.5, (n, 3)), rng.choice([-1.0, 1.0], (n, 1))],
                axis=1,
            )


def measure_config(config, calls: int, num_devices: int = 0) -> dict:
    """Compile time and steady-state speed of config's train step on the first num_devices devices (0: all), with
    config.train.batch_size as the global batch: `calls` timed calls after the first."""
    mesh = training.make_mesh(num_devices)
    data = datasets.load_training_data(config)
    policy = DiffusionPolicy.from_config(config, data.stats, data.action_dim)
    optimizer = training.make_optimizer(config)
    example = data.example_obs  # (1, To, ...)
    state = jax.jit(lambda r: training.create_train_state(policy, optimizer, r, example))(jax.random.PRNGKey(0))
    state = training.replicate(state, mesh)
    device_data = training.replicate(data.device_data, mesh)
    step = training.make_train_step(policy, optimizer, config, mesh)
    t0 = time.perf_counter()
    state, m = step(state, device_data)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(calls):
        state, m = step(state, device_data)
    jax.block_until_ready(m)
    wall = time.perf_counter() - t0
    n_steps = calls * config.train.steps_per_call
    return {
        "n_devices": mesh.size,
        "batch_size": config.train.batch_size,
        "n_params": state.layout.n_params,
        "compile_s": compile_s,
        "ms_per_step": 1e3 * wall / n_steps,
        "samples_per_s": n_steps * config.train.batch_size / wall,
        "final_loss": float(m["loss"][-1]),
    }


def variant_config(variant: str, dtype: str, tmp: str):
    """The config of a variant (see the module docstring); two_view's synthetic dataset is written under tmp."""
    if variant == "two_view":
        config = square.get_config("image")
        config.dataset.path = str(Path(tmp) / "synthetic_image_abs.hdf5")
        write_synthetic_robomimic(Path(config.dataset.path))
    else:
        config = pusht.get_config(variant)
        config.dataset.path = dataset_path(variant)
    config.policy.compute_dtype = dtype
    config.train.steps_per_call = _STEPS_PER_CALL.value
    config.train.num_steps = 100 * _STEPS_PER_CALL.value
    return override(config, _SET.value)


def override(config, items: list[str]):
    """config with each "a.b=value" of items set, value parsed as the type of the entry it replaces."""
    for item in items:
        key, sep, text = item.partition("=")
        *parents, leaf = key.split(".")
        node = config
        for name in parents:
            node = node.get(name)
        if not sep or node is None or leaf not in node:
            raise ValueError(f"--set: {item!r} is not KEY=VALUE for an existing config entry")
        old = node[leaf]
        node[leaf] = text.lower() in ("1", "true") if isinstance(old, bool) else type(old)(text)
    return config


def measure(variant: str, dtype: str, num_devices: int = 0) -> dict:
    """One row; with num_devices > 0 on that many devices with the config's batch size on each."""
    with tempfile.TemporaryDirectory() as tmp:
        config = variant_config(variant, dtype, tmp)
        config.train.batch_size *= max(num_devices, 1)
        return {"variant": variant, "dtype": dtype, **measure_config(config, _CALLS.value, num_devices)}


def scaling(rows: list[dict]) -> dict:
    """Rows of several device counts -> {"<variant>_<dtype>": {"samples_per_s": {count: samples/s},
    "scaling_efficiency": at the largest count against the smallest, samples/s(N) / (N / n * samples/s(n))}}."""
    by_config: dict[str, dict[int, float]] = {}
    for r in rows:
        by_config.setdefault(f"{r['variant']}_{r['dtype']}", {})[r["n_devices"]] = r["samples_per_s"]
    out = {}
    for name, rate in by_config.items():
        low, high = min(rate), max(rate)
        out[name] = {
            "samples_per_s": {str(n): v for n, v in sorted(rate.items())},
            "scaling_efficiency": rate[high] / (high / low * rate[low]),
        }
    return out


def main(argv):
    del argv
    try:
        counts = sorted({int(n) for n in _GPUS.value})
    except ValueError:
        raise app.UsageError(f"--gpus={','.join(_GPUS.value)}: not a list of device counts") from None
    if counts and counts[0] < 1:
        raise app.UsageError(f"--gpus: device counts must be >= 1 (got {counts[0]})")
    present = jax.device_count()
    if any(n > present for n in counts):
        print(f"--gpus: leaving out {[n for n in counts if n > present]}: only {present} devices", flush=True)
    counts = [n for n in counts if n <= present]
    result = {
        "device": jax.devices()[0].device_kind,
        "jax_version": jax.__version__,
        "date": datetime.date.today().isoformat(),
        "commit": _COMMIT.value,
        "config_overrides": _SET.value,
        "rows": [],
    }
    if counts:
        result["max_gpus"] = counts[-1]
    for variant in _VARIANTS.value:
        for dtype in _DTYPES.value:
            for n in counts or [0]:
                r = measure(variant, dtype, n)
                result["rows"].append(r)
                print(
                    f"{variant:22s} {dtype:9s} {r['n_devices']} dev  batch {r['batch_size']:4d}  "
                    f"{r['ms_per_step']:8.2f} ms/step  {r['samples_per_s']:9.0f} samples/s  "
                    f"compile {r['compile_s']:.0f}s  loss {r['final_loss']:.3f}",
                    flush=True,
                )
                if counts:
                    result["scaling"] = scaling(result["rows"])
                    result["scaling_efficiency"] = min(e["scaling_efficiency"] for e in result["scaling"].values())
                if _OUT.value:  # after every row, so a run cut off by its time limit keeps the rows it measured
                    train.write_json_atomic(Path(_OUT.value), result)


if __name__ == "__main__":
    app.run(main)
