"""Generate scripted-expert demonstrations: a Diffusion Policy replay-buffer zarr (lift_mjx) or robomimic hdf5.

    python tools/make_demos.py --task=lift_mjx --n=200 --out=data/lift_mjx/lift.zarr [--seed=0]
    python tools/make_demos.py --task=square --n=200 --out=data/robomimic/square/scripted/image_abs.hdf5 --images

lift / square (robosuite) run ``envs/robosuite_expert.py`` (its docstring describes the experts and the file)
under $DP_JAX_ROBOSUITE_PYTHON, an interpreter with robosuite 1.5 (default: this one), one episode per seed, and
write the hdf5 (successful episodes only) and ``<out>.json`` beside it.

lift_mjx runs the expert in batches (``lax.scan`` over time, vmap over episodes), keeps only successful episodes
(each cut ``--post_success_steps`` steps after its first success), and writes ``data/obs``, ``data/action``,
every individual observation key, ``data/qpos`` (the physics state before each action) and
``meta/episode_ends`` atomically, plus ``<out>.json`` (a summary: success rate, failures left out, timings,
conventions) beside it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))  # run from a checkout without installing

ROBOSUITE_TASKS = ("lift", "square")
DATA_KEYS = (
    "obs",
    "action",
    "qpos",
    "eef_pos",
    "eef_rot6d",
    "eef_quat",
    "gripper_width",
    "cube_pos",
    "cube_quat",
    "eef_to_cube",
)


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument(
        "--task",
        default="lift_mjx",
        choices=["lift_mjx", *ROBOSUITE_TASKS],
        help="environment (default: lift_mjx)",
    )
    p.add_argument("--n", type=int, default=None, help="successful episodes to keep (default: 200)")
    p.add_argument("--out", required=True, help="output path: a .zarr (lift_mjx) or .hdf5 (lift, square)")
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="PRNG seed (lift_mjx); first episode seed, then +1 (lift, square) (default: 0)",
    )
    p.add_argument("--batch", type=int, default=64, help="lift_mjx: episodes simulated together (default: 64)")
    p.add_argument(
        "--n_steps",
        type=int,
        default=None,
        help="control steps per episode at most (default: 60 at 10 Hz for lift_mjx, 400 at 20 Hz for robosuite)",
    )
    p.add_argument("--images", action="store_true", help="lift, square: record 84x84 agentview + eye-in-hand")
    p.add_argument(
        "--images_from",
        default=None,
        help="lift, square: an hdf5 this tool wrote without --images; render its episodes' recorded states\n"
        "(the simulation on any CPU, the rendering where there is a GPU); --n, --seed, --n_steps and\n"
        "--max_attempts then do not apply",
    )
    p.add_argument(
        "--max_attempts",
        type=int,
        default=None,
        help="lift, square: give up after this many episodes (default 2n)",
    )
    p.add_argument(
        "--workers", type=int, default=1, help="lift, square: episodes simulated in parallel processes (default 1)"
    )
    p.add_argument(
        "--post_success_steps", type=int, default=10, help="steps kept after the first success (default: 10)"
    )
    p.add_argument(
        "--max_batches",
        type=int,
        default=None,
        help="give up after this many batches (default: enough for a 50%% success rate)",
    )
    p.add_argument(
        "--compression",
        choices=("gzip", "none"),
        default="gzip",
        help="lift, square: hdf5 compression (default gzip; none writes and reads faster, ~4x larger with images)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    args = p.parse_args(argv)
    robosuite_only = (
        args.images
        or args.images_from
        or args.max_attempts is not None
        or args.workers != 1
        or args.compression != "gzip"
    )
    if args.task not in ROBOSUITE_TASKS and robosuite_only:
        p.error(
            "--images, --images_from, --max_attempts, --workers and --compression are for the robosuite tasks "
            "(lift, square)"
        )
    if args.images_from:
        simulation = {
            "--n": args.n,
            "--seed": args.seed,
            "--n_steps": args.n_steps,
            "--max_attempts": args.max_attempts,
        }
        given = [flag for flag, value in simulation.items() if value is not None]
        if given:
            p.error(f"--images_from renders recorded episodes: {', '.join(given)} do not apply")
        if not Path(args.images_from).is_file():
            p.error(f"--images_from={args.images_from}: no such file")
    args.n = 200 if args.n is None else args.n
    args.seed = 0 if args.seed is None else args.seed
    return args


def run_robosuite_expert(args) -> int:
    """Run envs/robosuite_expert.py under envs.robosuite_setup.robosuite_python(); returns its exit code."""
    import subprocess

    from envs.robosuite_setup import robosuite_python, worker_env

    python = robosuite_python()
    check = subprocess.run([python, "-c", "import robosuite, h5py, tqdm"], check=False, capture_output=True)
    if check.returncode != 0:
        sys.exit(
            f"--task={args.task} needs robosuite 1.5, h5py and tqdm in {python} "
            "(python -m envs.robosuite_setup makes one, or set DP_JAX_ROBOSUITE_PYTHON)"
        )
    cmd = [python, "-m", "envs.robosuite_expert", f"--task={args.task}", f"--n={args.n}", f"--out={args.out}"]
    cmd += [f"--seed={args.seed}", f"--max_steps={args.n_steps or 400}", f"--workers={args.workers}"]
    cmd += [f"--compression={args.compression}"]
    cmd += ["--images"] * args.images + ["--overwrite"] * args.overwrite
    cmd += [f"--images_from={Path(args.images_from).resolve()}"] if args.images_from else []
    cmd += [f"--max_attempts={args.max_attempts}"] if args.max_attempts is not None else []
    return subprocess.run(cmd, check=False, cwd=REPO_ROOT, env=worker_env()).returncode


def episodes_from_rollout(rollout: dict, post_success_steps: int):
    """Split a batched rollout (arrays (B, T, ...)) into per-episode dicts of successful episodes.

    Returns (episodes, n_failed): each kept episode is cut at ``first_success + post_success_steps + 1`` steps
    (at most T); an episode that never succeeds is dropped.
    """
    import numpy as np

    success = np.asarray(rollout["success"])
    batch, n_steps = success.shape
    arrays = {k: np.asarray(rollout[k]) for k in DATA_KEYS}
    episodes, n_failed = [], 0
    for b in range(batch):
        if not success[b].any():
            n_failed += 1
            continue
        length = min(n_steps, int(np.argmax(success[b])) + 1 + post_success_steps)
        episodes.append({k: v[b, :length] for k, v in arrays.items()})
    return episodes, n_failed


def episodes_to_buffer(episodes):
    """List of per-episode dicts -> ReplayBuffer (float32 arrays, episodes concatenated)."""
    import numpy as np

    from dp_jax.data.replay_buffer import ReplayBuffer

    data = {k: np.concatenate([ep[k] for ep in episodes]).astype(np.float32) for k in DATA_KEYS}
    ends = np.cumsum([len(ep["action"]) for ep in episodes]).astype(np.int64)
    return ReplayBuffer(data=data, episode_ends=ends)


def write_summary(path: Path, summary: dict) -> None:
    """Write JSON atomically (temporary file + rename)."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    os.replace(tmp, path)


