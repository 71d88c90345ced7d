r"""MJX Lift end to end: scripted demos, training, batched evaluation; writes the result JSON with the three timings.

  python benchmarks/lift_score.py [--config=configs/lift.py:state] --workdir=/tmp/lift \
      --result=benchmarks/results/lift_mjx_state_cnn.json [--commit=SHA]

The demos are generated at ``config.dataset.path`` (relative to the working directory; an existing complete set is
reused); ``demo_wall_s`` is the generation time recorded in the demos' summary JSON. Training and the final evaluation
(``config.eval.num_episodes`` batched MJX episodes, 500 in the default variant) are the training loop's own.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from absl import flags
from ml_collections import config_flags

from dp_jax import cli, train

_CONFIG = config_flags.DEFINE_config_file(
    "config",
    str(Path(__file__).resolve().parents[1] / "configs" / "lift.py"),
    "Config file and variant.",
    lock_config=False,
)
_WORKDIR = flags.DEFINE_string("workdir", None, "Training directory.", required=True)
_RESULT = flags.DEFINE_string("result", None, "Result JSON to write.", required=True)
_COMMIT = flags.DEFINE_string("commit", "unknown", "Git commit of the code that ran.")


def main(argv):
    del argv
    from envs.lift_mjx import task

    config = _CONFIG.value
    config.eval.at_end = True
    demos = task.ensure_demos(config.dataset.path, config.dataset.n_demos, config.dataset.seed)
    demo_summary = json.loads(demos.with_name(demos.name.removesuffix(".zarr") + ".json").read_text())

    workdir = Path(_WORKDIR.value)
    summary = train.train_and_evaluate(config, workdir)
    evaluation = json.loads((workdir / f"eval_{summary['train_steps']}" / "results.json").read_text())
    result = {
        "config": f"lift_mjx {config.obs_type} {config.policy.backbone}",
        "success_rate": evaluation["success_rate"],
        "mean_score": evaluation["mean_score"],
        "n_episodes": evaluation["n_episodes"],
        "n_demos": demo_summary["n_episodes"],
        "expert_success_rate": demo_summary["expert_success_rate"],
        "demo_wall_s": demo_summary["seconds"],  # the generator's own clock, compilation included
        "train_wall_s": summary["train_wall_s"],
        "eval_wall_s": evaluation["eval_wall_s"],
        "train_steps": summary["train_steps"],
        "samples_per_s": summary["samples_per_s"],
        "batch_size": config.train.batch_size,
        "sampler": config.diffusion.sampler,
        "num_inference_steps": config.diffusion.num_inference_steps,
        **train.provenance(_COMMIT.value),
    }
    train.write_json_atomic(Path(_RESULT.value), result)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    cli.run(main)
