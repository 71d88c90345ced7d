r"""Train the same Push-T policy from the zarr human data and from its LeRobot copy; compare policies and scores.

  python benchmarks/format_parity.py --config=configs/pusht.py:keypoint --config.dataset.path=<pusht zarr> \
      --workdir=/tmp/parity --result=benchmarks/results/pusht_keypoint_lerobot_vs_zarr.json [--commit=SHA] \
      [--config.train.num_steps=... other overrides]

The zarr arrays the config reads (``dp_jax.data.pusht.RAW_KEYS``: action, state and keypoint or img) are written as a LeRobot v3.0 dataset
(``dp_jax.data.lerobot.save_lerobot``, feature names ``observation.<key>``), then the config trains twice with the
same seed: once with ``dataset.format=zarr`` and once with ``dataset.format=lerobot`` on the copy. Both final EMA
policies are evaluated on the config's test seeds in gym-pusht. The result holds both scores and the largest
absolute difference between the two sets of EMA parameters (0.0 when the formats feed training identical data).
"""

from __future__ import annotations

import copy
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import numpy as np
from absl import flags
from ml_collections import config_flags

from dp_jax import cli, evaluate, train
from dp_jax.data import formats, pusht

_CONFIG = config_flags.DEFINE_config_file("config", None, "Config file and variant.", lock_config=False)
_WORKDIR = flags.DEFINE_string(
    "workdir", None, "Directory for the LeRobot copy and both training runs.", required=True
)
_RESULT = flags.DEFINE_string("result", None, "Result JSON to write.", required=True)
_COMMIT = flags.DEFINE_string("commit", "unknown", "Git commit of the code that ran.")


def main(argv):
    del argv
    base = _CONFIG.value
    if base.dataset.format != "zarr":
        raise ValueError(f"--config.dataset.format: the source must be zarr, got {base.dataset.format!r}")
    workdir = Path(_WORKDIR.value)
    raw_keys = list(pusht.RAW_KEYS[base.obs_type])
    lerobot_path = workdir / "pusht_lerobot"
    if not lerobot_path.exists():
        buffer = formats.load_dataset("zarr", base.dataset.path, {k: k for k in raw_keys})
        names = {k: base.dataset.key_map[k] for k in raw_keys}
        formats.save_dataset("lerobot", lerobot_path, buffer, progress=True, fps=10.0, feature_names=names)

    runs = {}
    for fmt, path in (("zarr", base.dataset.path), ("lerobot", str(lerobot_path))):
        config = copy.deepcopy(base)
        config.dataset.format, config.dataset.path = fmt, path
        config.eval.at_end, config.eval.video_episodes = True, 0
        summary = train.train_and_evaluate(config, workdir / fmt)
        evaluation = json.loads((workdir / fmt / f"eval_{summary['train_steps']}" / "results.json").read_text())
        _, params, _, _ = evaluate.load_policy(workdir / fmt)
        runs[fmt] = {"summary": summary, "eval": evaluation, "params": params}

    diffs = jax.tree.map(
        lambda a, b: float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)))),
        runs["zarr"]["params"],
        runs["lerobot"]["params"],
    )
    z, r = runs["zarr"]["eval"], runs["lerobot"]["eval"]
    result = {
        "config": f"pusht {base.obs_type} {base.policy.backbone}",
        "zarr_mean_score": z["mean_score"],
        "lerobot_mean_score": r["mean_score"],
        "zarr_success_rate": z["success_rate"],
        "lerobot_success_rate": r["success_rate"],
        "abs_score_gap": abs(z["mean_score"] - r["mean_score"]),
        "max_abs_ema_param_diff": max(jax.tree.leaves(diffs)),
        "n_episodes": z["n_episodes"],
        "seeds": z["seeds"],
        "env": z["env"],
        "train_steps": runs["zarr"]["summary"]["train_steps"],
        "n_params": runs["zarr"]["summary"]["n_params"],
        "down_dims": list(base.policy.unet.down_dims),
        "batch_size": base.train.batch_size,
        "sampler": z["sampler"],
        "num_inference_steps": z["num_inference_steps"],
        "train_wall_s": {k: v["summary"]["train_wall_s"] for k, v in runs.items()},
        **train.provenance(_COMMIT.value),
    }
    train.write_json_atomic(Path(_RESULT.value), result)
    print(json.dumps({k: v for k, v in result.items() if k != "seeds"}, indent=2))


if __name__ == "__main__":
    cli.run(main)
