r"""Evaluate a trained policy (EMA weights) in simulation with the paper's protocol.

  python -m dp_jax.evaluate --workdir=DIR [--checkpoint=STEP] [--num_episodes=50] [--sampler=ddim --steps=16]
      [--env=pusht_gym|pusht_mjx|lift_mjx|robosuite] [--latency_steps=0] [--quantize=int8]

Push-T runs in the community simulator (gym-pusht, pymunk physics): test seeds 100000.. with the original env's
initial states, 300 steps, To=2 / Ta=8. Reports mean_score (mean over episodes of the per-episode max reward) and
success_rate (max coverage > 0.95). The robomimic tasks (configs/square.py, can.py, lift.py:robomimic_*) run in
robosuite worker processes (envs/robosuite_eval.py): 50 inits from seed 100000, 400 steps (ph) / 500 (mh). Writes DIR/eval_<step>/results.json and rollouts.mp4
(DIR/eval_<step>_int8/ with --quantize=int8: the U-Net's convolution kernels in int8, as the export makes them).
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from absl import app, flags

from dp_jax import checkpoint, cli, normalizer, training
from dp_jax.policy import DiffusionPolicy


def load_policy(
    workdir: str | Path, step: int | None = None
) -> tuple[DiffusionPolicy, dict, ml_collections.ConfigDict, int]:
    """-> (policy, EMA params, config, step) from a checkpoint; needs no training config or dataset."""
    ckpt = checkpoint.Checkpointer(workdir, read_only=True)
    step, config_json, meta = ckpt.load_json(step)
    config = ml_collections.ConfigDict(config_json)
    stats = normalizer.stats_from_json(meta["stats"])
    policy = DiffusionPolicy.from_config(config, stats, meta["action_dim"])
    example_obs = {
        k: jnp.zeros((1, config.n_obs_steps, *shape), meta["obs_dtypes"][k])
        for k, shape in meta["obs_shapes"].items()
    }
    optimizer = training.make_optimizer(config)
    abstract = jax.eval_shape(
        lambda r: training.create_train_state(policy, optimizer, r, example_obs), jax.random.PRNGKey(0)
    )
    state = ckpt.restore(abstract, step)
    ckpt.close()
    return policy, state.ema_params, config, step


class PolicyFn:
    """A numpy-in, numpy-out policy for simulators: obs {key: (n, To, ...)} -> actions (n, Ta, Da).

    Batches are padded to batch_size so the compiled sampler is reused as episodes finish. Call i samples with
    ``fold_in(rng, i)``. The first call's inputs and actions are kept for :meth:`first_call_drift`.
    """

    def __init__(self, policy: DiffusionPolicy, params, batch_size: int, rng: jax.Array, **sampler_kwargs):
        self._predict = jax.jit(lambda p, o, r: policy.predict_action(p, o, r, **sampler_kwargs)["action"])
        self._params, self._batch_size, self._rng = params, batch_size, rng
        self._calls = 0
        self._first = None  # (padded obs, key, actions) of the first call

    def __call__(self, obs: dict) -> np.ndarray:
        n = next(iter(obs.values())).shape[0]
        b = self._batch_size
        padded = {k: np.concatenate([v, np.repeat(v[-1:], b - n, axis=0)]) if n < b else v for k, v in obs.items()}
        key = jax.random.fold_in(self._rng, self._calls)
        self._calls += 1
        actions = np.asarray(self._predict(self._params, padded, key))
        if self._first is None:
            self._first = (padded, key, actions)
        return actions[:n]

    def first_call_drift(self) -> float | None:
        """The largest absolute difference (policy units) between the first call's actions and the same call made
        again now; None before any call. 0.0 for a deterministic compiled sampler, as it should be: anything else
        means the first call, which every episode of the first round acts on, did not compute what later ones do."""
        if self._first is None:
            return None
        padded, key, actions = self._first
        return float(np.abs(np.asarray(self._predict(self._params, padded, key)) - actions).max())


ROBOMIMIC_TASKS = ("lift", "can", "square")
DEFAULT_ENVS = {"pusht": "pusht_gym", "lift_mjx": "lift_mjx"} | {t: "robosuite" for t in ROBOMIMIC_TASKS}
ENV_TASKS = {
    "pusht_gym": ("pusht",),
    "pusht_mjx": ("pusht",),
    "lift_mjx": ("lift_mjx",),
    "robosuite": ROBOMIMIC_TASKS,
}
ENVS = tuple(ENV_TASKS)


def eval_dirs(workdir: str | Path, step: int, config: ml_collections.ConfigDict) -> list[tuple[str | None, Path]]:
    """(simulator, results folder) for each of config.eval.envs (None: the task's default) at a training step:
    ``eval_<step>/`` for the first, ``eval_<step>_<env>/`` for the others."""
    envs = config.eval.get("envs") or (None,)
    return [
        (env, Path(workdir) / (f"eval_{step}" if i == 0 else f"eval_{step}_{env}")) for i, env in enumerate(envs)
    ]


def resolve_env(config: ml_collections.ConfigDict, env: str | None) -> str:
    """env, or the task's default simulator when None; ValueError if it cannot evaluate config.task."""
    env = env or DEFAULT_ENVS.get(config.task)
    if config.task not in ENV_TASKS.get(env, ()):
        raise ValueError(
            f"env {env!r} is not an evaluation environment for task {config.task!r} (choose from {', '.join(ENVS)})"
        )
    return env


def check_env(config: ml_collections.ConfigDict, env: str) -> None:
    """Fails now, with the worker's one-line error, if the robosuite evaluation could not start: one worker makes
    the first test init's env as the evaluation would (cameras, the video camera) and closes. Other simulators
    run in this process and need no check."""
    if env == "robosuite":
        from envs import robosuite_eval

        video_episodes = 1 if config.eval.video_episodes and _can_write_video() else 0
        robosuite_eval.check_worker(
            robosuite_spec(config, video_episodes), config.eval.first_seed, config.eval.robosuite.python or None
        )


def _can_write_video() -> bool:
    return importlib.util.find_spec("imageio_ffmpeg") is not None


def evaluate_policy(
    policy: DiffusionPolicy,
    params,
    config: ml_collections.ConfigDict,
    out_dir: str | Path,
    num_episodes: int | None = None,
    video_episodes: int | None = None,
    sampler: str | None = None,
    steps: int | None = None,
    seed: int = 0,
    env: str | None = None,
    latency_steps: int = 0,
    quantize: str | None = None,
) -> dict:
    """Rolls the policy out and writes results.json (and rollouts.mp4) to out_dir.

    quantize: None, or "int8" to roll out with the U-Net's convolution kernels in int8, as
    ``dp_jax.export --quantize=int8`` exports them (`DiffusionPolicy.quantize_params`).

    env: "pusht_gym" (the reference simulator, one gym-pusht env per episode on the host; the default for Push-T)
    or "pusht_mjx" / "lift_mjx" (all episodes in one compiled program; see dp_jax.rollout), or "robosuite" (the
    robomimic tasks, config.eval.robosuite.n_workers env processes; see envs/robosuite_eval.py).
    """
    env = resolve_env(config, env)
    params = policy.quantize_params(params, quantize)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    num_episodes = num_episodes or config.eval.num_episodes
    video_episodes = config.eval.video_episodes if video_episodes is None else min(video_episodes, num_episodes)
    seeds = list(range(config.eval.first_seed, config.eval.first_seed + num_episodes))
    kwargs = {k: v for k, v in (("sampler", sampler), ("num_inference_steps", steps)) if v}
    if video_episodes and not _can_write_video():
        print(
            "rollout video skipped: imageio-ffmpeg is not installed (pip install 'dp-jax[sim]')", file=sys.stderr
        )
        video_episodes = 0
    video_path = out_dir / "rollouts.mp4" if video_episodes else None
    t0 = time.time()
    if env == "pusht_gym":
        if latency_steps:
            raise ValueError("--latency_steps is only simulated in the JAX environments (--env=pusht_mjx)")
        from envs import pusht_reference  # the simulator is imported only here: dp_jax itself needs none

        policy_fn = PolicyFn(policy, params, num_episodes, jax.random.PRNGKey(seed), **kwargs)
        result = pusht_reference.evaluate_pusht(
            policy_fn,
            seeds,
            config.obs_type,
            n_obs_steps=config.n_obs_steps,
            n_action_steps=config.n_action_steps,
            max_steps=config.eval.max_steps,
            video_path=video_path,
            video_episodes=video_episodes,
            progress=sys.stderr.isatty() or os.environ.get("DP_JAX_PROGRESS") == "1",
        )
        result["first_call_drift"] = policy_fn.first_call_drift()
    elif env == "robosuite":
        if latency_steps:
            raise ValueError("--latency_steps is only simulated in the JAX environments")
        result = _evaluate_in_robosuite(policy, params, config, seeds, seed, video_episodes, video_path, **kwargs)
    else:
        result = _evaluate_in_jax(
            policy, params, config, env, seeds, seed, video_episodes, video_path, latency_steps, out_dir, **kwargs
        )
    result.update(
        env=env,
        eval_wall_s=time.time() - t0,
        sampler=sampler or policy.sampler,
        num_inference_steps=steps or policy.num_inference_steps,
        latency_steps=latency_steps,
        quantize=quantize,
    )
    tmp = out_dir / "results.json.tmp"
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, out_dir / "results.json")
    return result


