"""robomimic-protocol evaluation in robosuite: environments in worker processes, the policy in this one.

Each worker (``envs/robosuite_worker.py``) is a separate process holding one robosuite env; it may run under
another Python (robosuite 1.5 needs MuJoCo 3.3, unlike dp_jax's MuJoCo 4): ``python``, else
:func:`envs.robosuite_setup.robosuite_python` (``$DP_JAX_ROBOSUITE_PYTHON`` or the checkout's ``.robosuite``).
Episodes run in rounds of ``n_workers``, in lock-step: every Ta control steps the last To observations of all
running episodes go through one policy call. An episode ends at success or after ``max_steps`` control steps
(20 Hz); its score is 1 on success, else 0 (robosuite's sparse reward), so the mean score is the success rate.
Offscreen rendering (camera observations, videos) uses ``MUJOCO_GL`` (default egl).
"""

from __future__ import annotations

import collections
import os
import pickle
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from envs.robosuite_setup import robosuite_python, worker_env
from envs.robosuite_worker import NOISE_LEVELS, roughness

REPO_ROOT = Path(__file__).resolve().parent.parent
# Policy observation key -> robosuite observation key, where they differ (robomimic renamed object-state).
OBS_NAMES = {"object": "object-state"}
# robosuite env name prefix -> the names of its ``staged_rewards()`` terms (largest values 0.1, 0.35, 0.5, 0.7 for
# NutAssembly and PickPlace: grasp is 0.35 while the gripper holds the object, lift and hover add height and
# closeness to the target peg / bin).
STAGE_NAMES = {
    "NutAssembly": ("reach", "grasp", "lift", "hover"),
    "PickPlace": ("reach", "grasp", "lift", "hover"),
    "Stack": ("reach", "lift", "stack"),
}


def camera_names(obs_keys: Sequence[str]) -> list[str]:
    """Image observation keys ``<camera>_image`` -> robosuite camera names."""
    return [k.removesuffix("_image") for k in obs_keys if k.endswith("_image")]


class WorkerError(ValueError):
    """A robosuite worker could not start or died (one line: the interpreter and its last stderr line)."""


