r"""Are the evaluation's camera images clean when 16 workers make their envs at once? A check for the GPU machine.

  python benchmarks/robosuite_eval_image_check.py [--workers=16] [--episodes=32] [--steps=40] [--out=report.json]

benchmarks/robosuite_render_check.py found noise frames (an offscreen buffer read back undrawn; mean adjacent-pixel
difference ~75 levels against ~4 for a rendered scene) in every env that 16 processes made at the same instant on the
GPU machine, in a freshly started machine's first call (session 28), but not with 1 or 4 processes, nor in the demos
rendered there. This runs the evaluation itself (envs.robosuite_eval.evaluate_robosuite, Square with the policy's two
84x84 cameras) with a policy that holds the gripper over its starting position. The workers render noise frames again
(envs/robosuite_worker.py) and the evaluation runs an episode that saw noise again (--noise_reruns, as the
evaluation's default: 2); this prints and writes how many renderings they repeated (rerendered_frames), how many runs
were abandoned for noise (noise_reruns) and in which episodes, how many frames of the scored runs reached the policy
as noise all the same (noisy_frames: 0 if rendering or running again cures it) and, per policy call, the largest
roughness (envs.robosuite_worker.roughness) of the frames the policy was given.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.robosuite_render_check import CAMERAS, SPEC  # the same env and cameras as the render check
from envs.robosuite_eval import evaluate_robosuite
from envs.robosuite_worker import NOISE_LEVELS, roughness

DOWN = np.array([np.pi, 0.0, 0.0])  # axis-angle of a gripper pointing down (the Panda's rest orientation, roughly)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workers", type=int, default=16, help="worker processes (default 16, as the evaluation)")
    p.add_argument("--episodes", type=int, default=32, help="episodes, seeds from 100000 (default 32: two rounds)")
    p.add_argument("--steps", type=int, default=40, help="control steps per episode (default 40)")
    p.add_argument("--noise_reruns", type=int, default=2, help="reruns of a noisy episode (0: score first runs)")
    p.add_argument("--out", type=Path, default=None, help="JSON report")
    args = p.parse_args(argv)
    calls = []

    def hold(obs):  # obs: {key: (n, To, ...)} -> (n, Ta, 7) absolute actions: stay where the gripper is
        calls.append(round(float(max(roughness(obs[k]).max() for k in CAMERAS)), 1))
        pos = obs["robot0_eef_pos"][:, -1]
        action = np.concatenate([pos, np.broadcast_to(DOWN, pos.shape), -np.ones((len(pos), 1))], axis=1)
        return np.repeat(action[:, None], 8, axis=1)

    summary = evaluate_robosuite(
        hold,
        list(range(100000, 100000 + args.episodes)),
        SPEC,
        [*CAMERAS, "robot0_eef_pos"],
        n_obs_steps=2,
        n_action_steps=8,
        max_steps=args.steps,
        action_to_env=lambda a: a,
        n_workers=args.workers,
        progress=True,
        noise_reruns=args.noise_reruns,
    )
    noisy, episodes, again = summary["noisy_frames"], summary["noisy_episodes"], summary["rerendered_frames"]
    print(
        f"{again} renderings repeated; {summary['noise_reruns']} runs abandoned for noise and run again (episodes "
        f"{summary['rerun_episodes']}); {noisy} noise frames (above {NOISE_LEVELS:g} levels) reached the policy in "
        f"the scored runs, in episodes {episodes}; largest roughness per call: {calls}"
    )
    if args.out:
        report = {
            "spec": SPEC,
            "workers": args.workers,
            "noise_reruns_allowed": args.noise_reruns,
            "rerendered_frames": again,
            "noise_reruns": summary["noise_reruns"],
            "rerun_episodes": summary["rerun_episodes"],
            "noisy_frames": noisy,
            "noisy_episodes": episodes,
            "max_roughness_per_call": calls,
        }
        args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
