r"""Do robosuite's camera images depend on how the env was started? A check of the evaluation's first round.

  $DP_JAX_ROBOSUITE_PYTHON benchmarks/robosuite_render_check.py [--workers=16] [--steps=20] [--out=render_check.json]

Runs under the robosuite interpreter (numpy and robosuite only; ``envs.robosuite_setup.robosuite_python()``). Each
of ``--workers`` processes takes one test init (seeds from 100000) of NutAssemblySquare with the policy's two 84x84
cameras and records the camera images at reset and over ``--steps`` control steps that hold the arm still, three
times:

  first      every process makes its env at once, the first env of each process: the evaluation's first round
             (envs/robosuite_eval.py sends ``make`` to all workers together);
  later      the same seed again in the same process, one process at a time after the first env is closed: how
             the evaluation's later episodes start;
  rendered   the later env's recorded states rendered as the demos' images are (``envs.robosuite_expert``'s
             ``render_states``, the ``--images_from`` path).

It prints, per process and camera, the largest and the mean absolute pixel difference of first against later and
of rendered against later, and writes them as JSON. first = later everywhere is expected (the env is seeded); a
difference in the first round only would explain an evaluation whose first-round episodes fail together
(benchmarks/GPU.md, session 25). rendered against later differs by the sub-pixel motion of one physics step
(tests/test_robosuite_expert.py): on the development CPU (Mesa EGL, 2 processes, 5 steps) first = later exactly,
and rendered against later by at most 4 levels at reset and a mean of 0.07-0.2 levels over the steps.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import queue
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SPEC = {
    "env_name": "NutAssemblySquare",
    "robots": ["Panda"],
    "camera_names": ["agentview", "robot0_eye_in_hand"],
    "image_size": 84,
    "control_freq": 20,
}
CAMERAS = tuple(f"{c}_image" for c in SPEC["camera_names"])


def record(seed: int, steps: int) -> dict:
    """Makes the env of ``seed``, holds the arm still for ``steps`` control steps; returns {camera: (steps+1, H, W,
    3) uint8}, the flattened states before each frame (steps+1, S) and the model xml."""
    from envs.robosuite_expert import axis_angle
    from envs.robosuite_worker import make_env, privileged

    env = make_env(SPEC, seed)
    obs = env.reset()
    pose = privileged(env)
    hold = np.r_[pose["eef_pos"], axis_angle(pose["eef_mat"]), -1.0]  # absolute OSC target: where the arm is
    frames, states = {k: [obs[k]] for k in CAMERAS}, [env.sim.get_state().flatten()]
    for _ in range(steps):
        obs, _, _, _ = env.step(hold)
        for k in CAMERAS:
            frames[k].append(obs[k])
        states.append(env.sim.get_state().flatten())
    out = {k: np.stack(v) for k, v in frames.items()}
    out |= {"states": np.stack(states), "model_xml": env.sim.model.get_xml()}
    env.close()
    return out


def worker(index: int, seed: int, steps: int, start_together, one_at_a_time, results, keep_frames: bool) -> None:
    from envs.robosuite_expert import render_states

    start_together.wait()
    first = record(seed, steps)
    start_together.wait()
    with one_at_a_time:
        later = record(seed, steps)
        rendered = render_states(SPEC, later["model_xml"], later["states"])
    row = {"process": index, "seed": seed}
    for name, other in (("first", first), ("rendered", rendered)):
        for k in CAMERAS:
            diff = np.abs(other[k].astype(np.int16) - later[k].astype(np.int16))  # (steps+1, H, W, 3)
            row[f"{name}_{k}_max_at_reset"] = int(diff[0].max())
            row[f"{name}_{k}_max"] = int(diff.max())
            row[f"{name}_{k}_mean"] = float(diff.mean())
    recorded = {"first": first, "later": later, "rendered": rendered}
    for name, frames in recorded.items():
        for k in CAMERAS:  # the mean pixel level of each frame: tells a blank or frozen image from a moved arm
            row[f"{name}_{k}_frame_means"] = [round(float(m), 2) for m in frames[k].mean(axis=(1, 2, 3))]
    if keep_frames:
        row["frames"] = {f"{name}/{k}": frames[k] for name, frames in recorded.items() for k in CAMERAS}
    results.put(row)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workers", type=int, default=16, help="processes, one test init each (default 16)")
    p.add_argument("--steps", type=int, default=20, help="control steps recorded after reset (default 20)")
    p.add_argument("--first_seed", type=int, default=100000, help="seed of process 0 (default 100000)")
    p.add_argument("--out", default=None, help="JSON of the per-process differences")
    p.add_argument("--frames", default=None, help="npz of process 0's images, {first,later,rendered}/<camera>")
    args = p.parse_args(argv)
    if args.workers < 1 or args.steps < 0:
        p.error(f"--workers={args.workers} must be >= 1 and --steps={args.steps} >= 0")
    ctx = multiprocessing.get_context("spawn")
    start_together, one_at_a_time, results = ctx.Barrier(args.workers), ctx.Lock(), ctx.Queue()
    procs = [
        ctx.Process(
            target=worker,
            args=(
                i,
                args.first_seed + i,
                args.steps,
                start_together,
                one_at_a_time,
                results,
                bool(args.frames) and i == 0,
            ),
        )
        for i in range(args.workers)
    ]
    for proc in procs:
        proc.start()
    rows = []
    while len(rows) < len(procs):
        try:
            rows.append(results.get(timeout=5))
        except queue.Empty:
            failed = [i for i, proc in enumerate(procs) if proc.exitcode not in (None, 0)]
            if failed:
                for proc in procs:
                    proc.terminate()
                sys.exit(f"robosuite_render_check: process {failed[0]} failed (its traceback is above)")
    rows.sort(key=lambda r: r["process"])
    if args.frames:
        tmp = Path(args.frames).with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **rows[0].pop("frames"))
        tmp.replace(args.frames)
    for proc in procs:
        proc.join()
    short = {"agentview_image": "agent", "robot0_eye_in_hand_image": "hand"}
    print(
        "process  seed    "
        + "  ".join(f"{n}/{short[k]} max@0 max mean" for n in ("first", "rendered") for k in CAMERAS)
    )
    for r in rows:
        cells = [
            f"{r[f'{n}_{k}_max_at_reset']:5d} {r[f'{n}_{k}_max']:3d} {r[f'{n}_{k}_mean']:6.3f}"
            for n in ("first", "rendered")
            for k in CAMERAS
        ]
        print(f"{r['process']:7d}  {r['seed']}  " + "  ".join(cells))
    if args.out:
        import robosuite

        result = {"robosuite_version": robosuite.__version__, "steps": args.steps, "spec": SPEC, "rows": rows}
        tmp = Path(args.out).with_suffix(".tmp")
        tmp.write_text(json.dumps(result, indent=1))
        tmp.replace(args.out)


if __name__ == "__main__":
    main()