def robosuite_spec(config: ml_collections.ConfigDict, video_episodes: int) -> dict:
    """The robosuite worker's env spec (envs/robosuite_worker.py) for config: the data's cameras and image size."""
    from envs import robosuite_eval

    r = config.eval.robosuite
    return {
        "env_name": r.env_name,
        "robots": list(r.robots),
        "camera_names": robosuite_eval.camera_names(config.policy.image_keys),
        "image_size": config.dataset.image_size,
        "control_freq": r.control_freq,
        "video_camera": "agentview" if video_episodes else None,
        "video_size": 256,
    }


def _evaluate_in_robosuite(policy, params, config, seeds, seed, video_episodes, video_path, **sampler_kwargs):
    """robomimic protocol in robosuite worker processes (absolute OSC pose control, the data's cameras and size)."""
    from dp_jax.data import robomimic
    from envs import robosuite_eval

    r = config.eval.robosuite
    obs_keys = tuple(config.policy.image_keys) + tuple(config.policy.lowdim_keys)
    spec = robosuite_spec(config, video_episodes)
    n_workers = min(r.n_workers, len(seeds))
    policy_fn = PolicyFn(policy, params, n_workers, jax.random.PRNGKey(seed), **sampler_kwargs)
    to_env = robomimic.rot6d_to_abs_actions if config.dataset.abs_action else np.asarray
    result = robosuite_eval.evaluate_robosuite(
        policy_fn,
        seeds,
        spec,
        obs_keys,
        n_obs_steps=config.n_obs_steps,
        n_action_steps=config.n_action_steps,
        max_steps=config.eval.max_steps,
        action_to_env=to_env,
        n_workers=n_workers,
        python=r.python or None,
        video_path=video_path,
        video_episodes=video_episodes,
        progress=sys.stderr.isatty() or os.environ.get("DP_JAX_PROGRESS") == "1",
        noise_reruns=r.get("noise_reruns", 2),  # absent from the configs of workdirs written before it
    )
    return dict(result, first_call_drift=policy_fn.first_call_drift())


