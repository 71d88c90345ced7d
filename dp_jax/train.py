r"""Train a diffusion policy: one loop for every task; tasks differ only by config.

  python -m dp_jax.train --config=configs/pusht.py[:variant] [--config.key=value ...] [--workdir=DIR]

Resumes from the latest checkpoint when DIR already has one. With --config.train.time_limit_s=S a run checkpoints
and stops once S seconds have passed (the learning-rate schedule still spans num_steps), so a long recipe can be
trained in several runs under a job time limit. Writes to DIR:
  checkpoints/<step>/   orbax checkpoints (params, EMA params, optimizer state, step, RNG) + config and stats JSON
  tb/                   TensorBoard scalars (loss, learning rate, validation loss, rollout scores)
  train_summary.json    steps, wall-clock and throughput of the run; total_train_wall_s adds up the resumed runs
                        (written when training ends, before the final evaluation)
  eval_<step>/          rollout results and a video, when periodic evaluation is on (eval_<step>_<env>/ for the
                        second and later simulators of config.eval.envs)
"""

from __future__ import annotations

import datetime
import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import tqdm
from absl import app, flags
from ml_collections import config_flags

from dp_jax import checkpoint, cli, datasets, training
from dp_jax.policy import DiffusionPolicy


def default_workdir(config: ml_collections.ConfigDict) -> str:
    return os.path.join("runs", f"{config.task}_{config.obs_type}_{config.policy.backbone}")


