r"""How many Picard iterations a trained policy's DDIM sample needs, open loop and closed loop.

  python benchmarks/parallel_ddim.py --workdir=DIR [--checkpoint=STEP] [--steps=16] [--windows=256] \
      [--iterations=1,2,3,4,6,8,12,16] [--tolerances=0.01,0.003,0.001] [--episodes=64] \
      [--closed_loop_iterations=4,8] [--out=result.json]

`dp_jax.diffusion.sample_ddim_parallel` solves DDIM's N-step chain by Picard iteration: each iteration is one
denoiser call over all N steps at once (batch N * B), and N iterations give sequential DDIM's sample. Where a
denoiser call is bound by reading the weights (batch 1 on a GPU) an iteration costs about one sequential step, so
the question is how few iterations a trained policy needs. This measures it on one training run:

- open loop: for ``--windows`` observation windows of the run's training data (evenly spaced), one per call
  (batch 1, as on a robot), the largest and mean difference between the parallel and the sequential DDIM actions
  with the same key, in normalized action units (the policy's [-1, 1]), for each fixed iteration count; and for
  each tolerance the iterations the stopping rule used (mean, max) and the same differences; beside them the
  difference sequential DDIM itself makes between two keys (``another_key``: the sampler's own spread);
- closed loop (``--episodes`` > 0): the task's default simulator (``dp_jax.evaluate``'s: MJX Lift, gym-pusht, ...)
  with sequential DDIM, then with each of ``--closed_loop_iterations`` and each tolerance; success rates on the same
  test seeds.

Writes the JSON (device, JAX version, commit, date) to --out; prints a table.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import numpy as np
from absl import flags

from dp_jax import cli, datasets, evaluate, train

_WORKDIR = flags.DEFINE_string(
    "workdir", None, "Training run (its checkpoints/ and the dataset its config names)."
)
_CHECKPOINT = flags.DEFINE_integer("checkpoint", None, "Checkpoint step (default: the latest).")
_STEPS = flags.DEFINE_integer("steps", 16, "DDIM steps N.")
_WINDOWS = flags.DEFINE_integer("windows", 256, "Observation windows of the training data (open loop).")
_ITERATIONS = flags.DEFINE_list(
    "iterations", ["1", "2", "3", "4", "6", "8", "12", "16"], "Fixed iteration counts."
)
_TOLERANCES = flags.DEFINE_list(
    "tolerances", ["0.01", "0.003", "0.001"], "Stopping tolerances (normalized units)."
)
_EPISODES = flags.DEFINE_integer("episodes", 64, "Closed-loop episodes per setting (0: open loop only).")
_CLOSED_ITERATIONS = flags.DEFINE_list("closed_loop_iterations", ["4", "8"], "Fixed counts run closed loop.")
_OUT = flags.DEFINE_string("out", None, "JSON result file.")
_COMMIT = flags.DEFINE_string("commit", "unknown", "Git commit recorded in the result.")


def open_loop(policy, params, obs: dict, n: int, iterations: list[int], tolerances: list[float]) -> dict:
    """obs {key: (W, To, ...)}: each window alone (batch 1, vmapped over windows), sequential against parallel."""
    scale = np.asarray(policy.stats["action"]["scale"])  # normalized = raw * scale + offset
    windows = next(iter(obs.values())).shape[0]

    def actions(seed=0, **kwargs):  # (W, Tp, Da) actions and (W,) iterations used, one key per window
        def one(o, k):
            out = policy.predict_action(params, {name: v[None] for name, v in o.items()}, k, "ddim", n, **kwargs)
            return out["action_pred"][0], out.get("iterations", np.int32(n))

        pred, used = jax.jit(jax.vmap(one))(obs, jax.random.split(jax.random.PRNGKey(seed), windows))
        return np.asarray(pred), np.asarray(used)

    sequential, _ = actions()
    another_draw, _ = actions(seed=1)  # the same windows with other keys: the sampler's own spread

    def differences(pred):
        d = np.abs(pred - sequential) * scale  # (W, Tp, Da) normalized units
        return {"max_diff": float(d.max()), "mean_diff": float(d.mean())}

    fixed = [{"iterations": k, **differences(actions(parallel_iterations=k)[0])} for k in iterations]
    stopped = []
    for tol in tolerances:
        pred, used = actions(parallel_iterations=n, parallel_tolerance=tol)
        stopped.append(
            {"tolerance": tol, "mean_iterations": float(used.mean()), "max_iterations": int(used.max())}
            | differences(pred)
        )
    return {"another_key": differences(another_draw), "fixed": fixed, "tolerance": stopped}


def closed_loop(policy, params, config, n: int, iterations: list[int], tolerances: list[float], episodes: int):
    """Success rates of sequential DDIM, then of each fixed iteration count, then of each tolerance."""
    rows = []
    settings = [(0, 0.0)] + [(k, 0.0) for k in iterations] + [(n, tol) for tol in tolerances]
    for k, tol in settings:
        t0 = time.time()
        with tempfile.TemporaryDirectory() as out_dir:
            r = evaluate.evaluate_policy(
                policy, params, config, out_dir, episodes, 0, sampler="ddim", steps=n,
                parallel_iterations=k, parallel_tolerance=tol,
            )  # fmt: skip
        rows.append(
            {
                "sampler": "ddim_parallel" if k else "ddim",
                "max_iterations": k or None,
                "tolerance": tol if k else None,
                "success_rate": r["success_rate"],
                "mean_score": r["mean_score"],
                "n_episodes": r["n_episodes"],
                "env": r["env"],
                "wall_s": round(time.time() - t0, 1),
            }
        )
        name = f"parallel, {k} iterations, tolerance {tol}" if k else "sequential"
        print(f"closed loop, {name}: success {r['success_rate']:.3f} over {r['n_episodes']} episodes")
    return rows


def main(argv):
    del argv
    if not _WORKDIR.value:
        raise ValueError("--workdir is required")
    policy, params, config, step = evaluate.load_policy(_WORKDIR.value, _CHECKPOINT.value)
    n = _STEPS.value
    iterations = [int(k) for k in _ITERATIONS.value]
    tolerances = [float(t) for t in _TOLERANCES.value]
    if any(not 1 <= k <= n for k in iterations):
        raise ValueError(f"--iterations={_ITERATIONS.value}: each must be in [1, --steps={n}]")
    data = datasets.load_training_data(config)
    pick = np.linspace(0, data.n_train_windows - 1, _WINDOWS.value).astype(int)
    rows = data.train_windows[pick, : config.n_obs_steps]
    obs = {k: data.buffer.data[k][rows] for k in policy.obs_keys}
    result = {
        "benchmark": "benchmarks/parallel_ddim.py",
        "workdir": str(Path(_WORKDIR.value).absolute()),
        "checkpoint": step,
        "task": config.task,
        "ddim_steps": n,
        "windows": len(pick),
        "open_loop": open_loop(policy, params, obs, n, iterations, tolerances),
        **train.provenance(_COMMIT.value),
    }
    print("iterations  max_diff  mean_diff   (normalized action units, batch 1, vs sequential DDIM)")
    spread = result["open_loop"]["another_key"]
    print(f"another key {spread['max_diff']:7.4f}  {spread['mean_diff']:9.5f}   (sequential DDIM, other noise)")
    for r in result["open_loop"]["fixed"]:
        print(f"{r['iterations']:10d}  {r['max_diff']:8.4f}  {r['mean_diff']:9.5f}")
    print("tolerance  mean_it  max_it  max_diff  mean_diff")
    for r in result["open_loop"]["tolerance"]:
        print(
            f"{r['tolerance']:9.4f}  {r['mean_iterations']:7.2f}  {r['max_iterations']:6d}  {r['max_diff']:8.4f}"
            f"  {r['mean_diff']:9.5f}"
        )
    if _EPISODES.value:
        closed = [int(k) for k in _CLOSED_ITERATIONS.value]
        result["closed_loop"] = closed_loop(policy, params, config, n, closed, tolerances, _EPISODES.value)
    if _OUT.value:
        train.write_json_atomic(Path(_OUT.value), result)


if __name__ == "__main__":
    cli.run(main)