def _evaluate_in_jax(
    policy, params, config, env, seeds, seed, video_episodes, video_path, latency_steps, out_dir, **sampler_kwargs
) -> dict:
    """All episodes as one compiled rollout; also writes the per-step reward curves to rewards.npz."""
    from dp_jax import rollout

    if env == "lift_mjx":
        from envs.lift_mjx import task as lift_task

        batched_env = lift_task.lift_env_for_rollout()
        init_states = lift_task.initial_states(seeds[0], len(seeds))  # episode i starts from seed seeds[i]
    else:
        from envs.pusht_mjx import physics, task

        batched_env = task.pusht_env(config.obs_type)
        init_states = physics.reset_from_seeds(seeds)
    out = rollout.rollout(
        policy,
        params,
        batched_env,
        init_states,
        jax.random.PRNGKey(seed),
        config.eval.max_steps,
        latency_steps=latency_steps,
        video_episodes=video_episodes,
        **sampler_kwargs,
    )
    result = {"seeds": seeds, **rollout.summarize(out)}
    rewards = np.asarray(out["reward"])
    tmp = out_dir / "rewards.tmp.npz"
    np.savez_compressed(tmp, reward=rewards, seeds=np.asarray(seeds))
    os.replace(tmp, out_dir / "rewards.npz")
    if video_path is not None:
        from envs.pusht_reference import write_video

        frames = np.asarray(out["frames"])  # (T+1, k, H, W, 3): tile the episodes side by side
        write_video(list(np.concatenate(list(frames.transpose(1, 0, 2, 3, 4)), axis=2)), video_path, fps=10)
    return result


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {' '.join(argv[1:])}")
    f = flags.FLAGS
    if not f.workdir:
        raise app.UsageError("--workdir is required")
    policy, params, config, step = load_policy(f.workdir, f.checkpoint)
    if f.workers is not None:
        if f.workers < 1 or resolve_env(config, f.env) != "robosuite":
            raise ValueError(f"--workers={f.workers}: a count >= 1 of robosuite env processes (robomimic tasks)")
        config.eval.robosuite.n_workers = f.workers
    quantize = f.quantize or None
    out = Path(f.out or Path(f.workdir) / (f"eval_{step}" + (f"_{quantize}" if quantize else "")))
    r = evaluate_policy(
        policy,
        params,
        config,
        out,
        num_episodes=f.num_episodes,
        video_episodes=f.video_episodes,
        sampler=f.sampler,
        steps=f.steps,
        env=f.env,
        latency_steps=f.latency_steps,
        quantize=quantize,
    )
    print(
        f"checkpoint {step}: mean_score {r['mean_score']:.3f}, success_rate {r['success_rate']:.3f} "
        f"over {r['n_episodes']} episodes"
    )
    print(f"results: {out / 'results.json'}")
    if (out / "rollouts.mp4").exists():
        print(f"video: {out / 'rollouts.mp4'}")


if __name__ == "__main__":
    flags.DEFINE_string("workdir", None, "Training directory holding checkpoints/.")
    flags.DEFINE_integer("checkpoint", None, "Checkpoint step (default: the latest).")
    flags.DEFINE_integer("num_episodes", None, "Test episodes (default: the config's, 50 for Push-T).")
    flags.DEFINE_enum("sampler", None, ["ddpm", "ddim"], "Sampler (default: the config's).")
    flags.DEFINE_integer("steps", None, "Denoising steps at inference (default: the config's).")
    flags.DEFINE_string("out", None, "Output directory (default: WORKDIR/eval_<step>).")
    flags.DEFINE_integer("video_episodes", None, "Episodes in the video (0: no video).")
    flags.DEFINE_enum("env", None, list(ENVS), "Simulator (default: the task's reference simulator).")
    flags.DEFINE_integer("latency_steps", 0, "Simulated observation latency in control steps (JAX envs only).")
    flags.DEFINE_enum("quantize", "", ["", "int8"], "int8: U-Net conv kernels in int8, as export makes them.")
    flags.DEFINE_integer(
        "workers", None, "robosuite env processes (default: the config's eval.robosuite.n_workers)."
    )
    cli.run(main)