def main(argv=None):
    args = parse_args(argv)
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        sys.exit(f"{out} exists (pass --overwrite to replace it)")
    if args.task in ROBOSUITE_TASKS:
        sys.exit(run_robosuite_expert(args))

    import dataclasses

    import jax
    import numpy as np
    from tqdm import tqdm

    from dp_jax.data.replay_buffer import save_zarr_replay_buffer
    from envs.lift_mjx import OBS_KEYS, LiftEnv, make_rollout

    env = LiftEnv()
    rollout = make_rollout(env, args.n_steps or 60)
    max_batches = args.max_batches or max(1, math.ceil(2 * args.n / args.batch))
    key = jax.random.PRNGKey(args.seed)

    kept, n_failed, n_run = [], 0, 0
    t_start = time.time()
    bar = tqdm(total=args.n, desc=f"{args.task} expert", unit="demo")  # successful episodes kept so far
    for i in range(max_batches):
        keys = jax.random.split(jax.random.fold_in(key, i), args.batch)
        episodes, failed = episodes_from_rollout(rollout(keys), args.post_success_steps)
        bar.update(min(len(episodes), args.n - len(kept)))
        kept.extend(episodes)
        n_failed += failed
        n_run += args.batch
        bar.set_postfix(kept=len(kept), success=f"{(n_run - n_failed) / n_run:.1%}")
        if len(kept) >= args.n:
            break
    bar.close()
    elapsed = time.time() - t_start
    if len(kept) < args.n:
        print(f"warning: only {len(kept)} successful episodes after {n_run} attempts", file=sys.stderr)
    kept = kept[: args.n]
    if not kept:
        sys.exit("no successful episodes: nothing written")

    buffer = episodes_to_buffer(kept)
    save_zarr_replay_buffer(out, buffer, overwrite=args.overwrite)
    success_rate = (n_run - n_failed) / n_run
    summary = {
        "task": args.task,
        "n_episodes": buffer.n_episodes,
        "n_steps": buffer.n_steps,
        "episode_length_mean": float(np.mean(buffer.episode_lengths)),
        "episode_length_max": int(np.max(buffer.episode_lengths)),
        "episodes_simulated": n_run,
        "expert_success_rate": success_rate,
        "failures_left_out": n_failed,
        "seed": args.seed,
        "batch": args.batch,
        "simulated_steps_per_episode": args.n_steps,
        "post_success_steps": args.post_success_steps,
        "control_hz": env.config.control_hz,
        "physics_substeps": env.n_substeps,
        "physics_dt": env.dt,
        "env_config": dataclasses.asdict(env.config),
        "obs_keys": list(OBS_KEYS),
        "action": "tcp pos (3, m, world) + rot6d (6, first two rows of world-from-tcp R)"
        " + gripper (1, -1 open .. +1 closed)",
        "seconds": round(elapsed, 1),
    }
    summary_path = out.with_name(out.name.removesuffix(".zarr") + ".json")
    write_summary(summary_path, summary)
    print(f"expert success rate {success_rate:.1%} ({n_failed} failed of {n_run} episodes, left out)")
    print(
        f"wrote {buffer.n_episodes} episodes / {buffer.n_steps} steps to {out} and {summary_path} "
        f"in {elapsed:.0f} s"
    )
    return summary


if __name__ == "__main__":
    main()
