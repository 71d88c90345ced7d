r"""Train a Push-T policy, evaluate it on the paper's 50 test seeds, write the result JSON.

  python benchmarks/pusht_score.py --config=configs/pusht.py:keypoint --config.dataset.path=... \
      --workdir=/tmp/run --result=benchmarks/results/pusht_keypoint_cnn.json [--commit=SHA]

The result carries the keys the project's result files share (score, steps, wall-clock, device, versions). With
periodic evaluation (--config.eval.every_steps or --eval_every_fraction) every evaluated policy is listed under
`checkpoint_scores`, and `mean_score` / `success_rate` are those of the best one: the paper's "max over
checkpoints" protocol, on the same 50 test seeds (so optimistic by selection); `final_mean_score` is the last one.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from absl import flags
from ml_collections import config_flags

from dp_jax import cli, evaluate, train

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
_MJX_VS_REFERENCE = flags.DEFINE_string(
    "mjx_vs_reference",
    None,
    "If set, every evaluation also runs in MJX Push-T (config.eval.envs) and this JSON compares the two simulators.",
)
_EVAL_EVERY_FRACTION = flags.DEFINE_float(
    "eval_every_fraction",
    None,
    "With --train_budget_s: evaluate the EMA policy every this fraction of the run (0.2: five evaluations).",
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


def checkpoint_results(workdir: Path, suffix: str = "") -> list[dict]:
    """The results.json of every eval_<step><suffix>/ directory the training run wrote, in step order."""
    found = []
    for d in workdir.glob(f"eval_*{suffix}"):
        step = d.name[len("eval_") : len(d.name) - len(suffix)]
        if step.isdigit() and (d / "results.json").exists():
            found.append((int(step), d / "results.json"))
    return [dict(json.loads(p.read_text()), step=step) for step, p in sorted(found)]


def mjx_vs_reference(gym_evals: list[dict], mjx_evals: list[dict]) -> dict:
    """Per-checkpoint scores of the same policies in gym-pusht and MJX Push-T, and the largest gap."""
    mjx = {r["step"]: r for r in mjx_evals}
    rows = [
        {
            "step": g["step"],
            "reference_mean_score": g["mean_score"],
            "mjx_mean_score": mjx[g["step"]]["mean_score"],
            "reference_success_rate": g["success_rate"],
            "mjx_success_rate": mjx[g["step"]]["success_rate"],
        }
        for g in gym_evals
        if g["step"] in mjx
    ]
    return {
        "checkpoints": rows,
        "max_abs_score_gap": max(abs(r["reference_mean_score"] - r["mjx_mean_score"]) for r in rows),
    }


def main(argv):
    del argv
    config = _CONFIG.value
    workdir = Path(_WORKDIR.value)
    if _TRAIN_BUDGET_S.value:
        config.train.num_steps = steps_for_budget(config, _TRAIN_BUDGET_S.value)
        config.train.checkpoint_every = config.train.num_steps
        if _EVAL_EVERY_FRACTION.value:
            unit = config.train.log_every
            config.eval.every_steps = max(
                unit, int(config.train.num_steps * _EVAL_EVERY_FRACTION.value) // unit * unit
            )
    if _MJX_VS_REFERENCE.value:
        config.eval.envs = ("pusht_gym", "pusht_mjx")
    config.eval.num_episodes = _EVAL_EPISODES.value
    config.eval.video_episodes = 0
    summary = train.train_and_evaluate(config, workdir)
    evals = checkpoint_results(workdir)
    finished = summary["train_steps"] >= config.train.num_steps  # not stopped by config.train.time_limit_s
    if not evals or (finished and evals[-1]["step"] != summary["train_steps"]):  # final policy not yet evaluated
        policy, params, _, step = evaluate.load_policy(workdir)
        for env, out_dir in evaluate.eval_dirs(workdir, step, config):  # as the periodic evaluations
            evaluate.evaluate_policy(
                policy, params, config, out_dir, num_episodes=_EVAL_EPISODES.value, video_episodes=0, env=env
            )
        evals = checkpoint_results(workdir)
    best = max(evals, key=lambda r: r["mean_score"])
    final = evals[-1]
    result = {
        "config": f"pusht {config.obs_type} {config.policy.backbone}",
        "mean_score": best["mean_score"],
        "success_rate": best["success_rate"],
        "n_episodes": best["n_episodes"],
        "seeds": best["seeds"],
        "episode_max_reward": best["episode_max_reward"],
        "best_step": best["step"],
        "final_mean_score": final["mean_score"],
        "final_success_rate": final["success_rate"],
        "checkpoint_scores": [
            {"step": r["step"], "mean_score": r["mean_score"], "success_rate": r["success_rate"]} for r in evals
        ],
        "sampler": best["sampler"],
        "num_inference_steps": best["num_inference_steps"],
        "train_steps": summary["train_steps"],
        "train_wall_s": summary["total_train_wall_s"],  # every run that trained this workdir, resumed ones added
        "train_wall_s_last_run": summary["train_wall_s"],
        "num_steps_planned": config.train.num_steps,
        "samples_per_s": summary["samples_per_s"],
        "batch_size": config.train.batch_size,
        "max_train_episodes": config.dataset.max_train_episodes,  # 0: every episode but the validation ones
        "compute_dtype": config.policy.compute_dtype,
        "steps_per_call": config.train.steps_per_call,
        "adam_mu_dtype": config.optim.mu_dtype,
        "ema_every": config.ema.every,
        "eval_wall_s": sum(r["eval_wall_s"] for r in evals),
        **train.provenance(_COMMIT.value),
    }
    train.write_json_atomic(Path(_RESULT.value), result)
    if _MJX_VS_REFERENCE.value:
        shared = {
            k: result[k] for k in ("config", "n_episodes", "seeds", "device", "jax_version", "commit", "date")
        }
        comparison = dict(shared, **mjx_vs_reference(evals, checkpoint_results(workdir, "_pusht_mjx")))
        train.write_json_atomic(Path(_MJX_VS_REFERENCE.value), comparison)
        print(f"MJX vs gym-pusht: max |score gap| {comparison['max_abs_score_gap']:.3f} over the checkpoints")
    print(json.dumps({k: v for k, v in result.items() if k not in ("seeds", "episode_max_reward")}, indent=2))


if __name__ == "__main__":
    cli.run(main)