def write_json_atomic(path: Path, obj) -> None:
    """Writes obj as JSON to path (its folder created if needed) through a temporary file and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    os.replace(tmp, path)


def provenance(commit: str) -> dict:
    """What every benchmark result file records of its run: device (the first device's kind), jax_version, the
    git commit of the code that ran, and today's date."""
    return {
        "device": jax.devices()[0].device_kind,
        "jax_version": jax.__version__,
        "commit": commit,
        "date": datetime.date.today().isoformat(),
    }


def previous_runs_wall_s(summary_path: Path, start_step: int) -> float:
    """Wall-clock seconds of the earlier runs that trained this workdir up to start_step (0.0 for a fresh run).

    Taken from the summary the last run wrote, if it ended at start_step; a run killed before writing its summary
    (or a fresh workdir) contributes nothing, so the total is a lower bound after a crash.
    """
    if not start_step or not summary_path.exists():
        return 0.0
    previous = json.loads(summary_path.read_text())
    if previous.get("train_steps") != start_step:
        return 0.0
    return float(previous.get("total_train_wall_s", previous["train_wall_s"]))


def train_and_evaluate(
    config: ml_collections.ConfigDict, workdir: str | Path, final_eval_by: float | None = None
) -> dict:
    """Trains (resuming if workdir has a checkpoint), checkpoints, evaluates periodically. Returns the summary.

    The summary (train_summary.json) is written when training ends, before the final evaluation, so a run stopped
    during that evaluation keeps it; the same command then only evaluates. final_eval_by: the latest
    ``time.time()`` at which the final evaluation may start (a job's deadline less the evaluation's expected
    duration); past it the evaluation is left to the next run of the same command, and the summary says
    ``"final_eval_postponed": true``.
    """
    workdir = Path(workdir)
    t_start = time.time()
    mesh = training.make_mesh(config.train.num_devices)
    if config.train.batch_size % mesh.size:
        raise ValueError(
            f"config.train.batch_size={config.train.batch_size} is not divisible by the {mesh.size} devices"
        )

    data = datasets.load_training_data(config)
    if config.eval.every_steps or config.eval.at_end:
        from dp_jax import evaluate  # checked before training, not after it

        for env in config.eval.get("envs") or (None,):
            try:
                env = evaluate.resolve_env(config, env)
            except ValueError as e:
                raise ValueError(f"config.eval.envs: {e}") from None
            evaluate.check_env(config, env)
    policy = DiffusionPolicy.from_config(config, data.stats, data.action_dim)
    optimizer = training.make_optimizer(config)
    example_obs = data.example_obs  # (1, To, ...)

    ckpt = checkpoint.Checkpointer(workdir, max_to_keep=config.train.max_checkpoints)
    rng = jax.random.PRNGKey(config.seed)
    init = lambda r: training.create_train_state(policy, optimizer, r, example_obs)
    abstract = jax.eval_shape(init, rng)
    shardings = training.state_shardings(abstract, mesh, config.train.shard_params)
    if ckpt.latest_step() is not None:  # restored straight into this run's shardings, whatever wrote it
        state = ckpt.restore(
            jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shardings)
        )
        print(f"resumed from {workdir / 'checkpoints' / str(ckpt.latest_step())}")
    else:
        state = jax.jit(init, out_shardings=shardings)(rng)
    n_params = state.layout.n_params
    device_data = training.replicate(data.device_data, mesh)
    train_step = training.make_train_step(policy, optimizer, config, mesh, shardings)
    val_loss = None
    if data.val_windows.shape[0]:
        val_data = training.DeviceData(
            arrays=device_data.arrays, windows=training.replicate(data.val_windows, mesh)
        )
        val_loss = training.make_val_loss(policy, config.train.batch_size)
        val_rng = jax.random.PRNGKey(config.seed + 1)  # the same validation batch at every log step
    config_json = json.loads(config.to_json_best_effort())
    meta_json = data.meta_json()

    from tensorboardX import SummaryWriter  # light; imported here so `import dp_jax.train` stays cheap

    writer = SummaryWriter(str(workdir / "tb"))
    lr_schedule = training.learning_rate_schedule(config)
    t = config.train
    step = start_step = int(state.step)
    final_eval = bool(config.eval.every_steps or config.eval.at_end)

    def evaluate_at(step, missing_only=False):  # called only when evaluation is configured (`evaluate` imported)
        for i, (env, out_dir) in enumerate(evaluate.eval_dirs(workdir, step, config)):
            if missing_only and (out_dir / "results.json").exists():
                continue
            result = evaluate.evaluate_policy(
                policy, state.ema_params, config, out_dir, num_episodes=config.eval.num_episodes, env=env
            )
            tag = "eval" if i == 0 else f"eval_{env}"
            writer.add_scalar(f"{tag}/mean_score", result["mean_score"], step)
            writer.add_scalar(f"{tag}/success_rate", result["success_rate"], step)
            print(
                f"step {step}: mean_score {result['mean_score']:.3f}, success_rate "
                f"{result['success_rate']:.3f} over {result['n_episodes']} episodes ({result['env']}); "
                f"results in {out_dir}",
                flush=True,
            )

    if step >= t.num_steps:  # e.g. a run stopped during its final evaluation, which the end of this one finishes
        print(f"{workdir}: already trained to step {step} (config.train.num_steps={t.num_steps})")
    print(
        f"{policy.net.denoiser.__class__.__name__}: {n_params / 1e6:.2f}M parameters; "
        f"{data.n_train_windows} training windows from {data.n_train_episodes} episodes; "
        f"devices: {mesh.size} x {jax.devices()[0].device_kind}"
    )

    bar = tqdm.tqdm(
        total=t.num_steps,
        initial=step,
        desc="train",
        unit="step",
        dynamic_ncols=True,
        disable=not sys.stderr.isatty() and os.environ.get("DP_JAX_PROGRESS") != "1",
    )
    steady_steps, steady_time, t_compiled, paused_s = 0, 0.0, None, 0.0
    time_limit_s = t.time_limit_s
    losses = []
    while step < t.num_steps:
        state, metrics = train_step(state, device_data)
        losses.append(metrics["loss"])
        step += t.steps_per_call
        if t_compiled is None:
            jax.block_until_ready(state.step)
            t_compiled = time.time()
        else:
            steady_steps += t.steps_per_call
        bar.update(t.steps_per_call)
        t_pause = None  # time spent below on validation, checkpoints and rollouts is not training time
        if step % t.log_every == 0 or step >= t.num_steps:
            loss = float(jnp.mean(jnp.concatenate(losses)))  # the only host sync: once per log interval
            losses = []
            elapsed = time.time() - t_compiled - paused_s if steady_steps else 0.0
            steady_time = elapsed
            rate = steady_steps / elapsed if elapsed else 0.0
            writer.add_scalar("train/loss", loss, step)
            writer.add_scalar("train/learning_rate", float(lr_schedule(step)), step)
            writer.add_scalar("train/steps_per_s", rate, step)
            t_pause = time.time()
            line = f"step {step}: loss {loss:.4f}"
            postfix = {"loss": f"{loss:.4f}"}
            if val_loss is not None:
                v = float(val_loss(state.ema_params, val_data, val_rng))
                writer.add_scalar("val/loss_ema", v, step)
                line += f", val loss (EMA) {v:.4f}"
                postfix["val_loss_ema"] = f"{v:.4f}"
            bar.set_postfix(postfix, steps_per_s=f"{rate:.1f}")
            if bar.disable:
                print(f"{line}, {rate:.1f} steps/s", flush=True)
        t_pause = t_pause or time.time()
        if step % t.checkpoint_every == 0 or step >= t.num_steps:
            ckpt.save(step, state, config_json, meta_json)
        if config.eval.every_steps and step % config.eval.every_steps == 0 and step < t.num_steps:
            evaluate_at(step)
        paused_s += time.time() - t_pause
        if time_limit_s and step < t.num_steps and time.time() - t_start >= time_limit_s:
            if step % t.checkpoint_every:
                ckpt.save(step, state, config_json, meta_json)
            print(f"time limit of {time_limit_s:g}s reached at step {step}; the same command resumes", flush=True)
            break
    bar.close()
    ckpt.close()

    summary_path = workdir / "train_summary.json"
    stored = json.loads(summary_path.read_text()) if step == start_step and summary_path.exists() else {}
    if stored.get("train_steps") == step:  # trained by an earlier run: keep that run's summary
        summary = stored
    else:
        train_wall_s = time.time() - t_start
        summary = {
            "train_steps": step,
            "resumed_from_step": start_step,
            "train_wall_s": train_wall_s,
            "total_train_wall_s": train_wall_s + previous_runs_wall_s(summary_path, start_step),
            "steady_steps_per_s": steady_steps / steady_time if steady_time else None,
            "samples_per_s": steady_steps * t.batch_size / steady_time if steady_time else None,
            "n_params": int(n_params),
            "device": jax.devices()[0].device_kind,
            "n_devices": mesh.size,
            "jax_version": jax.__version__,
        }
        write_json_atomic(summary_path, summary)
    print(f"checkpoints: {workdir / 'checkpoints'}\ntensorboard: {workdir / 'tb'}\nsummary: {summary_path}")
    if step >= t.num_steps and final_eval:
        if final_eval_by is not None and time.time() > final_eval_by:
            print(
                f"final evaluation of step {step} postponed (no time left): the same command runs it", flush=True
            )
            summary = dict(summary, final_eval_postponed=True)
        else:
            evaluate_at(step, missing_only=True)  # missing_only: a resumed final evaluation keeps what it has
    writer.close()
    return summary


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {' '.join(argv[1:])}")
    config = flags.FLAGS.config
    if config is None:
        raise app.UsageError("--config is required, e.g. --config=configs/pusht.py")
    from dp_jax import distributed

    distributed.initialize_from_env()  # a no-op for a single process
    train_and_evaluate(config, flags.FLAGS.workdir or default_workdir(config))


if __name__ == "__main__":
    config_flags.DEFINE_config_file("config", None, "Config file, e.g. configs/pusht.py:image.", lock_config=True)
    flags.DEFINE_string("workdir", None, "Output directory (default: runs/<task>_<obs>_<backbone>).")
    cli.run(main)