class Worker:
    """A robosuite worker process; ``send`` then ``receive`` so that several workers run at once."""

    def __init__(self, python: str | None = None):
        self.python = python or robosuite_python()
        self.log = tempfile.TemporaryFile()  # noqa: SIM115 (the worker's stderr, closed in close())
        self.proc = subprocess.Popen(
            [self.python, "-m", "envs.robosuite_worker"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self.log,
            cwd=REPO_ROOT,
            env=worker_env(),
        )

    def send(self, *request) -> None:
        try:
            pickle.dump(request, self.proc.stdin)
            self.proc.stdin.flush()
        except BrokenPipeError:
            raise self._failure() from None

    def receive(self):
        try:
            reply = pickle.load(self.proc.stdout)
        except EOFError:
            raise self._failure() from None
        if isinstance(reply, Exception):
            raise reply
        return reply

    def _failure(self) -> WorkerError:
        self.proc.wait()
        self.log.seek(0)
        lines = [ln for ln in self.log.read().decode(errors="replace").splitlines() if ln.strip()]
        last = lines[-1] if lines else f"exit code {self.proc.returncode}"
        return WorkerError(
            f"robosuite worker ({self.python}) failed: {last} (needs robosuite and MuJoCo 3.3: "
            "python -m envs.robosuite_setup makes one, or set DP_JAX_ROBOSUITE_PYTHON)"
        )

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.send("close")
            except WorkerError:
                pass
            self.proc.wait(timeout=30)
        self.log.close()


def check_worker(spec: dict, seed: int, python: str | None = None) -> None:
    """Starts one worker and makes ``spec``'s env from ``seed`` (rendering its cameras, if any); WorkerError (one
    line) if robosuite, MuJoCo 3.3 or offscreen rendering is missing from the worker's interpreter."""
    worker = Worker(python)
    try:
        worker.send("make", spec, seed)
        worker.receive()
    finally:
        worker.close()


def _policy_obs(raw: dict, obs_keys: Sequence[str]) -> dict:
    """A robosuite observation -> the policy's keys (images uint8, low-dim float32)."""
    out = {}
    for k in obs_keys:
        v = np.asarray(raw[OBS_NAMES.get(k, k)])
        out[k] = v if v.dtype == np.uint8 else v.astype(np.float32)
    return out


def evaluate_robosuite(
    policy_fn: Callable[[dict], np.ndarray],
    seeds: Sequence[int],
    spec: dict,
    obs_keys: Sequence[str],
    n_obs_steps: int,
    n_action_steps: int,
    max_steps: int,
    action_to_env: Callable[[np.ndarray], np.ndarray],
    n_workers: int = 1,
    python: str | None = None,
    video_path: str | os.PathLike | None = None,
    video_episodes: int = 0,
    progress: bool = False,
    noise_reruns: int = 2,
) -> dict:
    """Roll ``policy_fn`` out from each seed's initial state; returns the success summary.

    Args:
      policy_fn: obs {key: (n, To, ...)} -> actions (n, Ta, Da) in the policy's units (n <= n_workers).
      spec: the worker's env spec (see envs/robosuite_worker.py); its camera_names must match obs_keys' images.
      action_to_env: (..., Da) policy actions -> (..., 7 * n_arms) absolute env actions.
      video_path: an mp4 of the first ``video_episodes`` episodes, one after another (``spec["video_camera"]``).
      noise_reruns: how many times an episode is abandoned and run again from its seed, after the episodes still
        queued, when a camera frame given to the policy is noise (an undrawn offscreen buffer, not the scene; GPU
        machines showed it in the first envs that many processes made at once). 0 scores every first run.

    The summary's ``rerendered_frames`` counts the renderings the workers repeated because a camera frame was noise
    (up to 3 per frame, envs/robosuite_worker.py); ``noise_reruns`` the runs abandoned for noise and
    ``rerun_episodes`` their episodes; ``noisy_frames`` the frames of the scored runs given to the policy as noise
    all the same, and ``noisy_episodes`` lists the latter's episodes, of which a warning tells.
    For tasks with staged rewards the summary adds ``stage_names``, ``episode_stage_max`` (per episode, the largest
    value of each term) and ``failed_stage_max_mean`` (their mean over the failed episodes: where failures stop).
    """
    from tqdm import tqdm

    workers = [Worker(python) for _ in range(min(n_workers, len(seeds)))]
    n = len(seeds)
    success, lengths = [False] * n, [0] * n
    stage_max = [None] * n  # per episode: the largest staged rewards so far, if the task has them
    frames = [[] for _ in range(min(video_episodes, n))]  # per filmed episode
    image_keys = [k for k in obs_keys if k.endswith("_image")]
    noisy = [0] * n  # per episode: camera frames of its current run that were noise
    rerendered = [0] * n  # per episode: renderings the worker repeated
    reruns = [0] * n  # per episode: runs abandoned for noise

    def policy_obs(raw, e):  # the policy's keys of one robosuite observation, its noise frames counted
        o = _policy_obs(raw, obs_keys)
        noisy[e] += sum(int(roughness(o[k]) > NOISE_LEVELS) for k in image_keys)
        return o

    running = {}  # worker index -> [episode index, the last To observations, steps taken]
    queued = collections.deque(range(n))
    # the bar's postfix counts the successes so far, so a log cut off mid-evaluation still tells the score
    bar = tqdm(total=n, desc="robosuite", unit="episode", disable=not progress)

    def abandon_if_noisy(i) -> bool:  # a run that saw noise goes to the back of the queue, while reruns are left
        e = running[i][0]
        if not noisy[e] or reruns[e] >= noise_reruns:
            return False
        del running[i]
        noisy[e], stage_max[e], reruns[e] = 0, None, reruns[e] + 1
        if e < video_episodes:
            frames[e] = []
        queued.append(e)
        return True

    def start(idle):  # the next episodes on the idle workers: every env made at once, then their first frames
        begun = [(i, queued.popleft()) for i in idle if queued]
        for i, e in begun:
            workers[i].send(
                "make", dict(spec, video_camera=spec.get("video_camera") if e < video_episodes else None), seeds[e]
            )
        for i, e in begun:
            reply = workers[i].receive()
            rerendered[e] += reply["rerendered"]
            running[i] = [e, [policy_obs(reply["obs"], e)] * n_obs_steps, 0]
            if e < video_episodes:
                frames[e].append(reply["frame"])
        again = [i for i, _ in begun if abandon_if_noisy(i)]
        if again:
            start(again)

    try:  # a worker whose episode ends takes the next seed at once, so no worker waits for a round to finish
        start(range(len(workers)))
        while running:
            order = sorted(running)
            obs = {k: np.stack([np.stack([o[k] for o in running[i][1]]) for i in order]) for k in obs_keys}
            actions = action_to_env(np.asarray(policy_fn(obs))[:, :n_action_steps])
            for j, i in enumerate(order):
                e, _, steps = running[i]
                workers[i].send("step", actions[j, : max_steps - steps], e < video_episodes)
            finished = []
            for i in order:
                reply = workers[i].receive()
                slot = running[i]
                rerendered[slot[0]] += reply["rerendered"]
                slot[1] = (slot[1] + [policy_obs(o, slot[0]) for o in reply["obs"]])[-n_obs_steps:]
                slot[2] += len(reply["obs"])
                if slot[0] < video_episodes:
                    frames[slot[0]].extend(reply["frames"])
                if reply.get("stages") is not None:
                    seen = stage_max[slot[0]]
                    stage_max[slot[0]] = np.maximum(seen, reply["stages"]) if seen is not None else reply["stages"]
                if abandon_if_noisy(i):
                    finished.append(i)
                elif reply["success"] or slot[2] >= max_steps:
                    success[slot[0]], lengths[slot[0]] = bool(reply["success"]), slot[2]
                    del running[i]
                    finished.append(i)
                    bar.set_postfix_str(f"success={sum(success)}/{bar.n + 1}", refresh=False)
                    bar.update(1)
            start(finished)
    finally:
        bar.close()
        for w in workers:
            w.close()
    if video_path is not None and frames:
        from envs.pusht_reference import write_video

        write_video([fr for episode in frames for fr in episode], video_path, fps=20)
    rate = float(np.mean(success))
    summary = {
        "seeds": list(seeds),
        "mean_score": rate,
        "success_rate": rate,
        "n_episodes": len(success),
        "episode_success": [bool(s) for s in success],
        "episode_max_reward": [float(s) for s in success],
        "episode_steps": lengths,
        "n_workers": len(workers),  # the first n_workers episodes start together, in lock-step
        "rerendered_frames": sum(rerendered),
        "noise_reruns": sum(reruns),
        "rerun_episodes": [e for e in range(n) if reruns[e]],
        "noisy_frames": sum(noisy),
        "noisy_episodes": [e for e in range(n) if noisy[e]],
    }
    if sum(noisy):
        print(
            f"warning: {sum(noisy)} camera frames in {len(summary['noisy_episodes'])} episodes (first: episode "
            f"{summary['noisy_episodes'][0]}) were noise, not a rendered scene: the offscreen rendering failed "
            "there, so those episodes do not score the policy",
            file=sys.stderr,
        )
    if all(m is not None for m in stage_max):
        stages = np.asarray(stage_max, np.float64)  # (n, n_terms)
        failed = stages[~np.asarray(success, bool)]
        names = next((v for k, v in STAGE_NAMES.items() if spec.get("env_name", "").startswith(k)), None)
        summary.update(
            stage_names=list(names or (f"stage_{i}" for i in range(stages.shape[1]))),
            episode_stage_max=np.round(stages, 4).tolist(),
            failed_stage_max_mean=np.round(failed.mean(0), 4).tolist() if len(failed) else None,
        )
    return summary
