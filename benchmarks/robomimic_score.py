r"""A robomimic task from scripted demos: train, evaluate in robosuite, write the result JSON.

  python benchmarks/robomimic_score.py --config=configs/square.py:lowdim --config.dataset.path=square_200.hdf5 \
      --workdir=/tmp/square --result=benchmarks/results/square_lowdim_cnn.json [--commit=SHA]

The demos come from ``tools/make_demos.py --task=square|lift --n=200 [--images] --out=<file>.hdf5``, which writes
the expert's summary (episodes kept, expert success rate) beside them as ``<file>.json``; its figures go into the
result. Evaluations during training (``--config.eval.every_steps``) are listed under ``evaluations``;
``success_rate`` is the final one's. The final policy is evaluated on ``config.eval.num_episodes`` test inits (50,
seeds from 100000) in robosuite worker processes (``envs.robosuite_setup.robosuite_python()``: ``$DP_JAX_ROBOSUITE_PYTHON`` or ``.robosuite/``).

Under a job time limit (``--deadline_s``, with ``--config.train.time_limit_s`` stopping training before it), a
final evaluation that would not end in time (``--eval_s``) is not started: the same command again restores the
trained policy and evaluates only.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

STARTED = time.time()  # before the heavy imports below: --deadline_s counts from here

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from absl import flags
from ml_collections import config_flags

from dp_jax import cli, evaluate, train

_CONFIG = config_flags.DEFINE_config_file("config", None, "Config file and variant.", lock_config=False)
_WORKDIR = flags.DEFINE_string("workdir", None, "Training directory.", required=True)
_RESULT = flags.DEFINE_string("result", None, "Result JSON to write.", required=True)
_COMMIT = flags.DEFINE_string("commit", "unknown", "Git commit of the code that ran.")
_DEADLINE = flags.DEFINE_integer(
    "deadline_s", 0, "Seconds from the start by which the command must end (0: none)."
)
_EVAL_S = flags.DEFINE_integer("eval_s", 240, "Seconds the final evaluation takes (with --deadline_s).")
STAGE_KEYS = ("stage_names", "failed_stage_max_mean", "episode_stage_max")  # of the evaluation, where present


def main(argv):
    del argv
    config = _CONFIG.value
    demos_json = Path(config.dataset.path).with_suffix(".json")
    if not demos_json.exists():
        raise ValueError(f"{demos_json}: no demo summary beside the dataset (tools/make_demos.py writes one)")
    demos = json.loads(demos_json.read_text())
    config.eval.at_end = True
    config.eval.video_episodes = 0
    workdir = Path(_WORKDIR.value)
    eval_by = STARTED + _DEADLINE.value - _EVAL_S.value if _DEADLINE.value else None
    summary = train.train_and_evaluate(config, workdir, final_eval_by=eval_by)
    if summary["train_steps"] < config.train.num_steps:  # stopped by config.train.time_limit_s
        print(f"stopped at step {summary['train_steps']}: run the same command again to go on; no result written")
        return
    if summary.get("final_eval_postponed"):
        print(
            f"trained to step {summary['train_steps']}; the evaluation (~{_EVAL_S.value} s) would not end within "
            f"--deadline_s={_DEADLINE.value}: run the same command again to evaluate; no result written"
        )
        return
    steps = sorted({int(d.name.split("_")[1]) for d in workdir.glob("eval_*") if d.name.split("_")[1].isdigit()})
    evaluations = {}
    for step in steps:
        (_, folder), *_ = evaluate.eval_dirs(workdir, step, config)
        if (folder / "results.json").exists():
            evaluations[step] = json.loads((folder / "results.json").read_text())
    evaluation = evaluations[summary["train_steps"]]
    result = {
        "config": f"{config.task} {config.obs_type} {config.policy.backbone}",
        "success_rate": evaluation["success_rate"],
        "mean_score": evaluation["mean_score"],
        "n_episodes": evaluation["n_episodes"],
        "seeds": evaluation["seeds"],
        "episode_success": evaluation["episode_success"],
        # where the failures stop, for tasks with staged rewards (envs/robosuite_eval.py)
        **{k: evaluation[k] for k in STAGE_KEYS if k in evaluation},
        "evaluations": [{"step": k, "success_rate": v["success_rate"]} for k, v in evaluations.items()],
        "n_demos": demos["n_episodes"],
        "expert_success_rate": demos["expert_success_rate"],
        "demo_images": demos["images"],
        "train_steps": summary["train_steps"],
        "train_wall_s": summary["total_train_wall_s"],
        "samples_per_s": summary["samples_per_s"],
        "eval_wall_s": evaluation.get("eval_wall_s"),
        "n_workers": evaluation.get("n_workers"),
        "first_call_drift": evaluation.get("first_call_drift"),  # 0.0: the first policy call recomputes the same
        # camera frames that were noise, not a scene (envs/robosuite_eval.py): the renderings the workers repeated,
        # the runs abandoned for noise and run again, and the frames of the scored runs that reached the policy all
        # the same (0 unless the rendering failed and neither rendering again nor running again helped)
        "rerendered_frames": evaluation.get("rerendered_frames"),
        "noise_reruns": evaluation.get("noise_reruns"),
        "rerun_episodes": evaluation.get("rerun_episodes"),
        "noisy_frames": evaluation.get("noisy_frames"),
        "noisy_episodes": evaluation.get("noisy_episodes"),
        "batch_size": config.train.batch_size,
        "sampler": config.diffusion.sampler,
        "num_inference_steps": config.diffusion.num_inference_steps,
        "compute_dtype": config.policy.compute_dtype,
        "adam_mu_dtype": config.optim.mu_dtype,
        "ema_every": config.ema.every,
        **train.provenance(_COMMIT.value),
    }
    train.write_json_atomic(Path(_RESULT.value), result)
    lists = ("seeds", "episode_success", "episode_stage_max", "noisy_episodes", "rerun_episodes")
    print(json.dumps({k: v for k, v in result.items() if k not in lists}, indent=2))


if __name__ == "__main__":
    cli.run(main)
