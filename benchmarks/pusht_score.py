r"""Train a Push-T policy, evaluate it on the paper's 50 test seeds, write the result JSON.

  python benchmarks/pusht_score.py --config=configs/pusht.py:keypoint --config.dataset.path=... \
      --workdir=/tmp/run --result=benchmarks/results/pusht_keypoint_cnn.json [--commit=SHA]

The result carries the keys the project's result files share (score, steps, wall-clock, device, versions).
"""

from __future__ import annotations

import datetime
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
from absl import flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

from dp_jax import cli, evaluate, train  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file("config", None, "Config file and variant.", lock_config=False)
_WORKDIR = flags.DEFINE_string("workdir", None, "Training directory.", required=True)
_RESULT = flags.DEFINE_string("result", None, "Result JSON to write.", required=True)
_COMMIT = flags.DEFINE_string("commit", "unknown", "Git commit of the code that ran.")
_EVAL_EPISODES = flags.DEFINE_integer("eval_episodes", 50, "Test episodes (seeds 100000..).")
_TRAIN_BUDGET_S = flags.DEFINE_float(
    "train_budget_s",
    None,
    "If set, num_steps is chosen from a timed probe so that training takes about this long.",
)


def steps_for_budget(config, budget_s: float) -> int:
    """Optimizer steps that fit budget_s at the probed speed, rounded down to whole log intervals."""
    from train_throughput import measure_config

    probe = measure_config(config, calls=3)
    unit = config.train.log_every
    steps = max(unit, int(budget_s * 1e3 / probe["ms_per_step"]) // unit * unit)
    print(
        f"probe: {probe['ms_per_step']:.2f} ms/step, compile {probe['compile_s']:.0f}s -> {steps} steps",
        flush=True,
    )
    return steps


def main(argv):
    del argv
    config = _CONFIG.value
    if _TRAIN_BUDGET_S.value:
        config.train.num_steps = steps_for_budget(config, _TRAIN_BUDGET_S.value)
        config.train.checkpoint_every = config.train.num_steps
    summary = train.train_and_evaluate(config, _WORKDIR.value)
    policy, params, config, step = evaluate.load_policy(_WORKDIR.value)
    r = evaluate.evaluate_policy(
        policy,
        params,
        config,
        Path(_WORKDIR.value) / f"eval_{step}",
        num_episodes=_EVAL_EPISODES.value,
        video_episodes=0,
    )
    result = {
        "config": f"pusht {config.obs_type} {config.policy.backbone}",
        "mean_score": r["mean_score"],
        "success_rate": r["success_rate"],
        "n_episodes": r["n_episodes"],
        "seeds": r["seeds"],
        "episode_max_reward": r["episode_max_reward"],
        "sampler": r["sampler"],
        "num_inference_steps": r["num_inference_steps"],
        "train_steps": summary["train_steps"],
        "train_wall_s": summary["train_wall_s"],
        "samples_per_s": summary["samples_per_s"],
        "batch_size": config.train.batch_size,
        "compute_dtype": config.policy.compute_dtype,
        "eval_wall_s": r["eval_wall_s"],
        "device": jax.devices()[0].device_kind,
        "jax_version": jax.__version__,
        "commit": _COMMIT.value,
        "date": datetime.date.today().isoformat(),
    }
    out = Path(_RESULT.value)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, out)
    print(json.dumps({k: v for k, v in result.items() if k not in ("seeds", "episode_max_reward")}, indent=2))


if __name__ == "__main__":
    cli.run(main)
